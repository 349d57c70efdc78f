"""A cube's yaw, and the code the grasp head predicts it as: a cube and its four grasp frames look
the same every 90 degrees, so the yaw is only defined modulo 90 degrees, and ``(cos 4 psi,
sin 4 psi)`` is continuous there (:mod:`clfnet.models.grasp`)."""

from __future__ import annotations

import torch


def yaw_of(quaternions: torch.Tensor) -> torch.Tensor:
    """Yaw (rad) of cube orientations ``(..., 4)`` xyzw: the angle of the cube's x axis about world z."""
    x, y, z, w = quaternions.unbind(-1)
    r00, r10 = 1 - 2 * (y * y + z * z), 2 * (x * y + z * w)
    return torch.atan2(r10, r00)


def yaw_code(yaw: torch.Tensor) -> torch.Tensor:
    """``(cos 4 psi, sin 4 psi)``: the same for yaws 90 degrees apart. ``(...)`` -> ``(..., 2)``."""
    return torch.stack([torch.cos(4 * yaw), torch.sin(4 * yaw)], -1)


def yaw_from_code(code: torch.Tensor) -> torch.Tensor:
    """The yaw in (-45, 45] degrees with this code (any length; ``(..., 2)`` -> ``(...)``)."""
    return torch.atan2(code[..., 1], code[..., 0]) / 4


def yaw_error_deg(yaw: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """|yaw - other| in degrees modulo 90 (a cube's symmetry), in [0, 45]; both in rad."""
    d = 4 * (yaw - other)  # in the code's angle, where the symmetry is a full turn
    return torch.rad2deg(torch.atan2(torch.sin(d), torch.cos(d)).abs() / 4)
