"""The scenes of closed-loop episodes: scenario ``index`` of a seed, its cube layout and a start
configuration of the arm, collision-free and with the tool point in view of both cameras.

``train`` uses the cube layout of dataset sample ``index`` of a dataset with this seed (layouts
the network saw), ``heldout`` layouts from a random stream no dataset uses. Both draw the start
from their own stream, so the same seed gives the same scenes for every controller.
"""

from __future__ import annotations

import math

import numpy as np

from clfnet.control.episode import EpisodeConfig
from clfnet.control.protocol import Scenario
from clfnet.data import offplane
from clfnet.data.config import DatasetConfig
from clfnet.data.offplane import OffPlaneConfig
from clfnet.data.sampling import draw_cubes, sample_rng
from clfnet.kinematics import UR5_HOME, euler_to_matrix, nearest_ik
from clfnet.sim.scene import Scene

SCENE_KINDS = ("train", "heldout")
_HELDOUT_STREAM, _START_STREAM = 1, 2  # dataset samples use default_rng([seed, index]): 2 entries


def draw_scenario(
    seed: int,
    index: int,
    kind: str,
    scene: Scene,
    dataset: DatasetConfig,
    config: EpisodeConfig,
    off_plane: OffPlaneConfig | None = None,
):
    """Scenario ``index`` of kind ``train`` or ``heldout``; leaves ``scene`` in its start state.
    ``off_plane``: where the cubes stand off the table's plane (default: ``dataset.off_plane``)."""
    if kind not in SCENE_KINDS:
        raise ValueError(f"scenes must be one of {SCENE_KINDS}, got {kind!r}")
    layout = (
        sample_rng(seed, index) if kind == "train" else np.random.default_rng([seed, _HELDOUT_STREAM, index])
    )
    s, sampling = scene.config.scene, dataset.sampling
    cubes, present = draw_cubes(layout, s, sampling)
    off_plane, blocks = dataset.off_plane if off_plane is None else off_plane, None
    if off_plane.on:
        cubes, blocks = off_plane.draw(offplane.stream(seed, index, kind), cubes, present, s.cube_size)
        scene.set_blocks(cubes, blocks)
    scene.set_cubes(cubes, present)
    rng = np.random.default_rng([seed, _START_STREAM, index])
    for _ in range(config.start_attempts):
        H = draw_tool_pose(rng, s, sampling, config.start_height)
        theta = nearest_ik(H[None], UR5_HOME)[0]
        if theta is None or not upright(theta, config):
            continue
        scene.set_joints(theta, sampling.half_opening)
        if scene.collisions():
            continue
        uv = np.concatenate([scene.project(name, H[None, :3, 3]) for name in ("left", "right")])
        if not in_view(uv, scene.config.camera, config.start_border):
            continue
        return Scenario(index, cubes, present, theta, blocks)
    raise ValueError(
        f"no collision-free start in view found for scenario {index} in {config.start_attempts} tries: "
        f"check episode.start_height {config.start_height} and the workspace"
    )


def draw_tool_pose(rng: np.random.Generator, s, sampling, heights: tuple[float, float]) -> np.ndarray:
    """A tool pose ``(4, 4)`` over the workspace of the scene config ``s``, ``heights`` m above its
    table, turned as the dataset's ``sampling`` turns the samples' tool."""
    H = np.eye(4)
    H[:3, :3] = euler_to_matrix(
        rng.uniform(*sampling.roll), rng.uniform(*sampling.pitch), rng.uniform(*sampling.yaw)
    )
    H[:3, 3] = (
        rng.uniform(*s.workspace_x),
        rng.uniform(*s.workspace_y),
        s.table_top_z + rng.uniform(*heights),
    )
    return H


def in_view(uv: np.ndarray, cam, border: float) -> bool:
    """Whether pixels ``uv (n, 2)`` (NaN behind a camera) all lie inside the camera ``cam``'s
    image by ``border`` of its size."""
    size = np.array([cam.width, cam.height])
    return not np.isnan(uv).any() and (uv >= border * size).all() and (uv <= size - border * size).all()


def upright(theta: np.ndarray, config: EpisodeConfig) -> bool:
    """The posture of the home pose: upper arm above the horizontal, elbow bent up (not nearly straight)."""
    shoulder = (theta[1] + math.pi) % (2 * math.pi) - math.pi
    return -math.pi < shoulder < 0 and config.start_elbow[0] <= theta[2] <= config.start_elbow[1]
