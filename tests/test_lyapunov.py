import math

import pytest
import torch
from helpers import random_cubes

from clfnet import kinematics as K
from clfnet import lyapunov as L

F64 = torch.float64


def random_theta(gen, batch):
    home = torch.tensor(K.UR5_HOME, dtype=F64)
    return home + 0.6 * (2 * torch.rand(batch, 6, generator=gen, dtype=F64) - 1)


def test_value_is_zero_at_a_grasp_frame_and_positive_elsewhere(gen):
    theta = random_theta(gen, 16)
    H = K.tcp_pose(theta)
    res = L.clf(theta, H[:, None])  # the target is the tool frame itself
    assert res.V.abs().max() < 1e-9
    assert res.dV.abs().max() < 1e-9
    moved = L.clf(theta + 0.01, H[:, None])
    assert (moved.V > 1e-6).all()


def test_value_matches_frobenius_formula(gen):
    theta = random_theta(gen, 8)
    G = L.grasp_frames(random_cubes(gen, 8, n=2)).flatten(-4, -3)
    X = torch.linalg.inv(K.tcp_pose(theta))[:, None] @ G
    W = torch.ones(4, 4, dtype=F64)
    W[:2, 3] = 1 / 0.3**2  # translation across the tool axis in units of position_scale
    W[2, 3] = 1 / 0.7**2  # and along it (X is in the tool frame) in units of approach_scale
    expected = (W * (X - torch.eye(4, dtype=F64)) ** 2).sum((-1, -2))
    res = L.clf(theta, G, position_scale=0.3, approach_scale=0.7)
    assert torch.allclose(res.V_j, expected, atol=1e-10)
    literal = ((X - torch.eye(4, dtype=F64)) ** 2).sum((-1, -2))  # the thesis's formula
    assert torch.allclose(L.clf(theta, G, position_scale=1.0, approach_scale=1.0).V_j, literal, atol=1e-10)


def test_cube_at_the_tool_has_zero_value_for_every_yaw():
    theta = torch.tensor(K.UR5_HOME, dtype=F64)
    H = K.tcp_pose(theta)
    for k in range(4):  # the tool's x axis on each of the cube's horizontal axes
        yaw = math.atan2(H[1, 0], H[0, 0]) + k * math.pi / 2
        cube = torch.tensor([[*H[:3, 3].tolist(), 0, 0, math.sin(yaw / 2), math.cos(yaw / 2)]], dtype=F64)
        assert L.cube_clf(theta, cube).V < 1e-9


def test_min_picks_the_nearest_target_and_margin(gen):
    theta = random_theta(gen, 32)
    H = K.tcp_pose(theta)
    near, far = H.clone(), H.clone()
    near[:, :3, 3] += 0.05
    far[:, :3, 3] += 0.30
    res = L.clf(theta, torch.stack([far, near], 1))
    assert (res.target == 1).all()
    assert torch.allclose(res.V, res.V_j[:, 1])
    assert torch.allclose(res.margin, res.V_j[:, 0] - res.V_j[:, 1])
    single = L.clf(theta, near[:, None])
    assert torch.isinf(single.margin).all()


def test_absent_targets_are_ignored(gen):
    theta = random_theta(gen, 32)
    cubes = random_cubes(gen, 32)
    full = L.cube_clf(theta, cubes)
    present = torch.ones(32, 3, dtype=torch.bool)
    present[torch.arange(32), full.target] = False  # hide the nearest cube
    masked = L.cube_clf(theta, cubes, present)
    assert torch.isinf(masked.V_j[~present]).all()
    assert (masked.target != full.target).all()
    assert (masked.V >= full.V).all()
    assert torch.allclose(masked.V_j[present], full.V_j[present])
    only = L.cube_clf(theta, cubes[:, :1], present[:, :1] | True)
    one_present = torch.tensor([True, False, False]).expand(32, 3)
    assert torch.allclose(L.cube_clf(theta, cubes, one_present).V, only.V)
    assert torch.isinf(L.cube_clf(theta, cubes, one_present).margin).all()


def finite_difference(f, theta, eps=1e-6):
    eye = torch.eye(6, dtype=F64)
    return torch.stack(
        [(f(theta + eps * eye[i]) - f(theta - eps * eye[i])) / (2 * eps) for i in range(6)], -1
    )


def test_gradient_matches_central_differences_away_from_the_ridge(gen):
    theta = random_theta(gen, 256)
    cubes = random_cubes(gen, 256)
    base = torch.eye(4, dtype=F64)
    base[:3, 3] = torch.tensor([0.0, 0.0, 0.02])  # a non-trivial base exercises frame 0
    res = L.cube_clf(theta, cubes, base=base)
    fd = finite_difference(lambda t: L.cube_clf(t, cubes, base=base).V, theta)
    # Away from the switching ridge of the min (cube or grasp frame), V is smooth.
    per_frame = L.clf(theta, L.grasp_frames(cubes).flatten(-4, -3), base=base)
    smooth = per_frame.margin > 1e-3
    assert smooth.sum() > 200
    rel = (fd - res.dV).norm(dim=-1) / res.dV.norm(dim=-1)
    assert rel[smooth].max() < 1e-5


def test_gradient_matches_autograd(gen):
    theta = random_theta(gen, 64).requires_grad_(True)
    G = L.grasp_frames(random_cubes(gen, 64)).flatten(-4, -3)
    res = L.clf(theta, G)
    (auto,) = torch.autograd.grad(res.V.sum(), theta)
    assert torch.allclose(auto, res.dV, atol=1e-10)


def test_cube_clf_equals_clf_over_its_grasp_frames(gen):
    theta = random_theta(gen, 128)
    cubes = random_cubes(gen, 128)
    q = torch.randn(128, 3, 4, generator=gen, dtype=F64)  # also tilted cubes
    cubes[64:, :, 3:] = (q / q.norm(dim=-1, keepdim=True))[64:]
    fast = L.cube_clf(theta, cubes)
    ref = L.clf(theta, L.grasp_frames(cubes).flatten(-4, -3))
    assert torch.allclose(fast.V, ref.V, atol=1e-12)
    assert torch.allclose(fast.dV, ref.dV, atol=1e-10)
    assert torch.equal(fast.target, ref.target // 4)
    assert torch.allclose(fast.V_j, ref.V_j.unflatten(-1, (3, 4)).min(-1).values, atol=1e-12)


def test_grasp_frames_point_down_and_are_rotations(gen):
    cubes = random_cubes(gen, 10)
    G = L.grasp_frames(cubes)
    assert G.shape == (10, 3, 4, 4, 4)
    R = G[..., :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=F64).expand_as(R), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones((), dtype=F64))
    assert torch.allclose(G[..., 2, 2], -torch.ones((), dtype=F64))  # z down for upright cubes
    assert torch.allclose(G[..., :3, 3], cubes[:, :, None, :3].expand(10, 3, 4, 3))
    # Successive frames are 90 degree turns about the vertical: x_{k+1} = Rz(90 deg) x_k.
    x = G[..., :3, 0]
    turned = torch.stack([-x[..., 1], x[..., 0], x[..., 2]], -1)
    assert torch.allclose(x[..., 1:, :], turned[..., :-1, :], atol=1e-12)


def test_velocity_command_descends_along_an_integration(gen):
    theta = random_theta(gen, 64)
    cubes = random_cubes(gen, 64)
    dt = 1 / 30
    V0 = L.cube_clf(theta, cubes).V
    prev = V0
    for _ in range(60):
        res = L.cube_clf(theta, cubes)
        theta = theta + dt * L.velocity_command(res.V, res.dV)
        V = L.cube_clf(theta, cubes).V
        assert (V <= prev + 1e-12).all(), "V rose along the exact-gradient controller"
        prev = V
    assert (prev < 0.5 * V0).float().mean() > 0.9


def test_velocity_command_scaling_and_clipping():
    dV = torch.tensor([[0.5, -0.2, 3.0, 0.0, -4.0, 0.1]], dtype=F64)
    small = L.velocity_command(torch.tensor([0.5]), dV)
    assert torch.allclose(small, (-dV).clamp(-1, 1))  # mu = 1 for V <= 1
    large = L.velocity_command(torch.tensor([4.0]), dV, max_speed=2.0)
    assert torch.allclose(large, (-dV / 4).clamp(-2, 2))
    assert torch.equal(L.velocity_command(torch.tensor([0.0]), torch.zeros(1, 6)), torch.zeros(1, 6))


@pytest.mark.parametrize(
    "call,message",
    [
        (lambda: L.clf(torch.zeros(6), torch.zeros(0, 4, 4)), "empty target set"),
        (lambda: L.cube_clf(torch.zeros(6), torch.zeros(0, 7)), "empty target set"),
        (lambda: L.cube_clf(torch.zeros(6), torch.zeros(3, 6)), r"cube_poses must have shape \(\.\.\., 7\)"),
        (lambda: L.clf(torch.zeros(6), torch.eye(4)[None, :3]), r"grasp_frames must have shape"),
        (lambda: L.clf(torch.full((6,), math.nan), torch.eye(4)[None]), "theta contains NaN"),
        (lambda: L.cube_clf(torch.zeros(2, 5), torch.zeros(1, 7)), r"theta must have shape"),
        (
            lambda: L.cube_clf(
                torch.zeros(2, 6), torch.tensor([[0.0, 0, 0, 0, 0, 0, 1]]), torch.tensor([[True], [False]])
            ),
            r"no target is present for sample \[1\]",
        ),
        (
            lambda: L.cube_clf(torch.zeros(6), torch.zeros(2, 7) + 1, torch.ones(3, dtype=torch.bool)),
            "does not match",
        ),
        (lambda: L.cube_clf(torch.zeros(6), torch.zeros(1, 7) + 1, position_scale=0.0), "position_scale"),
        (
            lambda: L.cube_clf(torch.zeros(6), torch.zeros(1, 7) + 1, approach_scale=math.inf),
            "approach_scale",
        ),
        (lambda: L.velocity_command(torch.tensor(math.nan), torch.zeros(6)), "not NaN"),
    ],
)
def test_bad_input_is_rejected_clearly(call, message):
    with pytest.raises(ValueError, match=message):
        call()
