"""The tool keypoint and the loop's calibration corrected from it (issue 35, section 2)."""

import math

import numpy as np
import pytest
import torch
from helpers import DATASET, above_cube, grasp_regressor, random_cubes, tiny_module

from clfnet.control.controllers import LearnedController
from clfnet.control.episode import EpisodeConfig, episode, run_episode
from clfnet.control.open_loop import OpenLoopController
from clfnet.control.protocol import Observation
from clfnet.control.recalibrate import HEIGHTS, POSES, HandEye, Recalibration, calibration_poses
from clfnet.data.augment import pad_rows
from clfnet.kinematics import rotation_matrices, tcp_pose
from clfnet.models.grasp_loss import tool_loss
from clfnet.sim.lab import rotation as _rotation
from clfnet.sim.scene import Scene, SimConfig, camera_poses


def input_points(points: np.ndarray, T: np.ndarray, sim: SimConfig, focal: float = 1.0) -> np.ndarray:
    """World points ``(..., 3)`` seen by a camera at pose ``T`` (its focal length ``focal`` times
    the config's) -> the network input's [-1, 1]."""
    cam = sim.camera
    K = cam.intrinsics() @ np.diag([focal, focal, 1.0])  # the principal point stays
    local = (points - T[:3, 3]) @ T[:3, :3]
    uv = (local @ K.T)[..., :2] / local[..., 2:]
    pad = pad_rows(cam.height)
    return np.stack([uv[..., 0] / cam.width * 2 - 1, (uv[..., 1] + pad) / (cam.height + 2 * pad) * 2 - 1], -1)


def test_rotation_matrices_are_rodrigues():
    omega = torch.tensor([[0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0], [0.3, -0.2, 0.1]])
    R = rotation_matrices(omega)
    torch.testing.assert_close(R[0], torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64))
    torch.testing.assert_close(R[1], torch.eye(3, dtype=torch.float64))
    np.testing.assert_allclose(
        R[2].numpy(), _rotation(np.array([0.3, -0.2, 0.1]) / 0.374166, 21.4386), atol=1e-4
    )
    torch.testing.assert_close(R[2] @ R[2].T, torch.eye(3, dtype=torch.float64))


def pitched_views(sim: SimConfig, degrees: float) -> dict[str, np.ndarray]:
    """The rig's cameras turned ``degrees`` further down (about each camera's own x axis)."""
    out = {}
    for name, T in camera_poses(sim.scene, sim.camera).items():
        T = T.copy()
        T[:3, :3] = _rotation(T[:3, 0], -degrees) @ T[:3, :3]
        out[name] = T
    return out


def test_the_tool_seen_through_a_pitched_camera_corrects_the_cubes_rays(gen):
    """Both cameras pitched 1 degree further down than calibrated: the rays of what they see land
    about 3 cm off on the table; turned by the rotation that takes the seen tool's ray to the
    calibrated one's, they land within a few millimetres (exactly where the tool is beside the cube)."""
    sim = SimConfig()
    model = grasp_regressor(sim=sim)
    g = model.geometry
    cubes = random_cubes(gen, 6)[..., :3].numpy()
    cubes[..., 2] = g.cube_z
    tcp = cubes[:, 0] + np.array([0.0, 0.0, 0.08])  # the tool 8 cm above the first cube
    views = pitched_views(sim, 1.0)
    seen_cubes = torch.from_numpy(
        np.stack([input_points(cubes, views[v], sim) for v in ("left", "right")], 1)
    )
    seen_tool = torch.from_numpy(np.stack([input_points(tcp, views[v], sim) for v in ("left", "right")], 1))

    def error_m(points):  # each view's ray points against the true cubes (first cube), metres
        p = 3.0 * torch.atanh(points / 3.0)
        return np.hypot(
            g.centre_x + g.half_x * p[..., 0, 0].numpy() - cubes[:, None, 0, 0],
            g.centre_y + g.half_y * p[..., 0, 1].numpy() - cubes[:, None, 0, 1],
        )

    plain = error_m(model.table_points(seen_cubes))
    omega, inside = model.tool_rotations(seen_tool, torch.from_numpy(tcp))
    assert inside.all()
    angle = np.degrees(omega.norm(dim=-1).numpy())  # the pitch, less its part about the tool's ray
    assert 0.85 < angle.min() and angle.max() < 1.0 + 1e-6
    corrected = error_m(model.table_points(seen_cubes, rotation_matrices(omega)))
    assert plain.min() > 0.02
    assert corrected.max() < 0.002
    # seen through the calibrated cameras the tool needs no correction
    calibrated = torch.from_numpy(
        np.stack([input_points(tcp, T, sim) for T in camera_poses(sim.scene, sim.camera).values()], 1)
    )
    assert model.tool_rotations(calibrated, torch.from_numpy(tcp))[0].norm(dim=-1).max() < 1e-9


def test_recast_replaces_the_ray_points_and_keeps_the_mlps_correction(gen):
    model = grasp_regressor(tool_keypoint=True).eval()
    images, descriptor = torch.rand(3, 2, 3, 64, 64, generator=gen), torch.randn(3, 72, generator=gen)
    pred = model(images, descriptor)
    assert pred.tool.shape == pred.tool_keypoints.shape == (3, 2, 2)
    same = model.recast(pred, torch.eye(3, dtype=torch.float64).expand(3, 2, 3, 3))
    torch.testing.assert_close(same.xy, pred.xy)
    turn = rotation_matrices(torch.tensor([0.0, 0.01, 0.0]).expand(3, 2, 3))
    moved = model.recast(pred, turn)
    shift = model.table_points(pred.keypoints, turn).mean(1) - model.table_points(pred.keypoints).mean(1)
    torch.testing.assert_close(moved.xy.double(), pred.xy.double() + shift, atol=1e-6, rtol=0)
    assert shift.abs().max() > 1e-3


def test_the_running_correction_counts_only_steps_that_see_the_tool():
    r = Recalibration(2)
    r(torch.zeros(2, 3), torch.tensor([False, False]))
    torch.testing.assert_close(r.corrections, torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    r(torch.tensor([[0.0, 0.02, 0.0], [0.0, 0.0, 5.0]]), torch.tensor([True, False]))
    r(torch.tensor([[0.0, 0.04, 0.0], [0.0, 0.0, 0.01]]), torch.tensor([True, True]))
    out = r.corrections
    torch.testing.assert_close(out[0], rotation_matrices(torch.tensor([0.0, 0.03, 0.0])))
    torch.testing.assert_close(out[1], rotation_matrices(torch.tensor([0.0, 0.0, 0.01])))
    np.testing.assert_allclose(r.angles_deg, [math.degrees(0.03), math.degrees(0.01)])
    r.reset()
    assert r.angles_deg == [0.0, 0.0]


def test_the_tool_term_is_zero_at_the_true_points_and_ignores_views_without_the_tool(gen):
    model = grasp_regressor(tool_keypoint=True).train()
    images = torch.rand(2, 2, 3, 64, 64, generator=gen)
    joints = torch.tensor(
        [[0.0, -1.6, 1.6, -1.6, -1.6, 0.0], [0.3, -1.4, 1.5, -1.7, -1.6, 0.2]], dtype=torch.float64
    )
    tcp = tcp_pose(joints)[:, :3, 3]
    pred = model(images, torch.randn(2, 72, generator=gen), tool=tcp)
    true = model.image_points(tcp[:, None])[:, :, 0]
    exact = tool_loss(pred._replace(tool_keypoints=true, tool=true), true, 64)
    torch.testing.assert_close(exact["pose_tool"], torch.zeros(2, dtype=exact["pose_tool"].dtype))
    off = true.clone()
    off[:, :, 0] += 8 / 32  # 8 input pixels to the right
    loss = tool_loss(pred._replace(tool_keypoints=true, tool=off), true, 64)
    torch.testing.assert_close(loss["tool_error_px"], torch.full((2,), 8.0), atol=1e-4, rtol=0)
    outside = true.clone()
    outside[:, 1] = 1.0  # the right view cannot see the tool: its (wrong) point does not count
    loss = tool_loss(pred._replace(tool_keypoints=true, tool=off), outside, 64)
    assert loss["tool_error_px"].shape == (2,)
    # and the term trains the tool's keypoint and its locator
    model.zero_grad()
    tool_loss(pred, true, 64)["pose_tool"].mean().backward()
    assert (
        model.tool_locator[-1].scores.weight.grad.abs().sum() > 0
    )  # its first layers start at zero gradient
    assert model.encoder.keypoints.scores.weight.grad.abs().sum() > 0


def module_batch(gen) -> dict:
    """A training batch of two samples for a tiny module (32 x 32 input, stereo)."""
    return {
        "images": torch.rand(2, 2, 3, 32, 32, generator=gen),
        "joints": torch.tensor([[0.0, -1.6, 1.6, -1.6, -1.6, 0.0]] * 2, dtype=torch.float64),
        "cubes": random_cubes(gen, 2),
        "present": torch.tensor([[True, True, False]] * 2),
        "V": torch.rand(2, dtype=torch.float64),
        "dV": torch.randn(2, 6, dtype=torch.float64),
        "index": torch.arange(2),
    }


def test_a_module_with_a_tool_keypoint_trains_its_term_and_reports_its_error(gen):
    module = tiny_module(model={"tool_keypoint": True})
    assert "tool_error_px" in module.pose_metrics
    batch = module_batch(gen)
    terms = module.train()._terms(batch)
    assert (terms["pose_tool"] > 0).all() and "tool_error_px" in terms
    plain = tiny_module()
    assert "tool_error_px" not in plain.pose_metrics


def test_calibration_tool_needs_a_tool_keypoint_and_the_thesis_head_has_none():
    with pytest.raises(ValueError, match="model.tool_keypoint"):
        LearnedController(tiny_module(), DATASET).recalibrated()
    with pytest.raises(ValueError, match="tool_keypoint is a keypoint of the grasp head"):
        tiny_module(model={"tool_keypoint": True, "head": "thesis", "pool": "avg", "refine": False})
    controller = LearnedController(tiny_module(model={"tool_keypoint": True}), DATASET).recalibrated()
    assert controller.name.endswith("-recalibrated")
    lanes = controller.lanes(2)
    assert lanes[0].recalibration is not lanes[1].recalibration


def test_an_episode_row_records_each_cameras_correction_only_when_recalibrating():
    config = EpisodeConfig(time_limit=0.2)  # a few control steps: the row, not the reach, is tested
    plain = LearnedController(tiny_module(model={"tool_keypoint": True}), DATASET)
    rows = {}
    for controller in (plain, plain.recalibrated()):
        with Scene(DATASET.sim) as scene:
            rows[controller.name] = run_episode(scene, above_cube(), controller, config, DATASET)
    recalibrated = rows[f"{plain.name}-recalibrated"].calibration_deg
    assert len(recalibrated) == 2 and all(0 <= a < 180 for a in recalibrated)
    assert rows[plain.name].calibration_deg == []


def rig_draws(*rows) -> torch.Tensor:
    """Rig draws as a store's ``randomization`` columns give them: axis (unit), degrees, shift (mm)."""
    out = []
    for axis, degrees, shift_mm in rows:
        axis = np.asarray(axis, dtype=float)
        out.append([*(axis / np.linalg.norm(axis)), degrees, *shift_mm])
    return torch.tensor(out, dtype=torch.float64)


def test_seen_targets_put_the_keypoints_on_the_cubes_and_the_tools_correction_adds_the_rigs_shift_back(gen):
    """model.seen_cameras: a sample rendered through a rig turned 1 degree (and moved) asks each
    keypoint for where the rendered camera sees its cube; the head's position plus the rig's shift
    is the true one; and the loop's correction from the tool seen by the same cameras supplies
    that shift, to within a millimetre for the cube under the tool."""
    from clfnet.models.grasp_loss import ray_targets, seen_targets

    model = grasp_regressor(tool_keypoint=True)
    g = model.geometry
    cubes = random_cubes(gen, 4)
    cubes[..., 2] = g.cube_z
    # a rig as the config says: the targets of a plain sample
    calibrated = model.seen_cameras(rig_draws(*[((0, 0, 1), 0.0, (0, 0, 0))] * 4))
    ray_true, shift = seen_targets(model, cubes, calibrated)
    torch.testing.assert_close(ray_true, ray_targets(cubes, g, 2), atol=1e-6, rtol=0)
    assert shift.abs().max() < 1e-12
    rig = rig_draws(
        ((1, 0, 0), 1.0, (0, 0, 0)),
        ((0.3, -1, 0.2), 1.0, (5, -3, 2)),
        ((0, 0, 1), 0.5, (10, 0, 0)),
        ((1, 1, 1), 1.0, (0, 0, -8)),
    )
    cameras = model.seen_cameras(rig)
    ray_true, shift = seen_targets(model, cubes, cameras)
    seen = model.image_points(cubes[..., :3], cameras)
    assert ((seen - model.image_points(cubes[..., :3])) * 128).norm(dim=-1).min() > 1  # pixels off
    torch.testing.assert_close(ray_true, model.table_points(seen).float())
    half = torch.tensor([g.half_x, g.half_y], dtype=torch.float64)
    true_xy = g.table_xy(cubes[..., :3])
    placed = model.plane_points(seen).mean(1)
    assert ((placed - true_xy) * half).norm(dim=-1).min() > 0.005  # the calibrated cameras miss
    torch.testing.assert_close(placed + shift, true_xy, atol=1e-9, rtol=0)
    # the loop: the tool 8 cm above the first cube, seen by the same cameras
    tcp = cubes[:, 0, :3] + torch.tensor([0.0, 0.0, 0.08], dtype=torch.float64)
    omega, inside = model.tool_rotations(model.image_points(tcp[:, None], cameras)[:, :, 0], tcp)
    assert inside.all()
    turned = model.plane_points(seen, rotation_matrices(omega)).mean(1) - model.plane_points(seen).mean(1)
    assert ((turned[:, 0] - shift[:, 0]) * half).norm(dim=-1).max() < 1e-3


def test_a_module_with_seen_cameras_trains_on_the_rendered_cameras_only_where_the_batch_has_a_rig(gen):
    """A batch without ``rig`` (a plain store) or with a rig at zero trains as the plain head
    does; with a rig turned, the keypoints' targets move; a head without ``seen_cameras``
    ignores the rig."""
    batch = module_batch(gen)
    batch["cubes"][..., 2] = DATASET.sim.scene.table_top_z + DATASET.sim.scene.cube_size / 2
    zero = rig_draws(*[((0, 0, 1), 0.0, (0, 0, 0))] * 2)
    turned = rig_draws(*[((1, 0, 0), 1.0, (0, 0, 0))] * 2)

    def terms(module, rig=None):
        torch.manual_seed(0)  # the glimpses' jitter
        return module.train()._terms(batch if rig is None else {**batch, "rig": rig})

    torch.manual_seed(1)
    seen = tiny_module(model={"tool_keypoint": True, "seen_cameras": True})
    torch.manual_seed(1)
    plain = tiny_module(model={"tool_keypoint": True})
    base = terms(plain)
    for name in ("loss", "pose_rays", "pose_tool", "keypoint_error_px"):
        torch.testing.assert_close(terms(seen, zero)[name], base[name], atol=1e-5, rtol=1e-5)
        assert torch.equal(terms(seen)[name], base[name])
        assert torch.equal(terms(plain, turned)[name], base[name])
    moved = terms(seen, turned)
    assert not torch.allclose(moved["pose_rays"], base["pose_rays"])
    assert not torch.allclose(moved["keypoint_error_px"], base["keypoint_error_px"])
    with pytest.raises(ValueError, match="model.seen_cameras .* needs model.tool_keypoint"):
        tiny_module(model={"seen_cameras": True})


def test_the_tool_glimpse_is_jittered_by_model_tool_jitter_in_training(gen):
    """The tool's glimpse is cut around its true image point plus ``model.tool_jitter`` pixels of
    noise: none at 0 (two draws agree), and at 4 px the refined points spread about 4 px."""
    images = torch.rand(64, 2, 3, 64, 64, generator=gen)
    joints = torch.tensor([[0.0, -1.6, 1.6, -1.6, -1.6, 0.0]] * 64, dtype=torch.float64)
    tcp = tcp_pose(joints)[:, :3, 3]
    descriptor = torch.randn(64, 72, generator=gen)

    def tool(model, seed):
        torch.manual_seed(seed)
        with torch.no_grad():
            return model(images, descriptor, tool=tcp).tool

    exact = grasp_regressor(tool_keypoint=True, tool_jitter=0.0).train()
    assert torch.equal(tool(exact, 0), tool(exact, 1))
    jittered = grasp_regressor(tool_keypoint=True, tool_jitter=4.0).train()
    spread = ((tool(jittered, 0) - tool(jittered, 1)) * 32).std().item()  # pixels, per axis
    assert 4.0 * 0.8 < spread / math.sqrt(2) < 4.0 * 1.2
    with pytest.raises(ValueError, match="model.tool_jitter is in input pixels"):
        grasp_regressor(tool_keypoint=True, tool_jitter=-1.0)


def test_the_hand_eye_calibration_at_fixed_poses_recovers_the_whole_pitch_of_the_cameras():
    """Both cameras pitched 1 degree: one tool point gives 0.85-1.0 degrees of it (the part about
    its own ray is invisible); the rotation solved over the calibration poses gives the whole
    degree, and the cubes' rays through it land within a millimetre of the cubes."""
    sim = SimConfig()
    dataset = DATASET.__class__(samples=1, sim=sim)
    model = grasp_regressor(sim=sim)
    g = model.geometry
    poses = calibration_poses(dataset, EpisodeConfig())
    assert poses.shape == (POSES, 6)
    np.testing.assert_array_equal(poses, calibration_poses(dataset, EpisodeConfig()))  # the same every time
    tcp = tcp_pose(torch.from_numpy(poses))[:, :3, 3]
    above = tcp[:, 2].numpy() - sim.scene.table_top_z
    assert HEIGHTS[0] - 1e-9 <= above.min() and above.max() <= HEIGHTS[1] + 1e-9
    assert above.max() - above.min() > 0.15  # spread over the heights a reach passes through
    calibrated = camera_poses(sim.scene, sim.camera)
    assert all((np.abs(input_points(tcp.numpy(), T, sim)) < 0.95).all() for T in calibrated.values())
    views = pitched_views(sim, 1.0)
    seen = torch.from_numpy(
        np.stack([input_points(tcp.numpy(), views[v], sim) for v in ("left", "right")], 1)
    )
    hand_eye = HandEye(2)
    for a, b, inside in zip(*model.tool_rays(seen, tcp), strict=True):
        hand_eye.add(a, b, inside)
    np.testing.assert_allclose(hand_eye.angles_deg, [1.0, 1.0], atol=1e-6)
    for name, R in zip(("left", "right"), hand_eye.corrections, strict=True):  # the pitch itself
        turn = views[name][:3, :3] @ calibrated[name][:3, :3].T  # what turned the calibrated camera
        np.testing.assert_allclose(R.numpy(), turn, atol=1e-9)
    cubes = random_cubes(torch.Generator().manual_seed(3), 6)[..., :3].numpy()
    cubes[..., 2] = g.cube_z
    on_table = torch.from_numpy(np.stack([input_points(cubes, views[v], sim) for v in ("left", "right")], 1))
    points = model.plane_points(on_table, hand_eye.corrections.expand(6, 2, 3, 3))
    x = g.centre_x + g.half_x * points[..., 0].numpy()
    y = g.centre_y + g.half_y * points[..., 1].numpy()
    assert np.hypot(x - cubes[:, None, :, 0], y - cubes[:, None, :, 1]).max() < 1e-6


def test_hand_eye_focal_recovers_a_focal_length_that_no_rotation_undoes():
    """Both cameras' focal lengths 4% longer than the config's and the rig pitched 1 degree: the
    rotation alone leaves the cubes centimetres off at the image's edges; fitted with the focal
    ratio it recovers 1.04 and the degree, and the cubes' rays land within a micrometre."""
    sim = SimConfig()
    dataset = DATASET.__class__(samples=1, sim=sim)
    model = grasp_regressor(sim=sim)
    g = model.geometry
    tcp = tcp_pose(torch.from_numpy(calibration_poses(dataset, EpisodeConfig())))[:, :3, 3]
    views = pitched_views(sim, 1.0)
    seen = torch.from_numpy(
        np.stack([input_points(tcp.numpy(), views[v], sim, focal=1.04) for v in ("left", "right")], 1)
    )
    calibrated = camera_poses(sim.scene, sim.camera)
    cameras = torch.from_numpy(np.stack([calibrated[v][:3, :3] for v in ("left", "right")]))
    rotation_only, focal = HandEye(2), HandEye(2, cameras=cameras)
    for a, b, inside in zip(*model.tool_rays(seen, tcp), strict=True):
        rotation_only.add(a, b, inside)
        focal.add(a, b, inside)
    np.testing.assert_allclose(focal.focal_ratios, [1.04, 1.04], atol=1e-9)
    np.testing.assert_allclose(focal.angles_deg, [1.0, 1.0], atol=1e-6)
    assert rotation_only.focal_ratios == [1.0, 1.0]
    cubes = random_cubes(torch.Generator().manual_seed(3), 6)[..., :3].numpy()
    cubes[..., 2] = g.cube_z
    on_table = torch.from_numpy(
        np.stack([input_points(cubes, views[v], sim, focal=1.04) for v in ("left", "right")], 1)
    )

    def error_m(hand_eye: HandEye) -> np.ndarray:
        points = model.plane_points(on_table, hand_eye.corrections.expand(6, 2, 3, 3))
        x = g.centre_x + g.half_x * points[..., 0].numpy()
        y = g.centre_y + g.half_y * points[..., 1].numpy()
        return np.hypot(x - cubes[:, None, :, 0], y - cubes[:, None, :, 1])

    assert error_m(focal).max() < 1e-6
    assert error_m(rotation_only).max() > 0.01


def test_a_view_that_saw_the_tool_at_too_few_poses_keeps_the_configs_calibration():
    hand_eye = HandEye(2)
    turn = rotation_matrices(torch.tensor([0.0, 0.02, 0.01]))
    rays = torch.nn.functional.normalize(
        torch.randn(5, 3, generator=torch.Generator().manual_seed(0)), dim=-1
    )
    for k, a in enumerate(rays):
        hand_eye.add(a.expand(2, 3), (turn @ a.double()).expand(2, 3), torch.tensor([True, k < 2]))
    torch.testing.assert_close(hand_eye.corrections[0], turn)
    torch.testing.assert_close(hand_eye.corrections[1], torch.eye(3, dtype=torch.float64))
    hand_eye.reset()
    assert hand_eye.angles_deg == [0.0, 0.0]


def test_a_hand_eye_episode_looks_at_the_poses_first_then_reaches_from_the_start():
    """The episode shows the controller its calibration poses (the arm put there, marked
    calibrating), then puts the arm back at the scenario's start for the reach; the row records
    each camera's correction, its fitted focal ratio and the calibration's seconds. An open-loop controller does not count
    the calibration as its look."""
    learned = LearnedController(tiny_module(model={"tool_keypoint": True}), DATASET)
    assert learned.recalibrated("hand-eye").calibration_focal == []  # the focal length is not fitted
    controller = learned.recalibrated("hand-eye-focal")
    assert controller.name.endswith("-hand-eye-focal") and controller.calibration_poses.shape == (POSES, 6)
    scenario, config = above_cube(), EpisodeConfig(time_limit=0.1)
    with Scene(DATASET.sim) as scene:
        steps = episode(scene, scenario, controller, config, DATASET)
        seen, obs = [], next(steps)
        try:
            while True:
                seen.append(obs)
                V, dV = controller(obs)
                obs = steps.send((V, dV, 0.0))
        except StopIteration as done:
            result = done.value
    calibrating = [o for o in seen if o.calibrating]
    assert len(calibrating) == POSES and all(o.calibrating for o in seen[:POSES])
    np.testing.assert_allclose(
        np.stack([o.theta for o in calibrating]), controller.calibration_poses, atol=1e-6
    )
    np.testing.assert_allclose(seen[POSES].theta, scenario.start, atol=1e-6)
    assert len(result.calibration_deg) == 2 and result.timing["calibration"] > 0
    assert len(result.calibration_focal) == 2 and all(0.6 <= s <= 1.6 for s in result.calibration_focal)
    open_loop = OpenLoopController(controller, frames=1)
    image = next(iter(calibrating[0].images.values()))
    looks = {v: image for v in controller.views}
    open_loop.answer([open_loop], [Observation(scenario.start, looks, None, None, calibrating=True)])
    assert open_loop.seen == 0 and open_loop.views == controller.views
    open_loop.answer([open_loop], [Observation(scenario.start, looks, None, None)])
    assert open_loop.seen == 1 and open_loop.views == ()


def test_the_twin_reference_is_taken_off_and_kept_by_every_lane():
    """hand-eye-twin: rays that a rotation R turns onto the true ones, with the twin's own
    calibration Q, give R Q^T; the controller's reference is a rotation of each view, measured
    once and shared by its lanes."""
    R = rotation_matrices(torch.tensor([0.0, 0.02, 0.01]))
    Q = rotation_matrices(torch.tensor([0.01, 0.0, -0.005]))
    hand_eye = HandEye(1, Q[None])
    rays = torch.nn.functional.normalize(
        torch.randn(6, 3, generator=torch.Generator().manual_seed(1)), dim=-1
    )
    for a in rays.double():
        hand_eye.add(a[None], (R @ a)[None], torch.tensor([True]))
    torch.testing.assert_close(hand_eye.corrections[0], R @ Q.T)
    torch.testing.assert_close(hand_eye.fresh().reference, hand_eye.reference)
    module = tiny_module(model={"tool_keypoint": True})
    twin = LearnedController(module, DATASET).recalibrated("hand-eye-twin")
    assert twin.name.endswith("-hand-eye-twin")
    reference = twin.recalibration.reference
    assert reference.shape == (2, 3, 3)
    torch.testing.assert_close(reference @ reference.mT, torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    assert all(lane.recalibration.reference is reference for lane in twin.lanes(2))
