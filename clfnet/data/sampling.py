"""Drawing one sample (SPEC §5): a cube layout, a tool pose near one cube, IK, rejection.

Every sample is a pure function of ``(dataset seed, sample index)``: its random stream is
``numpy.random.default_rng([seed, index])``, so a dataset can be generated in any order, in
shards and by any number of processes, with identical results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clfnet.data import offplane
from clfnet.kinematics import euler_to_matrix, nearest_ik
from clfnet.sim.scene import PARKED_POSE, Scene

NUM_CUBES = 3
#: Positions drawn for one cube before its layout is declared impossible.
MAX_PLACEMENT_TRIES = 1000


@dataclass
class Draw:
    """One accepted configuration and how it was found."""

    joints: np.ndarray  # (6,) rad
    cubes: np.ndarray  # (3, 7) x, y, z, qx, qy, qz, qw (world); absent cubes parked
    present: np.ndarray  # (3,) bool
    anchor: int  # the cube the tool pose was drawn around
    attempts: int  # tool poses drawn, the accepted one included
    rejected_ik: int  # ... that IK could not reach
    rejected_collision: int  # ... whose configuration collided
    blocks: np.ndarray | None = None  # (3, 2) per cube its block's height (m, 0: none) and yaw


def sample_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, index])


def draw_cubes(
    rng: np.random.Generator, scene, sampling, table_top_z: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Cube poses ``(3, 7)`` and presence ``(3,)``: each present with p_present, at least one, no
    overlap, resting on the table top at ``table_top_z`` (default: the scene config's)."""
    table_top_z = scene.table_top_z if table_top_z is None else table_top_z
    while True:
        present = rng.random(NUM_CUBES) < sampling.p_present
        if present.any():
            break
    min_distance = scene.cube_size * math.sqrt(2) + sampling.cube_gap
    cubes = np.tile(np.array(PARKED_POSE), (NUM_CUBES, 1))
    placed: list[np.ndarray] = []
    for k in range(NUM_CUBES):
        if not present[k]:
            continue
        for _ in range(MAX_PLACEMENT_TRIES):
            xy = np.array([rng.uniform(*scene.workspace_x), rng.uniform(*scene.workspace_y)])
            if all(np.linalg.norm(xy - other) >= min_distance for other in placed):
                break
        else:
            raise ValueError(
                f"cannot place {int(present.sum())} cubes {min_distance:.3f} m apart in the workspace "
                f"x {scene.workspace_x}, y {scene.workspace_y}: enlarge it or reduce sampling.cube_gap"
            )
        placed.append(xy)
        yaw = rng.uniform(-math.pi, math.pi)
        cubes[k] = [
            *xy,
            table_top_z + scene.cube_size / 2,
            0.0,
            0.0,
            math.sin(yaw / 2),
            math.cos(yaw / 2),
        ]
    return cubes, present


def draw_tool_pose(rng: np.random.Generator, centre: np.ndarray, sampling) -> np.ndarray:
    """A tool pose (4 x 4) on the upper hemisphere around ``centre``, gripper pointing down."""
    if rng.random() < 0.5:
        radius = abs(rng.normal(0.0, sampling.sigma))
    else:
        radius = rng.uniform(0.0, sampling.r_max)
    z = rng.uniform(0.0, 1.0)  # uniform direction on the upper unit hemisphere
    phi = rng.uniform(0.0, 2 * math.pi)
    direction = np.array([math.sqrt(1 - z * z) * math.cos(phi), math.sqrt(1 - z * z) * math.sin(phi), z])
    H = np.eye(4)
    H[:3, :3] = euler_to_matrix(
        rng.uniform(*sampling.roll), rng.uniform(*sampling.pitch), rng.uniform(*sampling.yaw)
    )
    H[:3, 3] = centre + radius * direction
    return H


#: Tool poses drawn (and solved by IK in one batched call) per round; the first valid one wins.
CANDIDATES_PER_ROUND = 4


def draw_sample(
    seed: int, index: int, scene: Scene, sampling, table_top_z: float | None = None, off_plane=None
) -> Draw:
    """Draw sample ``index`` of the dataset with ``seed``; leaves ``scene`` in that state.
    ``table_top_z``: where the table's top is (a randomised sample's; default the config's);
    ``off_plane``: an :class:`~clfnet.data.offplane.OffPlaneConfig` that is on, or None."""
    rng = sample_rng(seed, index)
    lift = None if off_plane is None else offplane.stream(seed, index)
    attempts = rejected_ik = rejected_collision = 0
    while True:
        cubes, present = draw_cubes(rng, scene.config.scene, sampling, table_top_z)
        blocks = None
        if lift is not None:
            cubes, blocks = off_plane.draw(lift, cubes, present, scene.config.scene.cube_size)
            scene.set_blocks(cubes, blocks)
        scene.set_cubes(cubes, present)
        tried = 0
        while tried < sampling.max_attempts:
            anchors = [int(rng.choice(np.flatnonzero(present))) for _ in range(CANDIDATES_PER_ROUND)]
            poses = np.stack([draw_tool_pose(rng, cubes[a, :3], sampling) for a in anchors])
            for anchor, theta in zip(anchors, nearest_ik(poses, sampling.ik_reference), strict=True):
                attempts, tried = attempts + 1, tried + 1
                if theta is None:
                    rejected_ik += 1
                    continue
                scene.set_joints(theta, sampling.half_opening)
                if scene.collisions():
                    rejected_collision += 1
                    continue
                return Draw(theta, cubes, present, anchor, attempts, rejected_ik, rejected_collision, blocks)


def check_reachable(scene_config, sampling, rise: float = 0.0, grid: int = 5) -> None:
    """Refuse a workspace the gripper cannot reach from above (a grid over it, any of 8 yaws), at
    the plane of resting cubes and, where cubes stand off it, ``rise`` (m) above it."""
    if rise > 0:
        check_reachable(scene_config, sampling, 0.0, grid)
    unreachable = []
    z = scene_config.table_top_z + scene_config.cube_size / 2 + rise
    for x in np.linspace(*scene_config.workspace_x, grid):
        for y in np.linspace(*scene_config.workspace_y, grid):
            for yaw in np.linspace(-math.pi, math.pi, 8, endpoint=False):
                H = np.eye(4)
                H[:3, :3] = euler_to_matrix(math.pi, 0.0, yaw)
                H[:3, 3] = (x, y, z)
                if nearest_ik(H[None], sampling.ik_reference)[0] is not None:
                    break
            else:
                unreachable.append(f"({x:.2f}, {y:.2f})")
    if unreachable:
        raise ValueError(
            f"cube workspace out of reach: the gripper cannot point down at {', '.join(unreachable)} "
            f"(cube centres at z = {z:.3f} m{f', {rise * 1000:.0f} mm off the plane' if rise else ''}); "
            "move or shrink scene.workspace_x/y" + (", or lower off_plane's cubes" if rise else "")
        )
