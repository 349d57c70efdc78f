"""The grasp-target head (issue 11): exact cLf of predicted cubes, yaw code, keypoints, the loop."""

import math

import numpy as np
import pytest
import torch
import yaml
from cli import clfnet as run  # forked from preloaded modules (tests/cli.py)
from helpers import (
    DATASET,
    above_cube,
    grasp_regressor,
    one_error_line,
    oracle,
    random_cubes,
    store_arrays,
    tiny_module,
    tiny_train_config,
)

from clfnet.control.controllers import LearnedController, OracleController, TeacherForced
from clfnet.control.episode import EpisodeConfig, run_episode
from clfnet.lit.loss import clf_loss
from clfnet.lyapunov import cube_clf
from clfnet.models.encoder import SpatialSoftmax
from clfnet.models.geometry import GraspGeometry
from clfnet.models.grasp_loss import siamese_clf
from clfnet.models.yaw import yaw_code, yaw_from_code, yaw_of
from clfnet.sim.scene import Scene


def test_true_state_grasp_head_is_the_oracle_on_the_dataset(tiny_store):
    a = store_arrays(tiny_store)
    joints, cubes, present = (torch.from_numpy(a[k]) for k in ("joints", "cubes", "present"))
    module = tiny_module(model={"pool": "avg", "refine": False}, data={"perception": "true_state"})
    for mask in (present, None):  # the true mask (training) and the predicted one (the loop)
        out, pred = module(None, joints, cubes, present, mask=mask)
        exact = cube_clf(joints, cubes, present, **module.clf_scales)
        torch.testing.assert_close(out[:, 0, 0], exact.V, atol=1e-6, rtol=0)
        torch.testing.assert_close(out[:, 0, 1:], exact.dV, atol=1e-6, rtol=0)
    # The stored labels too (float32), and the Siamese rows are the exact cLf at theta + dtheta e_i.
    np.testing.assert_allclose(out[:, 0, 0].detach().numpy(), a["clf"], atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(out[:, 0, 1:].detach().numpy(), a["clf_grad"], atol=1e-4, rtol=1e-5)
    shifted = cube_clf(
        joints + 0.05 * torch.eye(6, dtype=torch.float64)[2], cubes, present, **module.clf_scales
    )
    torch.testing.assert_close(out[:, 3, 0], shifted.V, atol=1e-6, rtol=0)


def test_gradients_flow_from_V_and_dV_to_the_predicted_poses(gen):
    model = grasp_regressor(pool="spatial_softmax")
    images = torch.randn(3, 2, 3, 64, 64, generator=gen)
    pred = model(images, torch.randn(3, 72, generator=gen))
    pred.xy.retain_grad()
    pred.yaw_code.retain_grad()
    joints = torch.tensor([0.0, -1.2, 1.5, -1.9, -1.57, 0.0], dtype=torch.float64).repeat(3, 1)
    present = torch.tensor([[True, False, True]] * 3)
    out = siamese_clf(joints, model.cube_poses(pred), present, 0.05, **DATASET.clf_scales)
    cubes = random_cubes(gen, 3)
    exact = cube_clf(joints, cubes, present)
    terms = clf_loss(out.float(), exact.V.float(), exact.dV.float(), alpha=1, beta=6, gamma=0.5, dtheta=0.05)
    terms["loss"].mean().backward()
    target = cube_clf(joints, model.cube_poses(pred).detach(), present).target  # the cube the min chose
    rows = torch.arange(3)
    assert (pred.xy.grad[rows, target].abs().sum(-1) > 0).all()
    assert (pred.yaw_code.grad[rows, target].abs().sum(-1) > 0).all()
    assert (pred.xy.grad[:, 1] == 0).all()  # an absent cube is not in the min
    assert model.encoder.backbone.conv1.weight.grad.abs().sum() > 0  # back into the images' encoder


def test_the_yaw_code_is_invariant_to_quarter_turns(gen):
    yaw = (torch.rand(100, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    for k in (1, 2, -1):
        torch.testing.assert_close(yaw_code(yaw + k * math.pi / 2), yaw_code(yaw))
    back = yaw_from_code(yaw_code(yaw))
    assert (back.abs() <= math.pi / 4 + 1e-12).all()
    d = (back - yaw) / (math.pi / 2)
    torch.testing.assert_close(d, d.round())  # the same yaw modulo 90 degrees
    # So the decoded pose has the same cLf as the true one: the four grasp frames coincide.
    cubes = random_cubes(gen, 50)
    cubes[..., 2] = -0.075
    model = grasp_regressor(perception="true_state", pool="avg", init="auto")
    present = torch.ones(50, 3, dtype=torch.bool)
    decoded = model.cube_poses(model(None, torch.zeros(50, 72), cubes, present))
    torch.testing.assert_close(yaw_code(yaw_of(decoded[..., 3:])), yaw_code(yaw_of(cubes[..., 3:])))
    theta = torch.tensor([0.3, -1.0, 1.4, -2.0, -1.5, 0.4], dtype=torch.float64)
    torch.testing.assert_close(cube_clf(theta, decoded, present).V, cube_clf(theta, cubes, present).V)


def test_spatial_softmax_keypoints_follow_a_shifted_blob():
    pool = SpatialSoftmax(1, keypoints=1)
    with torch.no_grad():
        pool.scores.weight.fill_(1.0)
        pool.scores.bias.zero_()
    h, w = 16, 24
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")

    def blob(cx, cy):  # a score peak one cell wide (a cube at stride 8): Gaussian attention
        return (-((xs - cx) ** 2 + (ys - cy) ** 2) / 2.0).float()[None, None]

    with torch.no_grad():
        x0, y0, _ = pool(blob(8.0, 6.0))[0]
        x1, y1, _ = pool(blob(8.4, 6.0))[0]  # 0.4 of a cell to the right
        x2, y2, _ = pool(blob(8.0, 9.0))[0]
    assert float(x1 - x0) == pytest.approx(0.4 * 2 / w, rel=1e-3) and float(y1 - y0) == pytest.approx(
        0, abs=1e-5
    )
    assert float(y2 - y0) == pytest.approx(3 * 2 / h, rel=1e-3) and float(x2 - x0) == pytest.approx(
        0, abs=1e-5
    )
    assert float(x0) == pytest.approx((8.5) * 2 / w - 1, abs=1e-3)  # pixel centres, not corners


def true_state_controller():
    module = tiny_module(model={"pool": "avg", "refine": False}, data={"perception": "true_state"})
    return LearnedController(module, DATASET)


def test_true_state_grasp_head_servos_like_the_oracle():
    config = EpisodeConfig()
    results = []
    for controller in (oracle(), true_state_controller()):
        with Scene(DATASET.sim) as scene:
            results.append(run_episode(scene, above_cube(), controller, config, DATASET))
    exact, learned = results
    assert learned.outcome == exact.outcome == "reached" and learned.grasped and exact.grasped
    # A resting cube sits a few 1e-5 m off the table prior the head uses for z: a step at most apart.
    assert abs(learned.steps - exact.steps) <= 1
    n = min(learned.steps, exact.steps)
    np.testing.assert_allclose(learned.V[:n], exact.V[:n], atol=1e-3)
    assert min(learned.shadow_cosine) > 0.999 and all(learned.shadow_descent)
    assert max(learned.shadow_target_error_m) < 1e-3


class OffsetOracle(OracleController):
    """Follows the exact cLf of the cubes displaced by ``offset`` (m): it settles beside the cube."""

    def __init__(self, offset):
        super().__init__(**DATASET.clf_scales)
        self.offset = np.asarray(offset)

    def __call__(self, obs):
        cubes = obs.cubes.copy()
        cubes[:, :3] += self.offset
        return super().__call__(type(obs)(obs.theta, obs.images, cubes, obs.present))


def test_convergence_ends_the_episode_and_the_grasp_is_attempted():
    config = EpisodeConfig()
    with Scene(DATASET.sim) as scene:
        r = run_episode(scene, above_cube(), OffsetOracle([0.0, 0.03, 0.0]), config, DATASET)
    assert r.outcome == "converged" and not r.reached and r.grasp_attempted
    assert r.steps < config.time_limit / config.control_period
    assert 0.025 < r.position_error < 0.035  # it settled 3 cm beside the cube
    assert r.V_pred[-1] < config.converge_V
    with Scene(DATASET.sim) as scene:  # with the stop off, the same episode runs to the time limit
        r = run_episode(
            scene,
            above_cube(),
            OffsetOracle([0.0, 0.03, 0.0]),
            EpisodeConfig(converge_dwell=0, time_limit=3),
            DATASET,
        )
    assert r.outcome == "timeout" and r.grasp_attempted


def test_shadow_metrics_equal_the_values_recomputed_from_the_logged_states(tiny_store, tmp_path):
    from clfnet.lit.config import load_config
    from clfnet.lit.run import fit

    cfg = tiny_train_config(
        tiny_store,
        tmp_path,
        trainer={"max_epochs": 1, "limit_train_batches": 1},
        model={"init": "none", "head": "grasp", "pool": "spatial_softmax"},
        loss={"pose_weight": 1.0},
    )
    result = fit(load_config(overrides=cfg))
    learned = LearnedController.load(result.last_checkpoint)
    assert learned.name == "learned-grasp-stereo" and learned.views == ("left", "right")
    with Scene(learned.dataset.sim) as scene:
        r = run_episode(
            scene, above_cube(), learned, EpisodeConfig(time_limit=0.3), learned.dataset, record=True
        )
    assert len(r.states) == len(r.shadow_cosine) == len(r.V_pred) > 0
    for k, state in enumerate(r.states):
        theta, cubes = np.array(state["theta"]), np.array(state["cubes"])
        present = above_cube().present
        true = cube_clf(theta, cubes, present, **learned.dataset.clf_scales).dV.numpy()
        pred = np.array(state["dV_pred"])
        cos = true @ pred / np.linalg.norm(true) / np.linalg.norm(pred)
        assert r.shadow_cosine[k] == pytest.approx(cos, abs=1e-9)
        assert r.shadow_descent[k] == (true @ pred > 0)
        cubes_pred = np.array(state["cubes_pred"])
        target = int(
            cube_clf(theta, cubes_pred, np.array(state["present_pred"]), **learned.dataset.clf_scales).target
        )
        expected = np.linalg.norm(cubes_pred[target, :3] - cubes[target, :3]) if present[target] else math.inf
        assert r.shadow_target_error_m[k] == pytest.approx(expected, abs=1e-9)
    # Teacher-forced: the oracle's trajectory exactly, the model's predictions alongside.
    with Scene(learned.dataset.sim) as scene:
        exact = run_episode(scene, above_cube(), oracle(), EpisodeConfig(time_limit=0.3), learned.dataset)
    with Scene(learned.dataset.sim) as scene:
        teacher = run_episode(
            scene,
            above_cube(),
            TeacherForced(learned, oracle()),
            EpisodeConfig(time_limit=0.3),
            learned.dataset,
        )
    assert teacher.V == exact.V and len(teacher.shadow_cosine) == teacher.steps
    assert exact.shadow_cosine == []


@pytest.mark.parametrize(
    "section,override,message",
    [
        ("model", {"head": "lstm"}, "model.head must be one of thesis, grasp"),
        ("model", {"pool": "max"}, "model.pool must be one of avg, spatial_softmax"),
        ("data", {"perception": "depth"}, "data.perception must be one of images, true_state"),
        ("loss", {"pose_weight": -1.0}, "loss.pose_weight must be >= 0"),
    ],
)
def test_bad_head_pool_perception_and_pose_weight_fail_clearly(
    tiny_store, tmp_path, section, override, message
):
    cfg = tiny_train_config(tiny_store, tmp_path / "runs")
    cfg[section] = {**cfg.get(section, {}), **override}
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    result = run("fit", "--config", str(tmp_path / "c.yaml"))
    assert one_error_line(result) and message in result.stderr, result.stderr
    assert not (tmp_path / "runs").exists()  # nothing written


def test_true_state_needs_the_cube_poses(tiny_store, tmp_path):
    import shutil

    store = tmp_path / "no-cubes.zarr"
    shutil.copytree(tiny_store, store)
    shutil.rmtree(store / "cubes")
    cfg = tiny_train_config(store, tmp_path / "runs", data={"perception": "true_state"})
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    result = run("fit", "--config", str(tmp_path / "c.yaml"))
    assert one_error_line(result) and "lacks the array(s) cubes" in result.stderr, result.stderr
    assert not (tmp_path / "runs").exists()


def test_a_checkpoint_of_an_unknown_head_or_pool_is_refused(tiny_checkpoint, tmp_path):
    ckpt = torch.load(tiny_checkpoint.last_checkpoint, map_location="cpu", weights_only=False)
    for key, value in (("head", "transformer"), ("pool", "attention")):
        bad = {**ckpt, "hyper_parameters": {**ckpt["hyper_parameters"], key: value}}
        torch.save(bad, tmp_path / f"{key}.ckpt")
        result = run(
            "evaluate",
            "--controller",
            "learned",
            "--checkpoint",
            str(tmp_path / f"{key}.ckpt"),
            "--no-mlflow",
            "--out",
            str(tmp_path / "out"),
        )
        assert one_error_line(result) and f"checkpoint of {key} '{value}'" in result.stderr, result.stderr
    assert not (tmp_path / "out").exists()


def test_keypoint_rays_land_on_the_cube_they_see(gen):
    """A cube centroid projected into each camera and mapped to the network input's [-1, 1]
    comes back, through the ray decoder, at its own x, y on the table."""
    from clfnet.data.augment import pad_rows
    from clfnet.sim.scene import CameraConfig, SimConfig, camera_poses

    sim = SimConfig(camera=CameraConfig(width=160, height=120))
    model = grasp_regressor(pool="spatial_softmax", sim=sim)
    g = model.geometry
    cubes = random_cubes(gen, 5)[..., :3].numpy()
    cubes[..., 2] = g.cube_z
    poses, K = camera_poses(sim.scene, sim.camera), sim.camera.intrinsics()
    pad = pad_rows(120)
    keypoints = []
    for view in ("left", "right"):
        T = poses[view]
        local = (cubes - T[:3, 3]) @ T[:3, :3]
        uv = (local @ K.T)[..., :2] / local[..., 2:]
        keypoints.append(
            np.stack([uv[..., 0] / 160 * 2 - 1, (uv[..., 1] + pad) / (120 + 2 * pad) * 2 - 1], -1)
        )
    points = model.table_points(torch.from_numpy(np.stack(keypoints, 1)))  # (5, 2 views, 3 cubes, 2)
    points = 3.0 * torch.atanh(points / 3.0)  # undo the soft limit (RAY_BOX)
    x = g.centre_x + g.half_x * points[..., 0]
    y = g.centre_y + g.half_y * points[..., 1]
    for view in range(2):
        np.testing.assert_allclose(x[:, view].numpy(), cubes[..., 0], atol=1e-8)
        np.testing.assert_allclose(y[:, view].numpy(), cubes[..., 1], atol=1e-8)
    # and image_points is the projection itself (what the training glimpses are cut around)
    np.testing.assert_allclose(
        model.image_points(torch.from_numpy(cubes)).numpy(), np.stack(keypoints, 1), atol=1e-9
    )


def test_glimpses_are_cut_at_the_true_cubes_in_training_and_train_the_yaw_only(gen):
    """In training a present cube's glimpses sit at its true image position (jittered by about a
    pixel); an absent cube's, and every glimpse in evaluation, at the keypoints. The yaw term's
    gradient reaches the glimpse networks and neither the keypoints nor the MLP."""
    from clfnet.models.grasp import GLIMPSE_JITTER_PIXELS
    from clfnet.models.grasp_loss import pose_loss

    model = grasp_regressor(pool="spatial_softmax")
    seen = []
    patches = model.patches
    model.patches = lambda images, centres: seen.append(centres) or patches(images, centres)
    images = torch.randn(4, 2, 3, 64, 64, generator=gen)
    cubes, present = random_cubes(gen, 4), torch.tensor([[True, False, True]] * 4)
    pred = model.train()(images, torch.randn(4, 72, generator=gen), cubes, present)
    keypoints = model.encoder.keypoints_of(model.features(images), 3)
    pixel = 64 / 2  # input pixels per unit of [-1, 1]
    error = (seen[0] - model.image_points(cubes[..., :3]).float()).abs() * pixel
    assert error[:, :, [0, 2]].max() < 6 * GLIMPSE_JITTER_PIXELS and error[:, :, [0, 2]].max() > 0
    torch.testing.assert_close(seen[0][:, :, 1], keypoints[:, :, 1])
    model.eval()(images, torch.randn(4, 72, generator=gen), cubes, present)
    torch.testing.assert_close(seen[1], model.encoder.keypoints_of(model.features(images), 3))

    model.train().zero_grad()
    pose_loss(pred, cubes, present, model.geometry)["pose_yaw"].mean().backward()
    assert model.patch_net[0].weight.grad.abs().sum() > 0
    assert model.encoder.keypoints.scores.weight.grad is None
    assert model.head[-1].weight.grad is None


def test_a_glimpse_grid_pools_each_patch_into_cells_whose_mean_is_the_one_average(gen):
    """``model.glimpse_grid`` 3 keeps where in the patch its features are: the same patch network
    pooled to 3x3 cells instead of one average (the 6x6 map's 2x2 blocks, so the cells' mean is
    the average), and the glimpse MLP reads every cell of every view; its yaw trains the patches."""
    from clfnet.models.config import ModelConfig
    from clfnet.models.grasp import GLIMPSE_CHANNELS, GLIMPSE_PIXELS
    from clfnet.models.grasp_loss import pose_loss

    one = grasp_regressor(pool="spatial_softmax").eval()
    grid = grasp_regressor(pool="spatial_softmax", glimpse_grid=3).eval()
    grid.patch_net[:-2].load_state_dict(one.patch_net[:-2].state_dict())
    patches = torch.randn(5, 3, GLIMPSE_PIXELS, GLIMPSE_PIXELS, generator=gen)
    with torch.no_grad():
        cells = grid.patch_net(patches).reshape(5, GLIMPSE_CHANNELS, 9)
        torch.testing.assert_close(cells.mean(-1), one.patch_net(patches))
        assert not torch.allclose(cells, cells.mean(-1, keepdim=True).expand_as(cells))
    assert grid.glimpse[0].in_features == 2 * GLIMPSE_CHANNELS * 9 + 3

    images = torch.randn(2, 2, 3, 64, 64, generator=gen)
    cubes, present = random_cubes(gen, 2), torch.tensor([[True, True, False]] * 2)
    pred = grid.train()(images, torch.randn(2, 72, generator=gen), cubes, present)
    pose_loss(pred, cubes, present, grid.geometry)["pose_yaw"].mean().backward()
    assert grid.patch_net[0].weight.grad.abs().sum() > 0
    for bad in (0, 7, 2.5):
        with pytest.raises(ValueError, match="model.glimpse_grid is a number of cells a side"):
            grasp_regressor(pool="spatial_softmax", glimpse_grid=bad)
    with pytest.raises(ValueError, match="model.glimpse_grid and model.glimpse_pixels shape the grasp head"):
        ModelConfig(head="thesis", pool="avg", refine=False, glimpse_grid=3).check()


def test_a_larger_glimpse_on_a_larger_input_cuts_the_same_field_at_its_finer_pixels(gen):
    """``model.glimpse_pixels`` 48 on a 128-pixel input covers the image a 24-pixel glimpse covers
    on a 64-pixel one (a ramp image reads back each patch pixel's coordinate), its training jitter
    scales with it, and its grid may be as fine as its 12x12 feature map."""
    from clfnet.models.config import ModelConfig
    from clfnet.models.grasp import GLIMPSE_JITTER_PIXELS
    from clfnet.models.grasp_loss import pose_loss

    centres = torch.tensor([[[[0.1, -0.2], [0.0, 0.0], [-0.3, 0.25]]] * 2])  # (1, 2 views, 3, 2)
    spans = {}
    for pixels, size in ((24, 64), (48, 128)):
        model = grasp_regressor(pool="spatial_softmax", glimpse_pixels=pixels).eval()
        ramp = (torch.arange(size) + 0.5) / size * 2 - 1  # each pixel centre's x in [-1, 1]
        images = ramp.expand(1, 2, 3, size, size)
        patch = model.patches(images, centres)[0, 0, :, 0]  # (3 cubes, P, P): x of each patch pixel
        assert patch.shape == (3, pixels, pixels)
        spans[pixels] = patch[:, 0, -1] - patch[:, 0, 0]  # each patch's width in [-1, 1] units
        torch.testing.assert_close(
            patch[..., 1:] - patch[..., :-1], torch.full_like(patch[..., 1:], 2 / size)
        )
    torch.testing.assert_close(spans[48], spans[24], atol=2 / 128, rtol=0)

    model = grasp_regressor(pool="spatial_softmax", glimpse_pixels=48, glimpse_grid=12)
    seen = []
    cut = model.patches
    model.patches = lambda images, c: seen.append(c) or cut(images, c)
    images = torch.randn(64, 2, 3, 128, 128, generator=gen)
    cubes, present = random_cubes(gen, 64), torch.ones(64, 3, dtype=torch.bool)
    pred = model.train()(images, torch.randn(64, 72, generator=gen), cubes, present)
    error = (seen[0] - model.image_points(cubes[..., :3]).float()) * (128 / 2)  # input pixels
    # the jitter's spread doubles with the glimpse: 3 px per axis on this input (1.5 at 24 px)
    assert 1.5 * GLIMPSE_JITTER_PIXELS < error.std() < 2.5 * GLIMPSE_JITTER_PIXELS
    pose_loss(pred, cubes, present, model.geometry)["pose_yaw"].mean().backward()
    assert model.patch_net[0].weight.grad.abs().sum() > 0
    assert model.glimpse[0].in_features == 2 * 64 * 12 * 12 + 3
    for bad in (6, 26, 0, 24.0):
        with pytest.raises(ValueError, match="model.glimpse_pixels is a patch side, a multiple of 4"):
            grasp_regressor(pool="spatial_softmax", glimpse_pixels=bad)
    with pytest.raises(ValueError, match="1 to 6 \\(a 24-pixel glimpse's feature map is 6x6\\)"):
        grasp_regressor(pool="spatial_softmax", glimpse_grid=12)
    with pytest.raises(ValueError, match="model.glimpse_grid and model.glimpse_pixels shape the grasp head"):
        ModelConfig(head="thesis", pool="avg", refine=False, glimpse_pixels=48).check()


def test_a_grasp_head_with_no_pose_term_is_refused(tiny_store, tmp_path):
    cfg = tiny_train_config(
        tiny_store,
        tmp_path / "runs",
        model={"init": "none", "head": "grasp", "pool": "spatial_softmax"},
        loss={"pose_weight": 0.0},
    )
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    result = run("fit", "--config", str(tmp_path / "c.yaml"))
    assert one_error_line(result) and "leaves the grasp head's yaw untrained" in result.stderr, result.stderr
    assert not (tmp_path / "runs").exists()


def test_the_ray_term_asks_for_ray_points_a_keypoint_can_give():
    """table_points limits ray points softly (RAY_BOX tanh): the ray term's target is limited the
    same way, so a keypoint exactly on a far cube costs nothing (the raw target cost 3.5% extra)."""
    from clfnet.models.geometry import RAY_BOX
    from clfnet.models.grasp import GraspPrediction
    from clfnet.models.grasp_loss import pose_loss
    from clfnet.sim.scene import SimConfig

    g = GraspGeometry.from_sim(SimConfig())
    xy = torch.tensor([[[1.0, -1.0], [0.5, 0.2], [-1.0, 1.0]]])  # normalised: at the workspace's corners
    cubes = torch.zeros(1, 3, 7)
    cubes[..., 0], cubes[..., 1] = g.centre_x + xy[..., 0] * g.half_x, g.centre_y + xy[..., 1] * g.half_y
    cubes[..., 2], cubes[..., 6] = g.cube_z, 1.0  # resting
    present = torch.ones(1, 3, dtype=torch.bool)
    on_cube = RAY_BOX * torch.tanh(xy / RAY_BOX)  # what table_points gives for a keypoint on each cube
    pred = GraspPrediction(
        torch.full((1, 3), 10.0), xy, yaw_code(torch.zeros(1, 3)), on_cube[:, None].repeat(1, 2, 1, 1)
    )
    assert pose_loss(pred, cubes, present, g)["pose_rays"].item() == pytest.approx(0.0, abs=1e-10)
    assert (on_cube - xy).abs().max() > 0.03  # the raw target would have asked for more
