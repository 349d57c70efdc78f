"""UR5 forward kinematics (SPEC §2): standard DH, batched torch, any device, differentiable.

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


def as_tensor(x, name: str, trailing: tuple[int, ...], dtype=None) -> torch.Tensor:
    """``x`` as a floating tensor whose trailing shape is ``trailing``; a clear ValueError otherwise."""
    t = torch.as_tensor(x, dtype=dtype)
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    if t.ndim < len(trailing) or tuple(t.shape[t.ndim - len(trailing) :]) != trailing:
        want = "(..., " + ", ".join(map(str, trailing)) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if torch.isnan(t).any():
        raise ValueError(f"{name} contains NaN at {torch.isnan(t).nonzero()[0].tolist()}")
    return t


def link_constants(like: torch.Tensor) -> torch.Tensor:
    """The constant part ``Tz(d_i) Tx(a_i) Rx(alpha_i)`` of each link transform: ``(6, 4, 4)``."""
    M = torch.zeros(NUM_JOINTS, 4, 4, dtype=torch.float64)
    for i, (d, a, alpha) in enumerate(zip(UR5_D, UR5_A, UR5_ALPHA, strict=True)):
        ca, sa = math.cos(alpha), math.sin(alpha)
        M[i] = torch.tensor(
            [[1, 0, 0, a], [0, ca, -sa, 0], [0, sa, ca, d], [0, 0, 0, 1]], dtype=torch.float64
        )
    return M.to(dtype=like.dtype, device=like.device)


def joint_poses(theta, base=None) -> torch.Tensor:
    """World poses ``W_T_i = W_T_base A_1 ... A_i`` of the six DH joint frames: ``(..., 6, 4, 4)``.

    ``theta``: ``(..., 6)`` rad. Frame 6 is UR's flange (no tool offset).
    """
    theta = as_tensor(theta, "theta", (NUM_JOINTS,))
    M = link_constants(theta)
    ct, st = torch.cos(theta), torch.sin(theta)
    if base is None:
        T = torch.eye(4, dtype=theta.dtype, device=theta.device).expand(*theta.shape[:-1], 4, 4)
    else:
        T = as_tensor(base, "base", (4, 4)).to(theta).expand(*theta.shape[:-1], 4, 4)
    frames = []
    for i in range(NUM_JOINTS):
        # A_i = Rz(theta_i) M_i. Right-multiplying by Rz only mixes the first two columns,
        # and M_i is shared by the batch, so each joint is a few elementwise ops and one GEMM.
        c, s = ct[..., i, None], st[..., i, None]
        x, y = T[..., :, 0], T[..., :, 1]
        T = torch.stack([c * x + s * y, c * y - s * x, T[..., :, 2], T[..., :, 3]], dim=-1) @ M[i]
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
