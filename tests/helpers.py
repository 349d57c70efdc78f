"""What several test files share: small configs, scenes and stores, and the checks they repeat.
Test files import from here (and from ``cli``, the forking command runner), never from each other
or from ``conftest`` (which holds the fixtures)."""

from __future__ import annotations

import math
import sys

import numpy as np
import torch
import yaml

from clfnet.data.augment import AugmentConfig
from clfnet.data.config import DatasetConfig
from clfnet.data.datamodule import DataConfig
from clfnet.sim.scene import CameraConfig, SimConfig

#: The scene of the control tests: the default one, seen by 64x48 cameras.
DATASET = DatasetConfig(samples=1, sim=SimConfig(camera=CameraConfig(width=64, height=48)))


def one_error_line(proc, command: str | None = None) -> str:
    """The one line a refused command writes on stderr (asserted: exit 2, no traceback, one line,
    ``clfnet COMMAND: error: ...`` when ``command`` is given)."""
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert len(lines) == 1, proc.stderr[-3000:]
    if command is not None:
        assert lines[0].startswith(f"clfnet {command}: error:"), proc.stderr[-3000:]
    return lines[0]


def random_cubes(gen, batch, n=3, dtype=torch.float64):
    """Cube poses (batch, n, 7) in front of the arm, random yaw, quaternions xyzw."""
    pos = torch.stack(
        [
            -0.35 - 0.4 * torch.rand(batch, n, generator=gen, dtype=dtype),
            -0.5 + torch.rand(batch, n, generator=gen, dtype=dtype),
            torch.full((batch, n), -0.05, dtype=dtype),
        ],
        -1,
    )
    yaw = (torch.rand(batch, n, generator=gen, dtype=dtype) * 2 - 1) * torch.pi
    zero = torch.zeros_like(yaw)
    quat = torch.stack([zero, zero, torch.sin(yaw / 2), torch.cos(yaw / 2)], -1)
    return torch.cat([pos, quat], -1)


def tiny_train_config(store, root, **sections):
    """A training config (as overrides) for the tiny store: CPU, 32x32 input, random weights, the
    thesis's head (the plumbing's tests; those of the grasp head give ``model`` themselves)."""
    data = {
        "path": str(store),
        "val_fraction": 5 / 12,
        "batch_size": 4,
        "num_workers": 0,
        "augment_config": {"size": 32},
    }
    cfg = {
        "data": {**data, **sections.pop("data", {})},
        "model": {"init": "none", "head": "thesis", "pool": "avg", "refine": False},
        "trainer": {
            "max_epochs": 2,
            "accelerator": "cpu",
            "progress_bar": False,
            **sections.pop("trainer", {}),
        },
        # The pyfunc export (about 20 s a fit) is the point of tests/test_serving.py alone.
        "run": {"root": str(root), "experiment": "test", "pyfunc": False, **sections.pop("run", {})},
        **sections,
    }
    return cfg


def tiny_module(dataset: DatasetConfig = DATASET, **sections):
    """A ``ClfLitModule`` built as a fit builds it (``ClfLitModule.from_config``): random weights,
    a 32 input, and ``sections`` (``model={...}``, ``data={...}``, ``loss={...}``) over the
    config's defaults (the grasp head that servos)."""
    from clfnet.lit.config import load_config
    from clfnet.lit.module import ClfLitModule

    overrides = {
        "model": {"init": "none", **sections.pop("model", {})},
        "data": {"augment_config": {"size": 32}, **sections.pop("data", {})},
        **sections,
    }
    return ClfLitModule.from_config(load_config(overrides=overrides), dataset)


def store_arrays(path):
    import zarr

    group = zarr.open_group(path, mode="r")
    return {name: arr[:] for name, arr in group.arrays()}


def assert_same_store(a, b):
    import zarr

    from clfnet.data import store as store_mod

    arrays_a, arrays_b = store_arrays(a), store_arrays(b)
    assert arrays_a.keys() == arrays_b.keys() == set(store_mod.arrays_in(zarr.open_group(a, mode="r")))
    for name in arrays_a:
        np.testing.assert_array_equal(arrays_a[name], arrays_b[name], err_msg=name)


def generate_command(path, tiny_config, *extra):
    cam = tiny_config.sim.camera
    return [
        sys.executable,
        "-m",
        "clfnet",
        "generate",
        "--out",
        str(path),
        "--samples",
        str(tiny_config.samples),
        "--seed",
        str(tiny_config.seed),
        "--width",
        str(cam.width),
        "--height",
        str(cam.height),
        "--quiet",
        *extra,
    ]


def data_config(path, **kw):
    base = dict(
        path=str(path),
        val_fraction=5 / 12,
        batch_size=4,
        num_workers=0,
        augment_config=AugmentConfig(size=32),
    )
    return DataConfig(**{**base, **kw})


def above_cube(height=0.15, tilt=0.2, yaw_offset=0.4):
    """One red cube on the table; the tool ``height`` m above it, tilted and turned."""
    from clfnet.control.protocol import Scenario
    from clfnet.kinematics import UR5_HOME, euler_to_matrix, nearest_ik
    from clfnet.sim.scene import PARKED_POSE, SceneConfig

    cubes = np.tile(np.array(PARKED_POSE), (3, 1))
    yaw = 0.3
    cubes[0] = [-0.45, -0.1, SceneConfig().table_top_z + 0.025, 0, 0, math.sin(yaw / 2), math.cos(yaw / 2)]
    H = np.eye(4)
    H[:3, :3] = euler_to_matrix(math.pi + tilt, 0.0, yaw + yaw_offset)
    H[:3, 3] = cubes[0, :3] + [0.05, 0.03, height]
    start = nearest_ik(H[None], UR5_HOME)[0]
    return Scenario(0, cubes, np.array([True, False, False]), start)


def oracle(dataset: DatasetConfig = DATASET):
    """The exact-state controller of ``dataset``'s cLf."""
    from clfnet.control.controllers import OracleController

    return OracleController(**dataset.clf_scales)


def write_sweep(tmp_path, tiny_store, name="s.yaml", **extra):
    base = tiny_train_config(tiny_store, tmp_path / "runs", trainer={"limit_train_batches": 1})
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(base))
    spec = {
        "study": "tiny",
        "base_config": str(tmp_path / "base.yaml"),
        "trials": 3,
        "max_epochs": 2,
        "pruner_startup_trials": 1,
        "pruner_warmup_epochs": 0,
        "root": str(tmp_path / "runs"),
        "space": {"loss.alpha": {"low": 0.5, "high": 2.0}, "optim.lr": {"low": 1e-4, "high": 1e-3}},
        **extra,
    }
    path = tmp_path / name
    path.write_text(yaml.safe_dump(spec))
    return path


def grasp_regressor(mode="stereo", perception="images", sim=None, **model):
    """A ``GraspRegressor`` with random weights in the scene of ``sim`` (the default scene), its
    ``model`` keys over ``ModelConfig``'s, without refinement unless asked."""
    from clfnet.models.config import ModelConfig
    from clfnet.models.geometry import GraspGeometry
    from clfnet.models.grasp import GraspRegressor

    config = ModelConfig(**{"init": "none", "refine": False, **model})
    return GraspRegressor(config, mode, perception, False, GraspGeometry.from_sim(sim or SimConfig()))


def thesis_regressor(mode="stereo", **model):
    """The thesis's ``ClfRegressor`` with random weights (``model`` keys over the thesis's own)."""
    from clfnet.models.config import ModelConfig
    from clfnet.models.regressor import ClfRegressor

    config = ModelConfig(**{"head": "thesis", "pool": "avg", "refine": False, "init": "none", **model})
    return ClfRegressor(config, mode, "images", False)


def evaluate(controller, dataset: DatasetConfig, **settings) -> dict:
    """The summary of ``Evaluation(dataset, **settings).run(controller)`` (settings by name:
    ``episodes``, ``out_dir``, ``seed``, ``config``, ``record``, ``progress``, ``workers``)."""
    from clfnet.control.runner import Evaluation

    if settings.get("config") is None:
        settings.pop("config", None)
    return Evaluation(dataset, **settings).run(controller).summary
