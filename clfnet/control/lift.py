"""The grasp phase of an episode (SPEC §4, step 3): after the reach, close the fingers on a cube,
lift the tool and measure how far the cube rose with it."""

from __future__ import annotations

import numpy as np

from clfnet.kinematics import nearest_ik
from clfnet.sim.scene import Scene


def grasp_and_lift(scene: Scene, cube: int, config, record: bool, frames: list) -> float:
    """Close the fingers on ``cube``, lift the tool; how far (m) the cube rose while held.
    ``config``: the episode's :class:`~clfnet.control.episode.EpisodeConfig`."""
    dt = config.control_period
    theta = scene.joint_angles()
    z0 = scene.cube_poses()[cube, 2]

    def hold(seconds, reference):
        for _ in range(max(1, int(round(seconds / dt)))):
            scene.hold_arm(reference)
            scene.step(config.physics_substeps)
            if record:
                frames.append(scene.image("left"))

    scene.drive_fingers(0.0, config.grip_force)
    hold(config.close_time, theta)
    H = scene.tcp_pose()
    H[2, 3] += config.lift_height
    top = nearest_ik(H[None], theta)[0]
    if top is None:
        return 0.0
    n = max(1, int(round(config.lift_time / dt)))
    for k in range(1, n + 1):
        hold(dt, theta + (top - theta) * k / n)
    hold(config.hold_time, top)
    pose = scene.cube_poses()[cube]
    held = np.linalg.norm(pose[:3] - scene.tcp_pose()[:3, 3]) < scene.config.scene.cube_size
    return float(pose[2] - z0) if held else 0.0
