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
