"""The control Lyapunov function of SPEC §3 and the velocity controller of SPEC §4.

For a tool frame ``H = W_X_H(theta)`` and a grasp frame ``G``, with ``H_X_G = H^-1 G =
[[R, p], [0, 1]]``::

    V_G = ||R - I||_F^2 + (p_x^2 + p_y^2) / lambda^2 + p_z^2 / lambda_a^2

with lambda = ``position_scale`` and lambda_a = ``approach_scale`` (metres), and the compound
cLf is the minimum over the present targets. ``position_scale=approach_scale=1.0`` is the
thesis's literal formula; 0.25 m balances rotation and translation (SPEC §3). ``p`` is in the
tool frame, so p_z is the error along the gripper's approach axis. Weighting it less
(lambda_a = 0.5 m) makes the lateral error vanish first and the gripper come down along its own
axis: with the isotropic form the vertical error decays fastest along the joint-space gradient,
the last centimetres run sideways at cube height, and the open fingers land on the cube or the
table (issue 5). ``approach_scale=position_scale`` gives the isotropic form of SPEC §3.

The gradient is analytic and exact. With joint i turning about the world axis ``z_{i-1}``
through ``o_{i-1}`` (the origin and z axis of DH frame i-1; frame 0 is the base)::

    dV/dtheta_i = -2 [ z_{i-1} . vee(R_G R_H^T - R_H R_G^T) + d . v_i / lambda^2
                       + c (a . d) (a . v_i - (z_{i-1} x a) . d) ]

where ``R_H, t_H`` and ``R_G, g`` are the world rotations and origins of H and G, ``vee`` maps
a skew matrix to its axial vector, ``d = g - t_H``, ``v_i = z_{i-1} x (t_H - o_{i-1})`` is the
tool point's velocity per unit joint speed, ``a`` is the tool's z axis (the third column of
R_H) and ``c = 1/lambda_a^2 - 1/lambda^2``. Derived from ``dH/dtheta_i = xi_i^ H``;
the tests check it against float64 finite differences and autograd.

Quaternions are ``(x, y, z, w)`` throughout (pybullet's order).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from clfnet.kinematics import (
    NUM_JOINTS,
    as_tensor,
    joint_poses,
    quaternion_to_matrix,
    tcp_from_joint_poses,
    validating,
)

#: Length (m) in whose units the translation error across the tool axis is measured (SPEC §3).
DEFAULT_POSITION_SCALE = 0.25
#: Length (m) in whose units the translation error along the tool's approach axis is measured.
DEFAULT_APPROACH_SCALE = 0.5
#: A cube has four grasp frames, one per 90 degree turn about its vertical axis.
GRASPS_PER_CUBE = 4


class ClfResult(NamedTuple):
    """Labels of the compound cLf for a batch of configurations.

    V (...): the compound cLf, ``min_j V_j`` over present targets.
    dV (..., 6): exact ``dV/dtheta`` of the minimising target.
    V_j (..., n): every target's value; +inf for absent targets.
    target (...): index of the minimising target (int64).
    margin (...): second smallest minus smallest V_j; +inf with a single present target.
    """

    V: torch.Tensor
    dV: torch.Tensor
    V_j: torch.Tensor
    target: torch.Tensor
    margin: torch.Tensor


def _position_weights(position_scale: float, approach_scale: float) -> tuple[float, float]:
    """``(1 / lambda^2, c = 1 / lambda_a^2 - 1 / lambda^2)``, after checking both lengths."""
    for name, value in (("position_scale", position_scale), ("approach_scale", approach_scale)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive length in metres, got {value!r}")
    return 1 / position_scale**2, 1 / approach_scale**2 - 1 / position_scale**2


def _position_values(d: torch.Tensor, axis: torch.Tensor, weights: tuple[float, float]) -> torch.Tensor:
    """``|d|^2 / lambda^2 + c (axis . d)^2`` for world offsets ``d`` and tool z axes ``axis`` (..., 3)."""
    w, c = weights
    return w * (d**2).sum(-1) + c * ((axis * d).sum(-1) ** 2)


def _frames(grasp_frames, like: torch.Tensor, trailing=(4, 4)) -> torch.Tensor:
    G = as_tensor(grasp_frames, "grasp_frames", trailing).to(dtype=like.dtype, device=like.device)
    if G.ndim == len(trailing) or G.shape[-len(trailing) - 1] == 0:
        raise ValueError(f"grasp_frames has an empty target set (shape {tuple(G.shape)}): give at least one")
    return G


def _frame_values(H: torch.Tensor, G: torch.Tensor, weights: tuple[float, float]) -> torch.Tensor:
    """``V`` of every frame in ``G (..., m, 4, 4)`` for tool frames ``H (..., 4, 4)``: ``(..., m)``.

    Both must be rigid transforms (orthonormal rotations), as FK and :func:`grasp_frames` give.
    """
    R_H, t_H = H[..., None, :3, :3], H[..., None, :3, 3]
    R_G, g = G[..., :3, :3], G[..., :3, 3]
    # For rotations, ||R_H^T R_G - I||^2 = 6 - 2 tr(R_H^T R_G), and the trace is the
    # elementwise sum of R_H * R_G: no 3 x 3 products needed. p = R_H^T (g - t_H), so
    # ||p|| = ||g - t_H|| and p_z = (tool z axis) . (g - t_H).
    rot = 6 - 2 * (R_H * R_G).sum((-1, -2))
    return rot + _position_values(g - t_H, R_H[..., :, 2], weights)


def _vee(S: torch.Tensor) -> torch.Tensor:
    return torch.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], dim=-1)


def _frame_gradient(
    poses: torch.Tensor, H: torch.Tensor, G: torch.Tensor, base, weights: tuple[float, float]
):
    """Exact ``dV/dtheta (..., 6)`` of one grasp frame ``G (..., 4, 4)`` per sample."""
    if base is None:
        base0 = torch.eye(4, dtype=poses.dtype, device=poses.device).expand(*poses.shape[:-3], 4, 4)
    else:
        base0 = base.expand(*poses.shape[:-3], 4, 4)
    prev = torch.cat([base0[..., None, :, :], poses[..., :-1, :, :]], dim=-3)  # frames 0..5
    z, o = prev[..., :3, 2], prev[..., :3, 3]  # (..., 6, 3) joint axes and points
    R_H, t_H = H[..., :3, :3], H[..., :3, 3]
    R_G, g = G[..., :3, :3], G[..., :3, 3]
    M = (R_G[..., :, None, :] * R_H[..., None, :, :]).sum(-1)  # R_G R_H^T, elementwise
    a_world = _vee(M - M.transpose(-1, -2))  # (..., 3)
    tool_velocity = torch.linalg.cross(z, t_H[..., None, :] - o)  # (..., 6, 3)
    w, c = weights
    d, axis = (g - t_H)[..., None, :], R_H[..., None, :, 2]
    rot = (z * a_world[..., None, :]).sum(-1)
    pos = (tool_velocity * d).sum(-1)
    along = (axis * d).sum(-1)  # p_z; it changes as the point moves and as the axis turns
    d_along = (axis * tool_velocity).sum(-1) - (torch.linalg.cross(z, axis.expand_as(z)) * d).sum(-1)
    return -2 * (rot + w * pos + c * along * d_along)


def _present_mask(present, shape, device) -> torch.Tensor | None:
    if present is None:
        return None
    mask = torch.as_tensor(present, device=device)
    if mask.dtype != torch.bool:
        raise ValueError(f"present must be a bool mask, got dtype {mask.dtype}")
    try:
        mask = mask.expand(shape)
    except RuntimeError:
        raise ValueError(
            f"present of shape {tuple(mask.shape)} does not match targets {tuple(shape)}"
        ) from None
    if validating() and not mask.any(-1).all():
        bad = (~mask.any(-1)).nonzero()[0].tolist()
        raise ValueError(f"no target is present for sample {bad}: every sample needs at least one")
    return mask


#: A cube with another's centre at least this much (m) above its own is covered (no target) where
#: that other cube is also nearer to it horizontally than half the rise: a cube stacked on it.
#: Cubes resting on one plane never cover each other, so every plain scene's labels are unchanged.
COVER_MIN_RISE = 0.01


def uncovered(cube_poses, present=None) -> torch.Tensor:
    """The targets ``(..., n)`` bool: the present cubes no other present cube sits on (the gripper
    cannot close on a cube from above with another on top of it; clfnet.data.offplane)."""
    cubes = torch.as_tensor(cube_poses)
    mask = torch.ones(cubes.shape[:-1], dtype=torch.bool, device=cubes.device)
    if present is not None:
        mask = mask & torch.as_tensor(present, device=cubes.device)
    rise = cubes[..., None, :, 2] - cubes[..., :, None, 2]  # [j, i]: how far cube i is above cube j
    apart = torch.linalg.vector_norm(cubes[..., None, :, :2] - cubes[..., :, None, :2], dim=-1)
    on_top = (rise >= COVER_MIN_RISE) & (apart < rise / 2) & mask[..., None, :]
    return mask & ~on_top.any(-1)


def _compound(V_j: torch.Tensor, present) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    mask = _present_mask(present, V_j.shape, V_j.device)
    if mask is not None:
        V_j = V_j.masked_fill(~mask, math.inf)
    if V_j.shape[-1] == 1:
        V, target = V_j[..., 0], torch.zeros(V_j.shape[:-1], dtype=torch.long, device=V_j.device)
        return V_j, V, target, torch.full_like(V, math.inf)
    two = torch.topk(V_j, 2, dim=-1, largest=False)
    V, target = two.values[..., 0], two.indices[..., 0]
    return V_j, V, target, two.values[..., 1] - V


def _gather_frame(G: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``G (..., m, 4, 4)`` at ``index (...)``: ``(..., 4, 4)``."""
    G = G.expand(*index.shape, *G.shape[-3:])
    return torch.gather(G, -3, index[..., None, None, None].expand(*index.shape, 1, 4, 4))[..., 0, :, :]


def _prepare(theta, base):
    poses = joint_poses(theta, base)
    base_t = None if base is None else as_tensor(base, "base", (4, 4)).to(poses)
    return poses, tcp_from_joint_poses(poses), base_t


def clf(
    theta,
    grasp_frames,
    present=None,
    base=None,
    position_scale=DEFAULT_POSITION_SCALE,
    approach_scale=DEFAULT_APPROACH_SCALE,
) -> ClfResult:
    """Compound cLf over ``n`` target frames.

    theta: ``(..., 6)`` rad. grasp_frames: ``(..., n, 4, 4)`` world poses (leading shape broadcasts
    with theta's). present: optional bool ``(..., n)``; absent targets are ignored (V_j = +inf).
    """
    weights = _position_weights(position_scale, approach_scale)
    poses, H, base_t = _prepare(theta, base)
    G = _frames(grasp_frames, H)
    V_j, V, target, margin = _compound(_frame_values(H, G, weights), present)
    dV = _frame_gradient(poses, H, _gather_frame(G, target), base_t, weights)
    return ClfResult(V, dV, V_j, target, margin)


def _grasp_frame(cube_poses: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Grasp frame number ``k`` (0..3, broadcast with the batch) of cubes ``(..., 7)``: ``(..., 4, 4)``."""
    R = quaternion_to_matrix(cube_poses[..., 3:])
    angle = k.to(cube_poses.dtype) * (math.pi / 2)
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    x, y, z = R[..., 0], R[..., 1], R[..., 2]  # the cube's axes (columns of R_cube)
    # R_cube Rz(k pi/2) Rx(pi) = R_cube [[c, s, 0], [s, -c, 0], [0, 0, -1]], column by column.
    shape = torch.broadcast_shapes(cube_poses.shape[:-1], k.shape)
    G = torch.zeros(*shape, 4, 4, dtype=cube_poses.dtype, device=cube_poses.device)
    G[..., :3, 0] = c * x + s * y
    G[..., :3, 1] = s * x - c * y
    G[..., :3, 2] = -z
    G[..., :3, 3] = cube_poses[..., :3]
    G[..., 3, 3] = 1
    return G


def grasp_frames(cube_poses) -> torch.Tensor:
    """The four grasp frames of each cube: ``(..., n, 4, 4, 4)`` from ``cube_poses (..., n, 7)``.

    A cube pose is its centroid (x, y, z) in metres and its orientation quaternion (x, y, z, w),
    both in the world frame. Grasp frame k has its origin at the centroid, its z axis along the
    cube's -z (down, for an upright cube) and its x axis along the cube's x turned by k * 90
    degrees about the cube's z: ``R_k = R_cube Rz(k pi/2) Rx(pi)``.
    """
    poses = as_tensor(cube_poses, "cube_poses", (7,))
    k = torch.arange(GRASPS_PER_CUBE, device=poses.device)
    return _grasp_frame(poses[..., None, :], k)


def _cube_grasp_values(H: torch.Tensor, cubes: torch.Tensor, weights: tuple[float, float]):
    """Per cube, the smallest V over its four grasp frames and which frame gives it.

    With ``Q = R_cube^T R_H`` the grasp frame ``R_cube Rz(k pi/2) Rx(pi)`` has
    ``tr(R_H^T R_G) = c_k (Q00 - Q11) + s_k (Q01 + Q10) - Q22``, so the best of the four is
    ``max(|u|, |w|)`` with ``u = Q00 - Q11``, ``w = Q01 + Q10``: no frames are materialised.
    Returns ``V (..., n)`` and the frame index ``k (..., n)`` in 0..3.
    """
    R = quaternion_to_matrix(cubes[..., 3:])
    h = H[..., None, :3, :3]  # (..., 1, 3, 3), broadcast over cubes

    def q(a, b):  # Q_ab = (cube axis a) . (tool axis b)
        return (R[..., :, a] * h[..., :, b]).sum(-1)

    u, w = q(0, 0) - q(1, 1), q(0, 1) + q(1, 0)
    # k = 0, 1, 2, 3 give u, w, -u, -w.
    best = torch.stack([u, w, -u, -w], -1).max(-1)
    rot = 6 - 2 * (best.values - q(2, 2))
    pos = _position_values(cubes[..., :3] - H[..., None, :3, 3], h[..., :, 2], weights)
    return rot + pos, best.indices


def cube_clf(
    theta,
    cube_poses,
    present=None,
    base=None,
    position_scale=DEFAULT_POSITION_SCALE,
    approach_scale=DEFAULT_APPROACH_SCALE,
) -> ClfResult:
    """Compound cLf with one entry per cube; each cube's V_j is the smallest over its 4 grasp frames.

    theta: ``(..., 6)`` rad. cube_poses: ``(..., n, 7)`` position (m) + quaternion xyzw, world frame.
    present: optional bool ``(..., n)``. This is what the dataset labels and the oracle use.
    Equal to :func:`clf` over :func:`grasp_frames` with each cube's four frames min-reduced.
    """
    weights = _position_weights(position_scale, approach_scale)
    poses, H, base_t = _prepare(theta, base)
    cubes = as_tensor(cube_poses, "cube_poses", (7,)).to(H)
    if cubes.ndim == 1 or cubes.shape[-2] == 0:
        raise ValueError(
            f"cube_poses has an empty target set (shape {tuple(cubes.shape)}): give at least one"
        )
    V_cube, frame = _cube_grasp_values(H, cubes, weights)
    V_j, V, target, margin = _compound(
        V_cube, uncovered(cubes, _present_mask(present, V_cube.shape, H.device))
    )
    cube = torch.gather(cubes.expand(*V_j.shape, 7), -2, target[..., None, None].expand(*target.shape, 1, 7))
    k = torch.gather(frame.expand(V_j.shape), -1, target[..., None])[..., 0]
    G = _grasp_frame(cube[..., 0, :], k)
    dV = _frame_gradient(poses, H, G, base_t, weights)
    return ClfResult(V, dV, V_j, target, margin)


def velocity_command(V, dV, max_speed: float = 1.0) -> torch.Tensor:
    """Joint velocities ``-min(1/V, 1) dV`` (rad/s), each clipped to ``+-max_speed`` (SPEC §4).

    V: ``(...)``; dV: ``(..., 6)``. Returns ``(..., 6)``.
    """
    dV = as_tensor(dV, "dV", (NUM_JOINTS,))
    V = torch.as_tensor(V, dtype=dV.dtype, device=dV.device)
    if not (math.isfinite(max_speed) and max_speed > 0):
        raise ValueError(f"max_speed must be a positive speed in rad/s, got {max_speed}")
    if validating() and ((V < 0).any() or torch.isnan(V).any()):
        raise ValueError("V must be non-negative and not NaN")
    mu = torch.clamp(1.0 / V, max=1.0)  # 1/0 = inf clamps to 1
    return (-mu[..., None] * dV).clamp(-max_speed, max_speed)
