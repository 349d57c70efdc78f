"""A control barrier function on the table: the reach's joint velocity changed as little as
possible so that the gripper never descends onto the table faster than it can stop.

Following the cLf's gradient (SPEC §4) turns the tool towards the cube's grasp frame while it
moves there; from a start far from that orientation the turn can sweep the fingertips through
the table within a few steps of the start (the oracle's table collisions of seed 1: scenes 1, 4,
59 and 98, the fingers 2-3 cm lower every step). The barrier is the standard safety filter of a
cLf controller (Ames et al., "Control Barrier Function Based Quadratic Programs for Safety
Critical Systems", IEEE TAC 2017): with ``h(theta)`` the gripper's clearance above the table less
a margin, a command ``u`` (rad/s) is kept where ``dh/dtheta . u >= -rate h`` and otherwise
projected onto that half-space, the least change in the joint velocities' Euclidean norm (the
one-constraint QP's closed form). ``h`` falls at most geometrically, at ``rate`` per second,
so it stays positive; where ``h`` is not falling the command is the gradient's, unchanged. In
control steps of 1/30 s a rate of 20/s still lets the clearance fall by two thirds a step, so it
acts on plunges, not on a learned head's quick dips near the cube (docs/results.md).

``h`` is a smooth minimum (a soft-min over ``SOFTMIN_M``) of the heights of points on the
gripper: the corners of both fingers' boxes at the reach's opening and two rings on the palm's
cylinder, by the forward kinematics of :mod:`clfnet.kinematics` (the joint angles are the
robot's own; no camera). The table's height is the one the controller believes: the scene
config's, plus the controller's measured offset where it measures one.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch

from clfnet.kinematics import joint_poses
from clfnet.sim.robot import GRIPPER

#: The soft-min's temperature (m): it lies below the lowest point by at most this times log(points).
SOFTMIN_M = 0.002
#: Points on each palm ring (at the flange and at the palm's end).
PALM_RING = 8


@lru_cache
def gripper_points(half_opening: float) -> torch.Tensor:
    """Points of the gripper in the flange frame (DH frame 6), ``(P, 3)`` float64: the 8 corners of
    each finger's box with its inner face ``half_opening`` m from the tool axis, and two rings of
    the palm's cylinder."""
    g = GRIPPER
    xs = (-g.finger_width / 2, g.finger_width / 2)
    zs = (g.finger_centre_z - g.finger_length / 2, g.finger_centre_z + g.finger_length / 2)
    points = []
    for sign in (1, -1):
        ys = (sign * half_opening, sign * (half_opening + g.finger_thickness))
        points += [(x, y, z) for x in xs for y in ys for z in zs]
    for z in (0.0, g.palm_length):
        for k in range(PALM_RING):
            a = 2 * math.pi * k / PALM_RING
            points.append((g.palm_radius * math.cos(a), g.palm_radius * math.sin(a), z))
    return torch.tensor(points, dtype=torch.float64)


def clearance(
    theta: torch.Tensor, points: torch.Tensor, table_top_z: float, margin: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``h``: the soft-min height of ``points`` (flange frame) above ``table_top_z``, less
    ``margin`` (m), at joint angles ``theta`` ``(..., 6)`` float64; ``(...,)``. And its gradient
    ``dh/dtheta`` ``(..., 6)``, in closed form: joint ``j`` turns the points about the z axis of
    DH frame ``j - 1`` (the base's for the first), so a point ``p`` rises by ``(a_j x (p - o_j))_z``
    per radian, and ``h``'s gradient is the soft-min's weights over the points' rises. No autograd,
    so the exported controller (:mod:`clfnet.export`) computes it in its graph."""
    frames = joint_poses(theta)  # (..., 6, 4, 4)
    flange = frames[..., 5, :, :]
    p = flange[..., :3, :3] @ points.T.to(theta) + flange[..., :3, 3:]  # (..., 3, P)
    z = p[..., 2, :]
    h = -SOFTMIN_M * torch.logsumexp(-z / SOFTMIN_M, dim=-1) - table_top_z - margin
    weights = torch.softmax(-z / SOFTMIN_M, dim=-1)  # d h / d z_p
    base = torch.zeros_like(frames[..., :1, :3, :])  # frame 0: axis z, origin 0
    base[..., 0, 2, 2] = 1.0
    axes_origins = torch.cat([base, frames[..., :5, :3, :]], dim=-3)  # (..., 6, 3, 4)
    a, o = axes_origins[..., :, 2], axes_origins[..., :, 3]  # (..., 6, 3)
    rise = a[..., 0, None] * (p[..., None, 1, :] - o[..., 1, None]) - a[..., 1, None] * (
        p[..., None, 0, :] - o[..., 0, None]
    )  # (..., 6, P)
    return h, (rise * weights[..., None, :]).sum(-1)


def filter_velocity(
    u: torch.Tensor, h: torch.Tensor, dh: torch.Tensor, rate: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The commands ``u`` ``(..., 6)`` (rad/s) made safe for the table of clearance ``h`` ``(...,)``
    and gradient ``dh`` ``(..., 6)``: unchanged where ``dh . u >= -rate h``, else projected onto
    that half-space. Returns the commands and where they changed ``(...,)``."""
    short = -rate * h - (dh * u).sum(-1)  # how much faster h falls than the barrier allows
    norm = (dh * dh).sum(-1)
    changed = (short > 0) & (norm > 0)
    moved = u + (short / norm.clamp(min=torch.finfo(norm.dtype).tiny))[..., None] * dh
    return torch.where(changed[..., None], moved, u), changed


class TableBarrier(torch.nn.Module):
    """The barrier as the loop applies it, for a batch: joint velocities ``(N, 6)`` and joint
    angles ``(N, 6)`` (rad) -> the velocities through :func:`filter_velocity`, clipped again to
    ``max_speed``, and where the barrier changed them ``(N,)``. One module for the closed loop
    (:func:`guard`) and the exported controller."""

    def __init__(self, table_top_z: float, half_opening: float, rate: float, margin: float, max_speed: float):
        super().__init__()
        self.register_buffer("points", gripper_points(half_opening).clone(), persistent=False)
        self.table_top_z, self.rate, self.margin, self.max_speed = table_top_z, rate, margin, max_speed

    @classmethod
    def of(cls, config, table_top_z: float, half_opening: float) -> TableBarrier:
        """The barrier of ``config`` (an :class:`~clfnet.control.episode.EpisodeConfig`:
        ``table_barrier``, ``table_margin``, ``max_speed``) at a table and gripper opening."""
        return cls(table_top_z, half_opening, config.table_barrier, config.table_margin, config.max_speed)

    def forward(self, velocity: torch.Tensor, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        theta = theta.double()
        h, dh = clearance(theta, self.points, self.table_top_z, self.margin)
        u, changed = filter_velocity(velocity.double(), h, dh, self.rate)
        return u.to(velocity.dtype).clamp(-self.max_speed, self.max_speed), changed


def guard(
    velocity: torch.Tensor, theta, table_top_z: float, half_opening: float, config
) -> tuple[torch.Tensor, bool]:
    """An episode's commanded joint velocity ``(6,)`` through the :class:`TableBarrier` of
    ``config`` (an :class:`~clfnet.control.episode.EpisodeConfig`: ``table_barrier``,
    ``table_margin``, ``max_speed``); and whether the barrier changed it."""
    barrier = TableBarrier.of(config, table_top_z, half_opening)
    theta = torch.as_tensor(np.asarray(theta, dtype=np.float64))
    u, changed = barrier(velocity[None], theta[None])
    return u[0], bool(changed[0])
