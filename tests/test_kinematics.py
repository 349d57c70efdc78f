import math

import numpy as np
import pytest
import torch

from clfnet import kinematics as K


def dh_product_numpy(theta):
    """Independent reference: the literal product Rz Tz Tx Rx of the UR5 DH table, in numpy."""
    T, out = np.eye(4), []
    for t, d, a, al in zip(theta, K.UR5_D, K.UR5_A, K.UR5_ALPHA, strict=True):
        Rz = np.array(
            [[np.cos(t), -np.sin(t), 0, 0], [np.sin(t), np.cos(t), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
        )
        Tz, Tx = np.eye(4), np.eye(4)
        Tz[2, 3], Tx[0, 3] = d, a
        Rx = np.array(
            [[1, 0, 0, 0], [0, np.cos(al), -np.sin(al), 0], [0, np.sin(al), np.cos(al), 0], [0, 0, 0, 1]]
        )
        T = T @ Rz @ Tz @ Tx @ Rx
        out.append(T)
    return np.stack(out)


# Hand-derived flange poses (UR's published DH, base at the origin).
# All zeros: the arm lies along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5; flange z axis = -y.
ZERO_FLANGE = np.array(
    [[1, 0, 0, -0.81725], [0, 0, -1, -0.19145], [0, 1, 0, 0.089159 - 0.09465], [0, 0, 0, 1]]
)
# UR's upright pose [0, -pi/2, 0, -pi/2, 0, 0]: links 2, 3 and wrist 1 point up,
# z = d1 - a2 - a3 + d5, the flange faces -y at y = -(d4 + d6).
UPRIGHT_FLANGE = np.array(
    [[-1, 0, 0, 0], [0, 0, -1, -0.19145], [0, -1, 0, 0.089159 + 0.425 + 0.39225 + 0.09465], [0, 0, 0, 1]]
)
# SPEC's home [0, -pi/2, pi/2, -pi/2, -pi/2, 0]: upper arm up, forearm along -x, gripper down.
# x = a3 - d5, y = -d4, z = d1 - a2 - d6.
HOME_FLANGE = np.array(
    [[0, 1, 0, -0.39225 - 0.09465], [1, 0, 0, -0.10915], [0, 0, -1, 0.089159 + 0.425 - 0.0823], [0, 0, 0, 1]]
)


@pytest.mark.parametrize(
    "theta,expected",
    [((0.0,) * 6, ZERO_FLANGE), (K.UR5_HOME_UPRIGHT, UPRIGHT_FLANGE), (K.UR5_HOME, HOME_FLANGE)],
    ids=["zeros", "upright", "home"],
)
def test_flange_at_named_configurations(theta, expected):
    flange = K.joint_poses(torch.tensor(theta, dtype=torch.float64))[5].numpy()
    np.testing.assert_allclose(flange, expected, atol=1e-12)


def test_tcp_is_flange_plus_offset_along_approach_axis():
    home = torch.tensor(K.UR5_HOME, dtype=torch.float64)
    H = K.tcp_pose(home).numpy()
    np.testing.assert_allclose(H[:3, :3], HOME_FLANGE[:3, :3], atol=1e-12)
    np.testing.assert_allclose(H[:3, 3], HOME_FLANGE[:3, 3] + K.TCP_OFFSET_M * HOME_FLANGE[:3, 2], atol=1e-12)
    assert H[2, 3] == pytest.approx(HOME_FLANGE[2, 3] - K.TCP_OFFSET_M)  # pointing down


def test_fk_matches_numpy_dh_product_for_random_angles(rng):
    theta = rng.uniform(-2 * np.pi, 2 * np.pi, size=(64, 6))
    poses = K.joint_poses(torch.from_numpy(theta)).numpy()
    for k in range(len(theta)):
        np.testing.assert_allclose(poses[k], dh_product_numpy(theta[k]), atol=1e-9, rtol=0)


def test_fk_float32_and_batch_shapes(rng):
    theta = torch.from_numpy(rng.uniform(-3, 3, size=(2, 3, 5, 6)))
    p64 = K.joint_poses(theta)
    p32 = K.joint_poses(theta.float())
    assert p64.shape == (2, 3, 5, 6, 4, 4) and p32.dtype == torch.float32
    assert (p32.double() - p64).abs().max() < 1e-5
    assert K.tcp_pose(theta).shape == (2, 3, 5, 4, 4)
    assert K.joint_descriptor(theta).shape == (2, 3, 5, 72)


def test_base_pose_moves_every_frame(rng):
    theta = torch.from_numpy(rng.uniform(-3, 3, size=(4, 6)))
    base = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(0.3), math.sin(0.3)
    base[:3, :3] = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)
    base[:3, 3] = torch.tensor([0.1, -0.2, 0.7])
    assert torch.allclose(K.joint_poses(theta, base), base @ K.joint_poses(theta), atol=1e-12)


def test_fk_is_differentiable():
    theta = torch.tensor(K.UR5_HOME, dtype=torch.float64, requires_grad=True)
    K.tcp_pose(theta)[:3, 3].sum().backward()
    assert theta.grad is not None and theta.grad.abs().sum() > 0


def test_descriptor_layout(rng):
    theta = torch.from_numpy(rng.uniform(-3, 3, size=(3, 6)))
    poses = K.joint_poses(theta)
    desc = K.joint_descriptor(theta)
    for idx in range(72):
        joint, r, c = idx // 12, (idx % 12) // 4, idx % 4
        assert torch.equal(desc[:, idx], poses[:, joint, r, c]), idx


def test_siamese_rows_differ_only_through_their_joint(rng):
    theta = torch.from_numpy(rng.uniform(-3, 3, size=(5, 6)))
    dtheta = 0.05
    rows = K.siamese_descriptors(theta, dtheta)
    assert rows.shape == (5, 7, 72)
    assert torch.allclose(rows[:, 0], K.joint_descriptor(theta), atol=1e-12)
    for i in range(6):
        shifted = theta.clone()
        shifted[:, i] += dtheta
        assert torch.allclose(rows[:, i + 1], K.joint_descriptor(shifted), atol=1e-12)
        # Frames before joint i do not move when only joint i turns.
        assert torch.allclose(rows[:, i + 1, : 12 * i], rows[:, 0, : 12 * i], atol=1e-12)
        assert not torch.allclose(rows[:, i + 1, 12 * i :], rows[:, 0, 12 * i :])


@pytest.mark.parametrize(
    "call,message",
    [
        (lambda: K.joint_poses(torch.zeros(5)), r"theta must have shape \(\.\.\., 6\)"),
        (lambda: K.joint_poses(torch.zeros(2, 7)), r"theta must have shape"),
        (lambda: K.tcp_pose(torch.tensor([0, 0, float("nan"), 0, 0, 0])), r"theta contains NaN"),
        (lambda: K.joint_poses(torch.zeros(6), base=torch.eye(3)), r"base must have shape"),
        (lambda: K.siamese_descriptors(torch.zeros(6), 0.0), r"dtheta must be"),
    ],
)
def test_bad_input_is_rejected_clearly(call, message):
    with pytest.raises(ValueError, match=message):
        call()


# --- inverse kinematics (the dataset's tool poses and the episodes' starts depend on it) ---------
def random_angles(n: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 6, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi


def wrapped_distance(a, b):
    return (torch.remainder(a - b + math.pi, 2 * math.pi) - math.pi).abs().amax(-1)


def test_every_ik_branch_solves_the_pose_and_the_original_is_among_them():
    theta = random_angles(2000)
    H = K.tcp_pose(theta)
    branches, valid = K.inverse_kinematics(H)
    assert branches.shape == (2000, 8, 6) and valid.shape == (2000, 8)
    error = (K.tcp_pose(branches) - H[:, None]).abs().amax((-1, -2))
    assert error[valid].max() < 1e-9
    assert (wrapped_distance(branches, theta[:, None]) < 1e-7).logical_and(valid).any(-1).all()
    counts = valid.sum(-1)
    # Branches come in wrist pairs (theta5 and -theta5 give the same pose): never an odd count.
    assert (counts % 2 == 0).all() and (counts >= 2).all()
    assert (counts == 8).float().mean() > 0.6  # most poses of the arm's range have all eight
    assert branches.abs().max() <= math.pi


def test_each_valid_branch_finds_itself_again():
    branches, valid = K.inverse_kinematics(K.tcp_pose(random_angles(50, seed=1)))
    solved = branches[valid]  # (k, 6)
    again, again_valid = K.inverse_kinematics(K.tcp_pose(solved))
    assert ((wrapped_distance(again, solved[:, None]) < 1e-7) & again_valid).any(-1).all()


def test_ik_refuses_the_wrist_singularity_and_poses_out_of_reach():
    theta = torch.tensor([K.UR5_HOME], dtype=torch.float64)
    theta[0, 4] = 0.0  # sin(theta5) = 0: theta4 and theta6 turn about one axis, their split is arbitrary
    branches, valid = K.inverse_kinematics(K.tcp_pose(theta))
    # The four branches of this shoulder are singular and refused; the other shoulder's are not.
    assert valid.sum() == 4 and (branches[valid][:, 4].sin().abs() > 1e-3).all()
    assert not ((wrapped_distance(branches, theta[:, None]) < 1e-6) & valid).any()
    far = torch.eye(4, dtype=torch.float64)
    far[0, 3] = -2.0  # 2 m from the base; the UR5 reaches about 1.05 m with the tool
    assert not K.inverse_kinematics(far)[1].any()
    # The wrist centre on the shoulder's axis: it must lie d4 = 0.109 m beside it.
    axis = torch.eye(4, dtype=torch.float64)
    axis[:3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # tool pointing down
    axis[2, 3] = 0.3 - K.UR5_D[5] - K.TCP_OFFSET_M  # the wrist centre 0.3 m above the base, on its axis
    assert not K.inverse_kinematics(axis)[1].any()
    assert K.nearest_ik(torch.stack([far, axis]).numpy(), K.UR5_HOME) == [None, None]


def test_nearest_ik_takes_the_branch_nearest_the_reference():
    theta = random_angles(200, seed=2)
    H = K.tcp_pose(theta).numpy()
    nearest = K.nearest_ik(H, K.UR5_HOME)
    branches, valid = K.inverse_kinematics(torch.from_numpy(H))
    home = torch.tensor(K.UR5_HOME, dtype=torch.float64)
    for i, solution in enumerate(nearest):
        distances = (torch.remainder(branches[i] - home + math.pi, 2 * math.pi) - math.pi).norm(dim=-1)
        best = distances[valid[i]].min()
        assert solution is not None
        assert math.isclose(float((torch.from_numpy(solution) - home).norm()), float(best), abs_tol=1e-9)
        assert (K.tcp_pose(torch.from_numpy(solution)) - torch.from_numpy(H[i])).abs().max() < 1e-9
