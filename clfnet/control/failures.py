"""How a reach phase ended, and why one that did not reach failed (the failure classes every
evaluation reports)."""

from __future__ import annotations

import math

import numpy as np

#: Joint limits of the UR5 (and of the URDF): +-2 pi on every joint.
JOINT_LIMIT = 2 * math.pi
#: What the robot must not hit; touching cubes is allowed (knocking one over is not).
FORBIDDEN = ("table", "floor", "wall", "pedestal", "block", "self")
FAILED = ("collision", "joint_limit", "cube_knocked")
#: Why a reach failed, in the order they are tested (``failure_class``).
FAILURE_CLASSES = ("approach", "wrong_cube", "estimate", "stopped_short")


def failed(outcome: str) -> bool:
    """Whether a reach phase that ended so is a failure (no grasp follows)."""
    return outcome.split(":")[0] in FAILED


def failure_class(
    outcome: str, final_error_m: float | None, final_error_deg: float | None, config
) -> str | None:
    """Why a reach phase that ended in ``outcome`` did not reach, from the true state:

    - ``approach``: it ended in a failure on the way (a collision, a joint limit, a knocked cube);
    - ``wrong_cube``: the model's last target was a cube that is not there;
    - ``estimate``: the model's last estimate of its target cube was off by more than the reach
      test (``reach_position`` m or ``reach_angle_deg``), so even a perfect servo could not pass;
    - ``stopped_short``: the estimate was within the reach test (or there was none: the oracle)
      and the servo converged or timed out away from the cube.

    ``config``: the episode settings (an EpisodeConfig: the reach test). ``final_error_m`` and
    ``final_error_deg``: the model's target-cube error at the last control
    step (infinite for an absent cube; None without a cube estimate). None when it reached.
    """
    if outcome == "reached":
        return None
    if failed(outcome):
        return "approach"
    if final_error_m is None:
        return "stopped_short"
    if math.isinf(final_error_m):
        return "wrong_cube"
    if final_error_m > config.reach_position or final_error_deg > config.reach_angle_deg:
        return "estimate"
    return "stopped_short"


def _tilt_deg(quaternion) -> float:
    """Angle (deg) between a cube's z axis and the vertical."""
    x, y, _, _ = quaternion
    return math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (x * x + y * y)))))


def physical_failure(scene, theta: np.ndarray, cubes: np.ndarray, present: np.ndarray, config) -> str | None:
    """Whether the robot hit what it must not, passed a joint limit or knocked a present cube over."""
    hits = [h for h in scene.collisions() if h.split(":")[0] in FORBIDDEN]
    if hits:
        return f"collision:{hits[0].split(':')[0]}"
    if (np.abs(theta) > JOINT_LIMIT).any():
        return "joint_limit"
    top = scene.config.scene.table_top_z
    for pose, here in zip(cubes, present, strict=True):
        if here and (_tilt_deg(pose[3:]) > config.tilt_limit_deg or pose[2] < top):
            return "cube_knocked"
    return None
