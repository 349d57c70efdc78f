"""The fusion of a grasp head's per-step cube estimates over an episode (issue 22).

The cubes do not move until one is grasped or knocked, so a grasp head's per-step estimates of
each cube can be pooled over the episode: the learned controller
(:meth:`clfnet.control.controllers.LearnedController.fused`) then follows the exact cLf of the
fused cubes instead of this step's. A cube that is seen to move (a push) starts afresh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class FusionConfig:
    """How ``CubeFusion`` pools a cube's estimates: an estimate more than ``gate_m`` from the
    fused one is held out; ``moved_steps`` of them in a row mean the cube moved, and its fusion
    starts afresh from there."""

    gate_m: float = 0.03
    moved_steps: int = 3

    def check(self) -> None:
        if not (isinstance(self.gate_m, int | float) and math.isfinite(self.gate_m) and self.gate_m > 0):
            raise ValueError(f"the fusion gate must be a positive distance in metres, got {self.gate_m!r}")
        if not (isinstance(self.moved_steps, int) and self.moved_steps >= 1):
            raise ValueError(f"the fusion's moved_steps must be a positive integer, got {self.moved_steps!r}")


class CubeFusion:
    """Running, confidence-weighted means of a grasp head's per-step estimates of each cube.

    Per cube: the table position (the head's normalised x, y) and the yaw code (cos 4 psi,
    sin 4 psi) are averaged with the weight sigmoid(presence logit), the code as unit vectors (a
    circular mean, right across the code's wrap-around); the presence logit is a plain mean. One
    step after ``reset`` it returns its input exactly. ``scale`` (m per normalised unit, x and y)
    measures the gate in metres.
    """

    def __init__(self, config: FusionConfig, scale: tuple[float, float]):
        config.check()
        self.config = config
        self.scale = torch.tensor(scale, dtype=torch.float64)
        self.reset()

    def reset(self) -> None:
        """Forget every estimate: the next call starts the fusion of a new episode."""
        # Per cube, once the first estimate came: the weighted sums of xy and of the unit code,
        # the sum of weights, the sum and count of logits, and the estimates held out in a row.
        self.xy = self.code = self.weight = self.logit = self.count = self.outliers = None

    def __call__(self, xy: torch.Tensor, code: torch.Tensor, logit: torch.Tensor):
        """One step's estimates ``xy (3, 2)``, ``code (3, 2)``, ``logit (3,)`` -> the fused ones."""
        xy, code, logit = xy.double(), code.double(), logit.double()
        unit = code / code.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        w = torch.sigmoid(logit).clamp(min=1e-9)  # never 0: a lone estimate of an absent cube still counts
        if self.xy is None:
            fresh = torch.ones_like(logit, dtype=torch.bool)
            self.xy, self.code = torch.zeros_like(xy), torch.zeros_like(unit)
            self.weight, self.logit = torch.zeros_like(w), torch.zeros_like(logit)
            self.count, self.outliers = torch.zeros_like(logit), torch.zeros_like(logit)
        else:
            mean = self.xy / self.weight[:, None]
            far = ((xy - mean) * self.scale).norm(dim=-1) > self.config.gate_m
            self.outliers = torch.where(far, self.outliers + 1, torch.zeros_like(self.outliers))
            fresh = self.outliers >= self.config.moved_steps  # seen to move: start afresh
            use = ~far | fresh
            w = torch.where(use, w, torch.zeros_like(w))
        keep = (~fresh).double()
        self.xy = self.xy * keep[:, None] + w[:, None] * xy
        self.code = self.code * keep[:, None] + w[:, None] * unit
        self.weight = self.weight * keep + w
        counted = (w > 0).double()
        self.logit = self.logit * keep + logit * counted
        self.count = self.count * keep + counted
        self.outliers = torch.where(fresh, torch.zeros_like(self.outliers), self.outliers)
        return self.xy / self.weight[:, None], self.code, self.logit / self.count


#: m: how far the tool must be from a cube for ``YawHold`` to take that step's estimate of its yaw.
FAR_M = 0.15


class YawHold:
    """Each cube's yaw as the head saw it from afar: the circular mean of its yaw codes estimated
    while the tool was at least ``far_m`` from the cube's estimated centre; until the first such
    estimate, this step's. Measured (docs/results.md, "The yaw from afar"): the glimpse grid's yaw
    error grows as the gripper nears the cube and enters its glimpses, so the steps that decide
    the reach are the ones whose yaw is worst; the tool recipe's is as bad from afar, and the hold
    cost it 10 points of reach; on the grid it traded yaw misses for position misses (-1.3
    points of 300 scenes, p = 0.52). The position stays this step's (the arm keeps
    looking where the cube is); the yaw is trusted not to turn until the cube is grasped, which
    a push (a slide) keeps."""

    def __init__(self, far_m: float = FAR_M):
        if not (isinstance(far_m, int | float) and math.isfinite(far_m) and far_m > 0):
            raise ValueError(f"the yaw hold's distance must be a positive distance in metres, got {far_m!r}")
        self.far_m = far_m
        self.reset()

    def reset(self) -> None:
        self.code = None  # per cube, the sum of the unit codes seen from afar

    def __call__(self, code: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
        """One step's yaw codes ``(3, 2)`` and the tool's distance to each cube ``(3,)`` (m) -> the
        codes to use (float64)."""
        code = code.double()
        unit = code / code.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        far = (distance.double() >= self.far_m)[:, None]
        seen = unit * far
        self.code = seen if self.code is None else self.code + seen
        return torch.where(self.code.norm(dim=-1, keepdim=True) > 1e-9, self.code, code)


def hold_yaws(holds: list[YawHold], pred, model, joints: torch.Tensor):
    """``pred`` (a grasp head's batch, one row per lane) with each lane's held yaw codes; the
    distances are from the tool centre point (forward kinematics of ``joints``) to each cube as
    the table plane places it."""
    from clfnet.kinematics import tcp_pose

    tool = tcp_pose(joints)[:, :3, 3]
    cubes = model.cube_poses(pred).cpu()[..., :3]
    distance = (cubes - tool[:, None]).norm(dim=-1)
    code = torch.stack([hold(pred.yaw_code[i].cpu(), distance[i]) for i, hold in enumerate(holds)])
    return pred._replace(yaw_code=code.to(pred.yaw_code))


class PresenceHold:
    """Which cubes are on the table, from the whole episode: a cube is present while the mean of
    its presence logits over the episode's steps so far is positive (the presence rule of
    ``CubeFusion``, without pooling the positions). This step's logit alone drops below zero for
    a cube the open fingers straddle (docs/results.md, "The settle's drift"): the cube leaves the
    cLf's target set and the servo drives to another. Cubes do not leave the table until one is
    grasped, which ends the servo."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.sum, self.count = None, 0  # per cube, the sum of the logits so far

    def __call__(self, logit: torch.Tensor) -> torch.Tensor:
        """One step's logits ``(3,)`` -> the episode's mean logits (float64)."""
        logit = logit.double()
        self.sum = logit if self.sum is None else self.sum + logit
        self.count += 1
        return self.sum / self.count


def hold_presences(holds: list[PresenceHold], pred):
    """``pred`` (a grasp head's batch, one row per lane) with each lane's presence logits
    averaged over its episode so far."""
    logit = torch.stack([hold(pred.logit[i].cpu()) for i, hold in enumerate(holds)])
    return pred._replace(logit=logit.to(pred.logit))
