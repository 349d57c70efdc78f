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


def clearance(theta, points: torch.Tensor, table_top_z: float, margin: float) -> tuple[float, np.ndarray]:
    """``h``: the soft-min height of ``points`` (flange frame) above ``table_top_z``, less
    ``margin`` (m), at joint angles ``theta`` (6,); and its gradient ``dh/dtheta`` (6,)."""
    theta = torch.as_tensor(np.asarray(theta, dtype=np.float64)).requires_grad_(True)
    flange = joint_poses(theta)[5]
    z = flange[2, :3] @ points.T + flange[2, 3]
    h = -SOFTMIN_M * torch.logsumexp(-z / SOFTMIN_M, dim=0) - table_top_z - margin
    h.backward()
    return float(h.detach()), theta.grad.numpy()


def filter_velocity(
    u: np.ndarray, theta, points: torch.Tensor, table_top_z: float, margin: float, rate: float
) -> tuple[np.ndarray, bool]:
    """The command ``u`` (rad/s) made safe for the table: unchanged where ``dh . u >= -rate h``,
    else its projection onto that half-space. Returns the command and whether it changed."""
    h, dh = clearance(theta, points, table_top_z, margin)
    short = -rate * h - float(dh @ u)  # how much faster h falls than the barrier allows
    norm = float(dh @ dh)
    if short <= 0 or norm == 0:
        return u, False
    return u + (short / norm) * dh, True


def guard(
    velocity: torch.Tensor, theta, table_top_z: float, half_opening: float, config
) -> tuple[torch.Tensor, bool]:
    """An episode's commanded joint velocity through :func:`filter_velocity` with the barrier of
    ``config`` (an :class:`~clfnet.control.episode.EpisodeConfig`: ``table_barrier``, ``table_margin``)
    and clipped again to its ``max_speed``; and whether the barrier changed it."""
    points = gripper_points(half_opening)
    u, changed = filter_velocity(
        velocity.double().numpy(), theta, points, table_top_z, config.table_margin, config.table_barrier
    )
    return torch.from_numpy(u).to(velocity.dtype).clamp(-config.max_speed, config.max_speed), changed
