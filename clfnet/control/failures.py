"""How a reach phase ended, and why one that did not reach failed (the failure classes every
evaluation reports): the tool's errors to the cubes, the physical failures, and the shadow
diagnostics of a learned controller's prediction against the true state."""

from __future__ import annotations

import math

import numpy as np
import torch

from clfnet.lyapunov import ClfResult, cube_clf, grasp_frames

#: Joint limits of the UR5 (and of the URDF): +-2 pi on every joint.
JOINT_LIMIT = 2 * math.pi
#: What the robot must not hit; touching cubes is allowed (knocking one over is not).
FORBIDDEN = ("table", "floor", "wall", "pedestal", "block", "self")
FAILED = ("collision", "joint_limit", "cube_knocked")
#: Why a reach failed, in the order they are tested (``failure_class``).
FAILURE_CLASSES = ("approach", "wrong_cube", "estimate", "stopped_short")
#: Which of the reach test's two bounds an ``estimate`` miss's last estimate broke (``estimate_miss``).
ESTIMATE_MISSES = ("position", "angle", "both")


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


def estimate_miss(final_error_m: float, final_error_deg: float, config) -> str:
    """Which bound of the reach test an ``estimate`` miss's last estimate of its target cube broke
    (the errors as :func:`failure_class` takes them): ``reach_position`` alone (``position``),
    ``reach_angle_deg`` alone (``angle``: the cube's yaw, the position within the test), or both."""
    far = final_error_m > config.reach_position
    turned = final_error_deg > config.reach_angle_deg
    return "both" if far and turned else "position" if far else "angle"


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


def shadow_metrics(theta, true: ClfResult, prediction, cubes, present, scales: dict) -> dict:
    """The shadow diagnostics of one step: the true cLf ``true`` at ``theta`` against a learned
    model's ``prediction`` (a :class:`clfnet.control.protocol.Prediction`; for the grasp head, its
    cubes against the true ``cubes`` too)."""
    from clfnet.models.yaw import yaw_error_deg, yaw_of

    dV, dV_hat = true.dV.numpy(), np.asarray(prediction.dV, dtype=float)
    norm = np.linalg.norm(dV) * np.linalg.norm(dV_hat)
    out = {
        "cosine": float(dV @ dV_hat / norm) if norm > 0 else 0.0,
        "descent": bool(dV @ dV_hat > 0),
    }
    if prediction.cubes is not None:
        target = int(cube_clf(theta, prediction.cubes, prediction.present, **scales).target)
        if present[target]:
            out["target_error_m"] = float(np.linalg.norm(prediction.cubes[target, :3] - cubes[target, :3]))
            yaws = yaw_of(torch.as_tensor(np.stack([prediction.cubes[target, 3:], cubes[target, 3:]])))
            out["target_error_deg"] = float(yaw_error_deg(yaws[0], yaws[1]))
        else:  # it heads for a cube that is not there
            out["target_error_m"], out["target_error_deg"] = math.inf, math.inf
    return out


def grasp_errors(H: np.ndarray, cubes: np.ndarray, present: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cube, the tool's distance (m) to its centroid and the angle (deg) to its nearest grasp frame."""
    G = grasp_frames(torch.from_numpy(cubes)).numpy()  # (3, 4, 4, 4)
    position = np.linalg.norm(cubes[:, :3] - H[:3, 3], axis=-1)
    cos = (np.einsum("ij,ckij->ck", H[:3, :3], G[..., :3, :3]) - 1) / 2  # trace(R_H^T R_G)
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1))).min(-1)
    position[~present], angle[~present] = np.inf, np.inf
    return position, angle
