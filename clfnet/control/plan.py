"""What ``clfnet evaluate`` decides before any episode runs: which controllers drive, in which
scene, where each one's outputs go, and which registered version an alias would move. Each is
refused here, with one line, before anything is written."""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

from clfnet.control.controllers import LearnedController, OracleController, TeacherForced
from clfnet.control.fusion import FusionConfig
from clfnet.control.protocol import Controller
from clfnet.data.config import DatasetConfig

#: Where a learned controller's cameras are: as the scene config says, or corrected from the tool
#: it sees while reaching, or once before each episode at fixed arm poses (relative to the same
#: calibration in the simulated twin of the calibrated cameras: hand-eye-twin; each camera's focal
#: length fitted too: hand-eye-focal).
CALIBRATIONS = ("config", "tool", "hand-eye", "hand-eye-twin", "hand-eye-focal")
#: Where a learned grasp head's yaw comes from: this step's estimate, or held from afar.
YAWS = ("step", "far")
#: Which cubes a learned grasp head's cLf is over: this step's presence, or the episode's.
PRESENCES = ("step", "episode")


def learned_controllers(
    specs: list[str],
    fusions: list[FusionConfig | None],
    tracking_uri: str | None,
    device: str,
    mode: str | None,
    runtime: str = "eager",
    calibrations: list[str] = ("config",),
    geometries: list[str] = ("plane",),
    yaws: list[str] = ("step",),
    yaw_far_m: float | None = None,
    presences: list[str] = ("step",),
    table_bias_m: float | None = None,
) -> list[LearnedController]:
    """Each checkpoint (a path, ``latest``, a training config or ``models:/...``) once per fusion,
    per calibration (``config``: the scene config's cameras; ``tool``: corrected over each
    episode from the tool the cameras see; ``hand-eye``: corrected before each episode from the
    tool seen at fixed arm poses; ``hand-eye-twin``: the same relative to the twin's;
    ``hand-eye-focal``: the rotation and the focal length) and per geometry (``plane``: the table plane's rays, as
    trained; ``triangulated``: the views' rays met, no plane; ``fitted``: the plane at the height
    the pair measures; ``per-cube``: each cube's own) and per yaw (``step``: this step's estimate;
    ``far``: held from the steps when the tool was at least ``yaw_far_m`` from the cube) and
    per presence (``step``: the cubes this step's logits say are there; ``episode``: the mean
    logit over the episode so far), its network run by ``runtime``; ``table_bias_m``: the
    fitting geometries' reading of a calibrated table, subtracted (``TableFit``)."""
    from clfnet.models.geometry import FITTED, GEOMETRIES

    for name, given, known in (
        ("calibration", calibrations, CALIBRATIONS),
        ("geometry", geometries, GEOMETRIES),
        ("yaw", yaws, YAWS),
        ("presence", presences, PRESENCES),
    ):
        for value in given:
            if value not in known:
                raise ValueError(f"--{name} must be one of {', '.join(known)}, got {value!r}")
    if yaw_far_m is not None and "far" not in yaws:
        raise ValueError("--yaw-far goes with --yaw far")
    if table_bias_m is not None and not set(geometries) & set(FITTED):
        raise ValueError(f"--table-bias goes with --geometry {' or '.join(FITTED)}")
    models = [LearnedController.from_spec(s, tracking_uri, device, mode, runtime) for s in specs]
    out = []
    for model in models:
        for f in fusions:
            for calibration in calibrations:
                for geometry, yaw, presence in itertools.product(geometries, yaws, presences):
                    c = model.fused(f)
                    c = c if calibration == "config" else c.recalibrated(calibration)
                    c = c.with_geometry(geometry, table_bias_m or 0.0).holding_yaw(yaw, yaw_far_m)
                    out.append(c.holding_presence(presence))
    return out


def evaluation_scene(learned: list[LearnedController], dataset_store: str | None) -> DatasetConfig:
    """The scene the episodes are drawn in: the store ``dataset_store``'s when given; else the one
    the checkpoints were trained in (their cameras and gripper opening), which must then be one;
    else the default scene."""
    from clfnet.data.store import config_of, open_store

    scenes = {repr((c.dataset.sim, c.dataset.sampling, c.dataset.clf_scales)) for c in learned if c.dataset}
    if dataset_store:
        return config_of(open_store(dataset_store))
    if len(scenes) > 1:
        raise ValueError(
            "the checkpoints were trained in different scenes: evaluate them apart, or give --dataset"
        )
    if learned and learned[0].dataset is not None:
        return learned[0].dataset
    return DatasetConfig(samples=1)


def drives(names: list[str], learned: list[LearnedController], dataset: DatasetConfig) -> list[tuple]:
    """``(controller, tag)`` for every controller named, in order: the oracle of ``dataset``'s cLf;
    each learned model, itself (``learned``) or predicting while the oracle drives (``teacher``)."""
    oracle = OracleController(**dataset.clf_scales)
    out = []
    for name in names:
        if name == "oracle":
            out.append((oracle, oracle.name))
            continue
        for model in learned:
            controller = model if name == "learned" else TeacherForced(model, oracle)
            out.append((controller, f"{controller.name}-{Path(model.checkpoint).parent.name}"))
    return out


def output_folder(
    root: Path, controller: Controller, tag: str, dataset: DatasetConfig, episodes: int
) -> Path:
    """One folder per setting: the controller (and its weights' hash: a retrained ``last.ckpt`` at
    the same path gets a new folder), the scene and the number of episodes."""
    weights = controller.weights_sha256
    tag += f"-w{weights[:8]}" if weights else ""
    return root / f"{tag}-scene{dataset.fingerprint()[:8]}-n{episodes}"


def registered_version(controller: LearnedController, uri: str):
    """The registered model version a learned controller drives (for ``--alias``); refused now,
    before any episode runs, when it is none."""
    from clfnet.lineage import resolve_model, version_of

    if controller.model_version is not None:
        resolved = resolve_model(controller.model_version, uri)
        return argparse.Namespace(name=resolved.name, version=resolved.version)
    version = version_of(uri, controller.training_run_id, controller.weights_sha256)
    if version is None:
        raise ValueError(
            f"{controller.checkpoint} is no registered model's version in {uri} (a fit registers its run's "
            "last.ckpt when it finishes): --alias cannot be set"
        )
    return version
