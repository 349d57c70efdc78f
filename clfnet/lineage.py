"""MLflow's own lineage: datasets as run inputs, registered models, and ``models:/`` names.

- **Datasets.** A fit logs the samples it trained and validated on as MLflow dataset inputs
  (contexts ``training`` and ``validation``); an evaluation logs its scene set (context
  ``evaluation``). A zarr store is a :class:`ZarrStoreSource` (its path or URI), its digest is the
  store's fingerprint (:func:`clfnet.data.store.digest`), its schema the arrays' dtypes and
  shapes, its profile the counts and label statistics ``clfnet info`` prints. A split is named by
  the index range it takes of the store (``learn.zarr[0:9500]``): MLflow keeps one profile per
  name and digest, so two splits of one store must have two names.
- **Registered models.** A finished fit registers its ``last.ckpt`` as a version of
  ``clfnet-<head>-<mode>``. The version's source is the copy MLflow already holds (Lightning's
  logger puts it in the run's artifacts as ``last/last.ckpt``), so no weights are copied for it;
  its tags name the local file, the weights' hash, the dataset digest and the final validation
  metrics. ``last.ckpt`` rather than the best-validation file: it is what every evaluation of a
  training config drives, and the file MLflow has a copy of.
- **Names.** ``models:/NAME/VERSION`` and ``models:/NAME@ALIAS`` resolve through MLflow's client
  on the embedded store or a server alike (:func:`resolve_model`): to the local file when it is
  on this machine, else to a download of the run's copy.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mlflow.data.dataset import Dataset
from mlflow.data.dataset_source import DatasetSource

from clfnet import migrations
from clfnet.tracking import HEADLINE_VAL_METRICS

DATASET_CONTEXT_TAG = "mlflow.data.context"  # MLflow's tag of an input's role (training, validation, ...)
CHAMPION = "champion"
PYFUNC_PATH = "pyfunc"  # the run artifact folder of a registered version's MLflow pyfunc model
MODEL_URI = re.compile(r"models:/(?P<name>[^/@]+)(?:/(?P<version>\d+)|@(?P<alias>[\w-]+))")


# --- datasets ---------------------------------------------------------------------------------
class ZarrStoreSource(DatasetSource):
    """A clfnet zarr store, by its URI: ``file:///...`` for a local or shared folder, or the
    object store's own URI (``s3://...``) where it was given as one."""

    def __init__(self, uri: str):
        self.uri = uri

    @staticmethod
    def _get_source_type() -> str:
        return "zarr"

    def load(self, dst_path=None) -> str:
        return self.uri

    @staticmethod
    def _can_resolve(raw_source) -> bool:
        return isinstance(raw_source, str) and raw_source.rstrip("/").endswith(".zarr")

    @classmethod
    def _resolve(cls, raw_source) -> ZarrStoreSource:
        return cls(raw_source)

    def to_dict(self) -> dict:
        return {"uri": self.uri}

    @classmethod
    def from_dict(cls, source_dict: dict) -> ZarrStoreSource:
        return cls(source_dict["uri"])

    @classmethod
    def of(cls, path: str | os.PathLike) -> ZarrStoreSource:
        text = str(path)
        return cls(text if "://" in text else Path(text).resolve().as_uri())


class SceneSetSource(DatasetSource):
    """The scenes of an evaluation: drawn, not stored, so named by what draws them (the scene
    config's hash, the seed and the split of :func:`clfnet.control.episode.draw_scenario`)."""

    def __init__(self, scene_config_hash: str, seed: int, scenes: str):
        self.scene_config_hash, self.seed, self.scenes = scene_config_hash, seed, scenes

    @staticmethod
    def _get_source_type() -> str:
        return "clfnet_scenes"

    def load(self, dst_path=None) -> dict:
        return self.to_dict()

    @staticmethod
    def _can_resolve(raw_source) -> bool:
        return False  # built by clfnet, never from a string

    @classmethod
    def _resolve(cls, raw_source) -> SceneSetSource:
        raise NotImplementedError

    def to_dict(self) -> dict:
        return {"scene_config_hash": self.scene_config_hash, "seed": self.seed, "scenes": self.scenes}

    @classmethod
    def from_dict(cls, source_dict: dict) -> SceneSetSource:
        return cls(source_dict["scene_config_hash"], source_dict["seed"], source_dict["scenes"])


def _register_sources() -> None:
    from mlflow.data.dataset_source_registry import register_dataset_source

    for source in (ZarrStoreSource, SceneSetSource):
        register_dataset_source(source)  # mlflow.data.get_source() then rebuilds them from a run


_register_sources()


class DescribedDataset(Dataset):
    """A dataset MLflow knows by its description alone (the data stays where it is): name,
    digest, source, schema and profile as given."""

    def __init__(self, source: DatasetSource, name: str, digest: str, schema: dict, profile: dict):
        self._schema, self._profile = schema, profile
        super().__init__(source=source, name=name, digest=digest)

    def _compute_digest(self) -> str:
        raise ValueError("a DescribedDataset is given its digest")

    @property
    def schema(self) -> dict:
        return self._schema

    @property
    def profile(self) -> dict:
        return self._profile

    def to_dict(self) -> dict:
        return {**super().to_dict(), "schema": json.dumps(self._schema), "profile": json.dumps(self._profile)}


def _quantiles(x: np.ndarray) -> dict:
    qs = (0, 5, 50, 95, 100)
    return {f"p{q}": float(v) for q, v in zip(qs, np.percentile(x, qs), strict=True)} if x.size else {}


def store_dataset(path: str | os.PathLike, indices: np.ndarray) -> DescribedDataset:
    """The samples ``indices`` of the store at ``path`` as an MLflow dataset: named by the store
    and the index range (the whole store's name alone when they are all its done samples)."""
    import zarr
    from mlflow.types import Schema, TensorSpec

    from clfnet.data import store
    from clfnet.sim.scene import CUBE_NAMES

    group = zarr.open_group(path, mode="r", zarr_format=3)
    config = store.config_of(group)
    done = group["done"][:]
    indices = np.asarray(indices)
    whole = np.array_equal(indices, np.flatnonzero(done))
    name = Path(path).name + ("" if whole else f"[{indices.min()}:{indices.max() + 1}]")
    specs = [
        TensorSpec(np.dtype(field.dtype), (-1, *field.per_sample(config)), key)
        for key, field in store.SCHEMA.items()
    ]
    schema = {"mlflow_tensorspec": {"features": json.dumps(Schema(specs).to_dict()), "targets": None}}
    V, grad = group["clf"][:][indices], group["clf_grad"][:][indices]
    present, target = group["present"][:][indices], group["target"][:][indices]
    cam = config.sim.camera
    profile = {
        "samples": int(indices.size),
        "store_samples": int(done.size),
        "store_done": int(done.sum()),
        "config_hash": group.attrs["config_hash"],
        "schema_version": group.attrs["schema_version"],
        "images": f"{cam.width}x{cam.height}",
        "seed": config.seed,
        "cubes_present": {c: float(p) for c, p in zip(CUBE_NAMES, present.mean(0), strict=True)},
        "target": {c: float(np.mean(target == i)) for i, c in enumerate(CUBE_NAMES)},
        "clf_V": _quantiles(V),
        "clf_grad_norm": _quantiles(np.linalg.norm(grad, axis=1)),
    }
    return DescribedDataset(ZarrStoreSource.of(path), name, store.digest(group), schema, profile)


def scenes_dataset(summary: dict) -> DescribedDataset:
    """The scene set of an evaluation (its ``summary``): the first ``episodes`` ``scenes`` layouts
    of ``seed``. Two evaluations on the same scenes log the same name and digest."""
    seed, scenes, episodes = summary["seed"], summary["scenes"], summary["episodes"]
    key = {
        "scene_config_hash": summary["dataset_config_hash"],
        "seed": seed,
        "scenes": scenes,
        "episodes": episodes,
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
    source = SceneSetSource(key["scene_config_hash"], seed, scenes)
    return DescribedDataset(source, f"{scenes}-seed{seed}-n{episodes}", digest, {}, key)


def log_inputs(client, run_id: str, inputs: list[tuple[Dataset, str]]) -> None:
    """``(dataset, context)`` pairs as the run's dataset inputs."""
    from mlflow.entities import DatasetInput, InputTag

    client.log_inputs(
        run_id,
        datasets=[
            DatasetInput(dataset._to_mlflow_entity(), [InputTag(DATASET_CONTEXT_TAG, context)])
            for dataset, context in inputs
        ],
    )


def run_datasets(client, run_id: str) -> list[tuple[str, str, str, str]]:
    """A run's dataset inputs as ``(context, name, digest, source)``, for people to read."""
    out = []
    for found in client.get_run(run_id).inputs.dataset_inputs:
        context = next((t.value for t in found.tags if t.key == DATASET_CONTEXT_TAG), "")
        source = json.loads(found.dataset.source)
        out.append((context, found.dataset.name, found.dataset.digest, next(iter(source.values()), "")))
    return out


# --- registered models ------------------------------------------------------------------------
def model_name(head: str, mode: str) -> str:
    return f"clfnet-{head}-{mode}"


def register(
    client,
    run_id: str,
    checkpoint: Path,
    *,
    head: str,
    mode: str,
    weights: str,
    dataset_digest: str,
    metrics: dict,
    pyfunc: Path | None = None,
):
    """``checkpoint`` (the run's ``last.ckpt``, of which MLflow's logger holds a copy in the run's
    artifacts; ``weights``: its :func:`clfnet.lit.checkpoints.weights_sha256`) as a new version of
    ``clfnet-<head>-<mode>``; the version. With ``pyfunc`` (an MLflow model folder,
    :func:`clfnet.export.save_pyfunc`) the version's source is that model, logged into the run as
    ``pyfunc/`` (``mlflow.pyfunc.load_model("models:/...")`` loads it), and the checkpoint's copy
    is named by the tag ``clfnet.checkpoint_source``."""
    from mlflow.exceptions import MlflowException

    name = model_name(head, mode)
    try:
        client.create_registered_model(name, description=f"clfnet's {head} head, {mode} images")
    except MlflowException as err:
        if err.error_code != "RESOURCE_ALREADY_EXISTS":
            raise
    tags = {
        "clfnet.checkpoint": str(Path(checkpoint).resolve()),
        "clfnet.weights_sha256": weights,
        "clfnet.dataset_digest": dataset_digest,
        "head": head,
        "mode": mode,
        **{k: f"{metrics[k]:.6g}" for k in HEADLINE_VAL_METRICS if k in metrics},
    }
    source = tags["clfnet.checkpoint_source"] = (
        f"runs:/{run_id}/{Path(checkpoint).stem}/{Path(checkpoint).name}"
    )
    if pyfunc is not None:
        client.log_artifacts(run_id, str(pyfunc), PYFUNC_PATH)
        source = f"runs:/{run_id}/{PYFUNC_PATH}"
    return client.create_model_version(name, source, run_id=run_id, tags=tags)


@dataclass
class ResolvedModel:
    """A registered model version and the checkpoint file of its weights on this machine."""

    uri: str  # models:/NAME/VERSION
    name: str
    version: str
    run_id: str
    checkpoint: str
    tags: dict

    def check(self, head: str, mode: str, weights: str) -> None:
        """Refuse weights that are not the version's (a checkpoint rewritten since it was
        registered) or of another head or mode than its registered model's."""
        if self.name != model_name(head, mode):
            raise ValueError(
                f"{self.uri} holds a {head} {mode} checkpoint, which is not what {self.name} names: "
                f"register it under {model_name(head, mode)}"
            )
        if self.tags.get("clfnet.weights_sha256") not in (None, weights):
            raise ValueError(
                f"{self.checkpoint} has other weights than {self.uri} was registered with (retrained "
                "since?): evaluate the checkpoint by its path, or the newer version"
            )


def _registry_error(spec: str, uri: str, err) -> ValueError:
    text = str(getattr(err, "message", err)).strip().splitlines()[0]
    if getattr(err, "error_code", "") in ("RESOURCE_DOES_NOT_EXIST", "INVALID_PARAMETER_VALUE"):
        return ValueError(f"{spec} is not in the model registry of {uri} ({text})")
    return ValueError(f"the MLflow store {uri} could not answer for {spec}: {text}")


def resolve_model(spec: str, uri: str, cache: str | os.PathLike = "runs/models") -> ResolvedModel:
    """``models:/NAME/VERSION`` or ``models:/NAME@ALIAS`` in the registry of tracking store
    ``uri``: the version and a checkpoint file of its weights (the registered local file when it
    exists here, else the run's copy downloaded once under ``cache``)."""
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    match = MODEL_URI.fullmatch(spec)
    if match is None:
        raise ValueError(f"{spec!r} is not a model name: give models:/NAME/VERSION or models:/NAME@ALIAS")
    client = MlflowClient(uri, registry_uri=uri)
    name = match["name"]
    try:
        if match["version"]:
            found = client.get_model_version(name, match["version"])
        else:
            found = client.get_model_version_by_alias(name, match["alias"])
    except MlflowException as err:
        raise _registry_error(spec, uri, err) from None
    local = Path(found.tags.get("clfnet.checkpoint", ""))
    if not local.is_file():
        import mlflow.artifacts

        source = migrations.checkpoint_source(found.tags, found.source)
        folder = Path(cache) / name / str(found.version)
        local = folder / Path(source).name
        if not local.is_file():
            try:
                mlflow.artifacts.download_artifacts(
                    artifact_uri=source, dst_path=str(folder), tracking_uri=uri
                )
            except (MlflowException, OSError) as err:
                raise ValueError(f"the weights of {spec} ({source}) could not be fetched: {err}") from None
    return ResolvedModel(
        f"models:/{name}/{found.version}",
        name,
        str(found.version),
        found.run_id,
        str(local.resolve()),
        dict(found.tags),
    )


def version_of(uri: str, run_id: str | None, weights: str | None):
    """The registered version of a training run with these weights, if there is one."""
    from mlflow import MlflowClient

    if not run_id or not weights:
        return None
    client = MlflowClient(uri, registry_uri=uri)
    for found in client.search_model_versions(f"run_id = '{run_id}'"):
        if found.tags.get("clfnet.weights_sha256") == weights:
            return found
    return None


def set_alias(uri: str, version, alias: str, reach: float, scenes_digest: str) -> str:
    """Point ``alias`` at ``version``; ``champion`` only when its reach on these scenes beats the
    current champion's (or the champion has none on them). The version keeps its reach on the
    scene set as a tag, for the next comparison. What was done, in one line."""
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    client = MlflowClient(uri, registry_uri=uri)
    key = f"clfnet.reach.{scenes_digest}"
    client.set_model_version_tag(version.name, version.version, key, f"{reach:.6g}")
    label = f"{version.name} version {version.version} (reach {reach:.1%} on scenes {scenes_digest})"
    if alias == CHAMPION:
        try:
            current = client.get_model_version_by_alias(version.name, CHAMPION)
        except MlflowException:
            current = None
        if current is not None and str(current.version) != str(version.version) and key in current.tags:
            theirs = float(current.tags[key])
            if theirs >= reach:
                return f"{CHAMPION} stays version {current.version} (reach {theirs:.1%}): not {label}"
    client.set_registered_model_alias(version.name, alias, version.version)
    return f"{alias}: {label}"
