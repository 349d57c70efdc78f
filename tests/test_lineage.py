"""MLflow's lineage (issue 26): a fit's datasets as run inputs, its registered model version,
``models:/`` names wherever a checkpoint is taken, and the champion alias."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from cli import clfnet

from clfnet.control.controllers import LearnedController
from clfnet.control.protocol import Observation
from clfnet.data import store
from clfnet.data.datamodule import split_indices
from clfnet.lineage import ZarrStoreSource, model_name, register, resolve_model, set_alias, store_dataset
from clfnet.lit.checkpoints import weights_sha256


@pytest.fixture
def registry(tiny_checkpoint, tmp_path):
    """A copy of the tiny fit's MLflow store (its artifacts stay where they are, read only), so a
    test may register versions and set aliases without touching the session's store."""
    db = tmp_path / "mlflow.db"
    shutil.copy(tiny_checkpoint.tracking_uri.removeprefix("sqlite:///"), db)
    return f"sqlite:///{db}"


def client(uri):
    from mlflow import MlflowClient

    return MlflowClient(uri, registry_uri=uri)


def test_a_fit_logs_its_training_and_validation_samples_as_dataset_inputs(tiny_checkpoint, tiny_store):
    import mlflow

    run = client(tiny_checkpoint.tracking_uri).get_run(tiny_checkpoint.run_id)
    inputs = {i.tags[0].value: i for i in run.inputs.dataset_inputs}
    assert set(inputs) == {"training", "validation"}
    group = zarr.open_group(tiny_store, mode="r")
    train, val = split_indices(group["done"][:], 5 / 12)
    for context, indices in (("training", train), ("validation", val)):
        dataset = inputs[context].dataset
        assert dataset.digest == store.digest(group) == run.data.params["dataset.digest"]
        assert dataset.name == f"tiny.zarr[{indices.min()}:{indices.max() + 1}]"
        profile = json.loads(dataset.profile)
        assert profile["samples"] == len(indices) and profile["store_done"] == 12
        assert profile["config_hash"] == group.attrs["config_hash"]
        assert profile["clf_V"]["p50"] == pytest.approx(float(np.median(group["clf"][:][indices])))
        source = mlflow.data.get_source(inputs[context])
        assert isinstance(source, ZarrStoreSource) and source.uri == tiny_store.resolve().as_uri()
        specs = json.loads(json.loads(dataset.schema)["mlflow_tensorspec"]["features"])
        left = next(s for s in specs if s["name"] == "left")
        assert left["tensor-spec"] == {"dtype": "uint8", "shape": [-1, 48, 64, 3]}
        assert {s["name"] for s in specs} == set(store.SCHEMA)


def test_the_dataset_digest_is_the_stores_fingerprint_and_changes_with_the_store(tiny_store, tmp_path):
    copy = tmp_path / "copy.zarr"
    shutil.copytree(tiny_store, copy)
    done = np.flatnonzero(zarr.open_group(copy, mode="r")["done"][:])
    first = store_dataset(copy, done)
    assert first.digest == store_dataset(tiny_store, done).digest  # the same data, wherever it is
    assert first.name == "copy.zarr"  # all the done samples: the store's name alone
    store.mark_unfinished(zarr.open_group(copy, mode="r+"), {1})  # a block to regenerate
    group = zarr.open_group(copy, mode="r")
    assert store.digest(group) != first.digest
    assert store_dataset(copy, np.flatnonzero(group["done"][:])).digest == store.digest(group)


def test_a_finished_fit_registers_its_checkpoint_and_models_names_load_the_same_weights(
    tiny_checkpoint, registry, tmp_path, monkeypatch
):
    c = client(registry)
    name = model_name("thesis", "stereo")
    (version,) = c.search_model_versions(f"name = '{name}'")
    last = tiny_checkpoint.last_checkpoint
    state = torch.load(last, map_location="cpu", weights_only=True)["state_dict"]
    assert version.run_id == tiny_checkpoint.run_id and version.tags["clfnet.checkpoint"] == last
    assert version.tags["clfnet.weights_sha256"] == weights_sha256(state)
    assert version.source == f"runs:/{tiny_checkpoint.run_id}/last/last.ckpt"  # MLflow's own copy
    assert float(version.tags["val/mse_dV"]) == pytest.approx(tiny_checkpoint.metrics["val/mse_dV"], rel=1e-5)

    c.set_registered_model_alias(name, "candidate", version.version)
    by_path = LearnedController.load(last)
    obs = observation(seed=0)
    for spec in (f"models:/{name}/{version.version}", f"models:/{name}@candidate"):
        model = LearnedController.from_spec(spec, registry)
        assert str(model.checkpoint) == last and model.model_version == f"models:/{name}/1"
        assert model.training_run_id == tiny_checkpoint.run_id
        np.testing.assert_array_equal(model(obs)[1], by_path(obs)[1])

    # Where the registered file is not on this machine, the run's copy is downloaded (once).
    moved = c.create_model_version(
        name,
        version.source,
        run_id=version.run_id,
        tags={**version.tags, "clfnet.checkpoint": "/nowhere/last.ckpt"},
    )
    monkeypatch.chdir(tmp_path)  # downloads go to runs/models/NAME/VERSION/
    downloaded = LearnedController.from_spec(f"models:/{name}/{moved.version}", registry)
    assert str(downloaded.checkpoint) == str(
        tmp_path / "runs" / "models" / name / str(moved.version) / "last.ckpt"
    )
    np.testing.assert_array_equal(downloaded(obs)[1], by_path(obs)[1])


def observation(seed):
    rng = np.random.default_rng(seed)
    images = {v: rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for v in ("left", "right")}
    return Observation(
        theta=rng.uniform(-1, 1, 6), images=images, cubes=np.zeros((3, 7)), present=np.ones(3, bool)
    )


def test_bad_model_names_are_one_clear_error(tiny_checkpoint, registry, tmp_path):
    name = model_name("thesis", "stereo")
    for spec, message in (
        ("models:/clfnet-grasp-stereo/1", "not in the model registry"),
        (f"models:/{name}/7", "not in the model registry"),
        (f"models:/{name}@champion", "not in the model registry"),
        (f"models:/{name}", "not a model name"),
    ):
        with pytest.raises(ValueError, match=message):
            resolve_model(spec, registry)
    c = client(registry)
    (version,) = c.search_model_versions(f"name = '{name}'")
    wrong = model_name("grasp", "mono")  # a thesis-stereo checkpoint registered as a grasp-mono model
    c.create_registered_model(wrong)
    c.create_model_version(wrong, version.source, run_id=version.run_id, tags=version.tags)
    with pytest.raises(ValueError, match="holds a thesis stereo checkpoint"):
        LearnedController.from_spec(f"models:/{wrong}/1", registry)
    # In a real process: one line, exit 2, and nothing evaluated.
    result = clfnet(
        "evaluate",
        "--controller",
        "learned",
        "--checkpoint",
        f"models:/{name}@nope",
        "--tracking-uri",
        registry,
        "--out",
        str(tmp_path / "eval"),
        cwd=tmp_path,
    )
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "not in the model registry" in result.stderr and not (tmp_path / "eval").exists()


def test_champion_moves_only_to_a_better_reach_on_the_same_scenes(tiny_checkpoint, registry):
    c = client(registry)
    name = model_name("thesis", "stereo")
    (first,) = c.search_model_versions(f"name = '{name}'")
    second = register(
        c,
        tiny_checkpoint.run_id,
        Path(tiny_checkpoint.last_checkpoint),
        head="thesis",
        mode="stereo",
        weights=first.tags["clfnet.weights_sha256"],
        dataset_digest="d",
        metrics={},
    )
    assert set_alias(registry, first, "champion", 0.5, "s1").startswith("champion: ")
    assert "stays version 1" in set_alias(registry, second, "champion", 0.5, "s1")  # a tie keeps it
    assert str(c.get_model_version_by_alias(name, "champion").version) == "1"
    assert set_alias(registry, second, "champion", 0.6, "s1").startswith("champion: ")
    assert str(c.get_model_version_by_alias(name, "champion").version) == "2"
    assert set_alias(registry, first, "champion", 0.9, "s2").startswith("champion: ")  # v2 has no s2 figure
    set_alias(registry, second, "mine", 0.1, "s1")  # any other alias: as the user says
    assert str(c.get_model_version_by_alias(name, "mine").version) == "2"
    assert c.get_model_version(name, "2").tags["clfnet.reach.s1"] == "0.1"


def test_evaluate_sets_the_alias_on_the_version_it_drove(tiny_checkpoint, registry, tmp_path):
    """By the checkpoint's path (its run and weights find the version) and by a models:/ name;
    a rerun of a finished evaluation logs no second MLflow run."""
    name = model_name("thesis", "stereo")
    common = ["--controller", "learned", "--episodes", "1", "--record", "0", "--quiet"]
    common += ["--set", "time_limit=0.3", "--tracking-uri", registry]

    def evaluate(checkpoint, alias, out):
        result = clfnet(
            "evaluate",
            *common,
            "--checkpoint",
            checkpoint,
            "--alias",
            alias,
            "--out",
            str(tmp_path / out),
            cwd=tmp_path,
        )
        assert result.returncode == 0, result.stderr[-2000:]
        return result.stdout

    first = evaluate(tiny_checkpoint.last_checkpoint, "champion", "a")
    assert f"champion: {name} version 1 (reach " in first and "(logged before)" not in first
    assert str(client(registry).get_model_version_by_alias(name, "champion").version) == "1"
    second = evaluate(f"models:/{name}@champion", "tried", "b")
    assert f"tried: {name} version 1" in second and "(logged before)" not in second
    assert "(logged before)" in evaluate(tiny_checkpoint.last_checkpoint, "champion", "a")
    experiment = client(registry).get_experiment_by_name("clfnet-evaluate").experiment_id
    runs = client(registry).search_runs([experiment])
    assert sorted(str(r.data.tags.get("clfnet.model_version")) for r in runs) == ["None", f"models:/{name}/1"]
