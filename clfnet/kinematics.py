"""UR5 kinematics (SPEC §2) and the rotations every layer shares: standard DH, batched torch, any
device, differentiable; the inverse kinematics branch nearest a reference; Euler angles and
quaternions to matrices.

Conventions
-----------
- ``theta`` is ``(..., 6)`` joint angles in rad; any leading batch shape.
- ``base`` is the pose of the robot base in the world, ``(4, 4)`` or ``(..., 4, 4)``;
  ``None`` puts the base at the world origin, so frame 6 is UR's flange exactly as in
  UR's published DH table (at zero angles the arm stretches along -x of the base).
- Every pose is a homogeneous ``4 x 4`` matrix in the dtype of ``theta``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# Official UR5 DH parameters: d_i, a_i (metres) and alpha_i (rad), i = 1..6.
UR5_D = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
UR5_A = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
UR5_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

#: Distance along the flange z axis from UR's flange to the point between the fingertips
#: of the simulated 2F-140-class gripper (the tool frame H). The z axis of H is the approach.
TCP_OFFSET_M = 0.20

#: UR's upright "home" pose and the working pose the SPEC calls home (gripper down, in front).
UR5_HOME_UPRIGHT = (0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0)
UR5_HOME = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)

NUM_JOINTS = 6
DESCRIPTOR_SIZE = 72  # 6 joint frames x the 3 x 4 top block of each pose


def validating() -> bool:
    """Whether the value checks that read tensor contents (NaN, zero quaternions, masks) run: in
    eager calls always; not while ``torch.export`` traces a graph, whose shapes are symbolic
    (:mod:`clfnet.export`: the exported network is fed what the eager one was checked on)."""
    return not (torch.compiler.is_exporting() or torch.compiler.is_compiling())


def as_tensor(x, name: str, trailing: tuple[int, ...], dtype=None) -> torch.Tensor:
    """``x`` as a floating tensor whose trailing shape is ``trailing``; a clear ValueError otherwise."""
    t = torch.as_tensor(x, dtype=dtype)
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    if t.ndim < len(trailing) or tuple(t.shape[t.ndim - len(trailing) :]) != trailing:
        want = "(..., " + ", ".join(map(str, trailing)) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if validating() and torch.isnan(t).any():
        raise ValueError(f"{name} contains NaN at {torch.isnan(t).nonzero()[0].tolist()}")
    return t


def joint_poses(theta, base=None) -> torch.Tensor:
    """World poses ``W_T_i = W_T_base A_1 ... A_i`` of the six DH joint frames: ``(..., 6, 4, 4)``.

    ``theta``: ``(..., 6)`` rad. Frame 6 is UR's flange (no tool offset).
    """
    theta = as_tensor(theta, "theta", (NUM_JOINTS,))
    ct, st = torch.cos(theta), torch.sin(theta)
    if base is None:
        T = torch.eye(4, dtype=theta.dtype, device=theta.device).expand(*theta.shape[:-1], 4, 4)
    else:
        T = as_tensor(base, "base", (4, 4)).to(theta).expand(*theta.shape[:-1], 4, 4)
    frames = []
    for i in range(NUM_JOINTS):
        # T A_i = T Rz(theta_i) Tz(d) Tx(a) Rx(alpha), column by column: elementwise only, so a
        # sample's result does not depend on the batch it is computed in (reproducible datasets).
        c, s = ct[..., i, None], st[..., i, None]
        ca, sa, d, a = math.cos(UR5_ALPHA[i]), math.sin(UR5_ALPHA[i]), UR5_D[i], UR5_A[i]
        x, y, z, o = T[..., :, 0], T[..., :, 1], T[..., :, 2], T[..., :, 3]
        x, y = c * x + s * y, c * y - s * x  # Rz(theta_i)
        T = torch.stack([x, ca * y + sa * z, ca * z - sa * y, o + a * x + d * z], dim=-1)
        frames.append(T)
    return torch.stack(frames, dim=-3)


def tool_offset(like: torch.Tensor) -> torch.Tensor:
    """The fixed flange-to-tool transform ``6_T_tcp``: a translation of TCP_OFFSET_M along z."""
    T = torch.eye(4, dtype=like.dtype, device=like.device)
    T[2, 3] = TCP_OFFSET_M
    return T


def tcp_from_joint_poses(poses: torch.Tensor) -> torch.Tensor:
    """The tool frame H from the joint frames of :func:`joint_poses`: ``(..., 4, 4)``."""
    return poses[..., 5, :, :] @ tool_offset(poses)


def tcp_pose(theta, base=None) -> torch.Tensor:
    """World pose ``W_X_H`` of the tool frame (flange plus TCP_OFFSET_M along its z): ``(..., 4, 4)``."""
    return tcp_from_joint_poses(joint_poses(theta, base))


def descriptor_from_joint_poses(poses: torch.Tensor) -> torch.Tensor:
    """Flatten joint frames ``(..., 6, 4, 4)`` to the 72-number descriptor ``(..., 72)``.

    Element ``12*i + 4*r + c`` is entry ``(r, c)`` (r < 3) of the world pose of joint frame ``i+1``.
    """
    return poses[..., :3, :].reshape(*poses.shape[:-3], DESCRIPTOR_SIZE)


def joint_descriptor(theta, base=None) -> torch.Tensor:
    """The 72-number joint descriptor of SPEC §2: ``(..., 72)``.

    For each joint frame in order, the top 3 x 4 block of its world pose, row-major.
    """
    return descriptor_from_joint_poses(joint_poses(theta, base))


def siamese_descriptors(theta, dtheta: float, base=None) -> torch.Tensor:
    """Siamese network input ``(..., 7, 72)``: row 0 at ``theta``, row i at ``theta + dtheta * e_i``."""
    theta = as_tensor(theta, "theta", (NUM_JOINTS,))
    if not math.isfinite(dtheta) or dtheta == 0:
        raise ValueError(f"dtheta must be a finite non-zero step in rad, got {dtheta}")
    steps = torch.cat([torch.zeros(1, NUM_JOINTS), torch.eye(NUM_JOINTS)]).to(theta) * dtheta
    return joint_descriptor(theta.unsqueeze(-2) + steps, base)


def _link(theta: torch.Tensor, i: int) -> torch.Tensor:
    """The link transform ``A_{i+1}(theta)`` for a batch of angles ``(...,)``: ``(..., 4, 4)``."""
    c, s = torch.cos(theta), torch.sin(theta)
    ca, sa, d, a = math.cos(UR5_ALPHA[i]), math.sin(UR5_ALPHA[i]), UR5_D[i], UR5_A[i]
    zero, one = torch.zeros_like(theta), torch.ones_like(theta)
    rows = [
        [c, -s * ca, s * sa, a * c],
        [s, c * ca, -c * sa, a * s],
        [zero, zero + sa, zero + ca, zero + d],
        [zero, zero, zero, one],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def _rigid_inverse(T: torch.Tensor) -> torch.Tensor:
    R, p = T[..., :3, :3], T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ p], -1)
    return torch.cat([top, T[..., 3:, :]], -2)


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def inverse_kinematics(tool_pose, tol: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """All closed-form UR5 solutions for a tool pose ``W_X_H (..., 4, 4)`` (base at the origin).

    Returns ``(theta (..., 8, 6), valid (..., 8))``: the eight branches (2 shoulder x 2 wrist x
    2 elbow), angles wrapped to [-pi, pi). A branch is valid when it exists (the pose is in reach
    and away from the wrist singularity) and FK reproduces the pose to ``tol`` (m and rad).
    """
    H = as_tensor(tool_pose, "tool_pose", (4, 4))
    T = H @ _rigid_inverse(tool_offset(H))  # flange pose W_T_6
    d4, d6 = UR5_D[3], UR5_D[5]
    a2, a3 = UR5_A[1], UR5_A[2]
    # Shoulder: the wrist centre (origin of frame 5) lies at height d4 along z_1 = (s1, -c1, 0).
    p05 = T[..., :3, 3] - d6 * T[..., :3, 2]
    r = torch.hypot(p05[..., 0], p05[..., 1]).clamp_min(1e-12)
    psi = torch.atan2(p05[..., 1], p05[..., 0])
    off = torch.asin((d4 / r).clamp(-1, 1))
    theta1 = torch.stack([psi + off, psi + math.pi - off], -1)  # (..., 2)
    T16 = _rigid_inverse(_link(theta1, 0)) @ T[..., None, :, :]  # (..., 2, 4, 4)
    # Wrist: R_16 = Rz(theta2 + theta3 + theta4) Ry(-theta5) Rz(theta6), a ZYZ decomposition.
    R = T16[..., None, :3, :3]  # (..., 2, 1, 3, 3)
    sign = torch.tensor([1.0, -1.0], dtype=H.dtype, device=H.device)
    s_beta = sign * torch.sqrt((1 - R[..., 2, 2] ** 2).clamp_min(0))  # (..., 2, 2)
    safe = torch.where(s_beta.abs() < 1e-9, torch.ones_like(s_beta), s_beta)
    beta = torch.atan2(s_beta, R[..., 2, 2])
    phi = torch.atan2(R[..., 1, 2] / safe, R[..., 0, 2] / safe)
    theta6 = torch.atan2(R[..., 2, 1] / safe, -R[..., 2, 0] / safe)
    theta5 = -beta
    # Elbow: frame 3's origin in frame 1 solves a planar two-link problem.
    T14 = T16[..., None, :, :] @ _rigid_inverse(_link(theta5, 4) @ _link(theta6, 5))
    x, y = T14[..., 0, 3], T14[..., 1, 3]
    c3 = (x**2 + y**2 - a2**2 - a3**2) / (2 * a2 * a3)
    theta3 = sign * torch.acos(c3.clamp(-1, 1))[..., None]  # (..., 2, 2, 2)
    theta2 = torch.atan2(y, x)[..., None] - torch.atan2(a3 * torch.sin(theta3), a2 + a3 * torch.cos(theta3))
    theta4 = phi[..., None] - theta2 - theta3
    shape = theta3.shape
    theta = torch.stack(
        [
            theta1[..., :, None, None].expand(shape),
            theta2,
            theta3,
            theta4,
            theta5[..., None].expand(shape),
            theta6[..., None].expand(shape),
        ],
        -1,
    ).flatten(-4, -2)  # (..., 8, 6)
    theta = _wrap(theta)
    reached = tcp_pose(theta)
    err = (reached - H[..., None, :, :]).abs().amax((-1, -2))
    # Out of reach, the clamps above give wrong angles that the FK check rejects; at the wrist
    # singularity (sin theta5 = 0) the split between theta4 and theta6 is arbitrary: rejected too.
    nonsingular = (s_beta.abs() > 1e-6)[..., None].expand(shape).flatten(-3)
    valid = (err < tol) & nonsingular
    return theta, valid


def nearest_ik(H: np.ndarray, reference) -> list[np.ndarray | None]:
    """For tool poses ``H (k, 4, 4)``, the IK solution nearest (wrapped joint distance) to
    ``reference`` for each, or None where the pose is out of reach."""
    theta, valid = inverse_kinematics(torch.from_numpy(H))
    ref = torch.tensor(reference, dtype=theta.dtype)
    diff = torch.remainder(theta - ref + math.pi, 2 * math.pi) - math.pi
    best = diff.norm(dim=-1).masked_fill(~valid, math.inf).argmin(-1)
    nearest = (ref + diff[torch.arange(len(H)), best]).numpy()  # the representative nearest the reference
    reachable = valid.any(-1).tolist()
    return [nearest[i] if reachable[i] else None for i in range(len(H))]


# --- rotations ---------------------------------------------------------------------------------
def euler_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` (pybullet's Euler convention)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rotation_matrices(omega: torch.Tensor) -> torch.Tensor:
    """Rotation vectors ``(..., 3)`` (axis times angle, rad) -> rotation matrices ``(..., 3, 3)`` (Rodrigues)."""
    omega = omega.double()
    angle = omega.norm(dim=-1, keepdim=True)
    axis = omega / angle.clamp(min=1e-12)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*omega.shape[:-1], 3, 3)
    s, c = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(K)
    return eye + s * K + (1 - c) * K @ K


def quaternion_to_matrix(q) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` from unit quaternions ``(..., 4)`` in ``(x, y, z, w)`` order."""
    q = as_tensor(q, "quaternion", (4,))
    norm = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    if validating() and (norm < 1e-8).any():
        raise ValueError("quaternion of zero length: give unit quaternions (x, y, z, w)")
    x, y, z, w = (q / norm).unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
