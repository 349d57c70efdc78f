"""Stereo as stereo (issue 36): cube positions from the pair's rays, with no table-plane prior."""

import math

import numpy as np
import pytest
import torch
from helpers import grasp_regressor, random_cubes

from clfnet.sim.scene import SimConfig, camera_poses


def points_off_the_plane(gen, model, n=64):
    """The three cubes' centres of ``n`` scenes, each up to 5 cm above or below the resting plane:
    ``(n, 3, 3)``."""
    points = random_cubes(gen, n)[..., :3].clone()
    up = (torch.rand(n, 3, generator=gen, dtype=torch.float64) - 0.5) * 0.1
    points[..., 2] = model.geometry.cube_z + up
    return points


def test_triangulated_keypoints_give_their_points_back_off_the_plane(gen):
    model = grasp_regressor()
    points = points_off_the_plane(gen, model)
    keypoints = model.image_points(points)  # (n, 2 views, 3, 2)
    assert (keypoints.abs() < 1).all()  # all seen, none clamped to the border
    np.testing.assert_allclose(model.triangulate(keypoints).numpy(), points.numpy(), atol=1e-9)
    # The plane's rays put the same keypoints where the plane is, centimetres away: the prior.
    plane = model.table_points(keypoints)
    g = model.geometry
    x = g.centre_x + g.half_x * 3 * torch.atanh(plane[..., 0] / 3)
    assert (x - points[:, None, :, 0]).abs().max() > 0.05


def test_triangulation_degrades_along_the_viewing_direction_as_stereo_predicts(gen):
    """With Gaussian pixel noise sigma in each view, the error along the viewing direction is
    about Z^2 * sqrt(2) sigma / (f b) (the disparity's), and much larger than the error across it."""
    sim = SimConfig()
    model = grasp_regressor(sim=sim)
    points = points_off_the_plane(gen, model, n=700)
    clean = model.image_points(points)
    width, height = model.geometry.image_size
    pad = model.geometry.pad_rows
    sigma = 0.5  # pixels
    scale = torch.tensor([2 / width, 2 / (height + 2 * pad)], dtype=torch.float64)
    noisy = clean + torch.randn(clean.shape, generator=gen, dtype=torch.float64) * sigma * scale
    error = (model.triangulate(noisy) - points).flatten(0, 1)
    centre = torch.as_tensor(np.mean([T[:3, 3] for T in camera_poses(sim.scene, sim.camera).values()], 0))
    ray = points.flatten(0, 1) - centre
    Z = ray.norm(dim=-1)
    along = (error * ray / Z[:, None]).sum(-1)
    across = (error - along[:, None] * ray / Z[:, None]).norm(dim=-1)
    f = height / 2 / math.tan(math.radians(sim.camera.fov_deg) / 2)
    expected = Z**2 * math.sqrt(2) * sigma / (f * sim.camera.baseline)
    ratio = (along.abs() / expected).mean().item()
    assert 0.6 < ratio < 1.1  # E|N(0, 1)| = 0.80 of the rms
    assert along.abs().mean() > 10 * across.mean()


def test_triangulation_is_refused_to_a_mono_model():
    model = grasp_regressor(mode="mono")
    with pytest.raises(ValueError, match="two views"):
        model.triangulate(torch.zeros(1, 1, 3, 2))


def test_clfnet_depth_splits_the_validation_errors_along_and_across_the_line_of_sight(tiny_store, tmp_path):
    import pandas as pd
    import yaml
    from cli import clfnet as run
    from helpers import tiny_train_config

    grasp = {"init": "none", "head": "grasp", "pool": "spatial_softmax"}
    cfg = tiny_train_config(
        tiny_store, tmp_path, trainer={"max_epochs": 1, "limit_train_batches": 1}, model=grasp
    )
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    before = run("depth", "--config", str(tmp_path / "c.yaml"))
    assert before.returncode == 2 and "train it first" in before.stderr
    assert run("fit", "--config", str(tmp_path / "c.yaml")).returncode == 0
    out = tmp_path / "depth" / "e.csv"  # a folder not made yet
    result = run("depth", "--config", str(tmp_path / "c.yaml"), "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "plane: along / across | triangulated: along / across" in result.stdout
    errors = pd.read_csv(out)
    assert len(errors) > 0 and "| all (" in result.stdout and "| seen >= 90% (" in result.stdout
    from clfnet.viewbins import DISTANCE_BINS, SEEN_BINS, depth_table

    cubes = {r["bin"]: r["cubes"] for r in depth_table(errors)}  # each cube in one bin of each split
    assert (
        sum(cubes[b] for b in DISTANCE_BINS)
        == sum(cubes[b] for b in SEEN_BINS)
        == cubes["all"]
        == len(errors)
    )
    # The plane's point differs from the true cube in x, y only (z is the prior, true to ~1e-5 m):
    # split along and across the line of sight, its length is the table error the head reports.
    split = np.hypot(errors.plane_along_m, errors.plane_across_m)
    np.testing.assert_allclose(split, errors.error_m, atol=1e-4)
    assert np.isfinite(errors.triangulated_along_m).all()
    assert "the table's height from one image's triangulated cubes" in result.stdout
    # each cube's yaw is the store's, modulo the cube's 90 degrees; its error modulo them too
    from clfnet.data.store import open_store
    from clfnet.models.yaw import yaw_of

    quaternions = torch.as_tensor(open_store(tiny_store)["cubes"][:][errors["sample"], errors["cube"], 3:])
    stored = np.rad2deg(yaw_of(quaternions).numpy())
    np.testing.assert_allclose((stored - errors.yaw_deg + 45) % 90 - 45, 0, atol=1e-4)
    assert (errors.yaw_deg.abs() <= 45).all() and errors.yaw_error_deg.between(0, 45).all()
    # The triangulated height error is the z part of the triangulated error, along or across.
    assert (
        errors.triangulated_height_m.abs()
        <= np.hypot(errors.triangulated_along_m, errors.triangulated_across_m) + 1e-9
    ).all()
    mono = {**cfg, "data": {**cfg["data"], "mode": "mono"}}
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(mono))
    assert run("fit", "--config", str(tmp_path / "m.yaml")).returncode == 0
    result = run("depth", "--config", str(tmp_path / "m.yaml"))
    assert result.returncode == 0 and "triangulated" not in result.stdout  # one view: nothing to triangulate
    assert "tool keypoint" not in result.stdout


def test_clfnet_depth_measures_the_tool_keypoint_and_the_rotation_the_loop_would_take_from_it(
    tiny_store, tmp_path
):
    import yaml
    from cli import clfnet as run
    from helpers import tiny_train_config

    from clfnet.lit.config import load_config
    from clfnet.viewbins import validation_tables

    grasp = {"init": "none", "head": "grasp", "pool": "spatial_softmax", "tool_keypoint": True}
    cfg = tiny_train_config(
        tiny_store, tmp_path, trainer={"max_epochs": 1, "limit_train_batches": 1}, model=grasp
    )
    (tmp_path / "t.yaml").write_text(yaml.safe_dump(cfg))
    assert run("fit", "--config", str(tmp_path / "t.yaml")).returncode == 0
    result = run("depth", "--config", str(tmp_path / "t.yaml"))
    assert result.returncode == 0, result.stderr
    assert "the tool keypoint in" in result.stdout and "deg per view" in result.stdout
    checkpoint = next((tmp_path / "checkpoints").glob("*/last.ckpt"))
    tool = validation_tables(load_config(tmp_path / "t.yaml"), str(checkpoint))["tool"]
    assert len(tool) > 0 and set(tool.view) <= {0, 1}
    assert f"in {len(tool)} views that see it: refined {tool.refined_px.mean():.2f} px" in result.stdout
    # the rotation is the tool's pixel error seen as an angle: the views whose tool is further
    # off turn further (an untrained head's are all far off, so only on average)
    angle = np.linalg.norm(tool[["rotation_x_deg", "rotation_y_deg", "rotation_z_deg"]].to_numpy(), axis=1)
    far = tool.refined_px.to_numpy() > tool.refined_px.median()
    assert angle[far].mean() > angle[~far].mean() > 0


def test_triangulated_cube_poses_put_cubes_off_the_plane_where_the_rays_meet(gen):
    from clfnet.models.grasp import GraspPrediction
    from clfnet.models.yaw import yaw_code

    model = grasp_regressor()
    points = points_off_the_plane(gen, model, n=8)
    yaw = torch.rand(8, 3, generator=gen, dtype=torch.float64) - 0.5
    pred = GraspPrediction(
        logit=torch.ones(8, 3),
        xy=torch.zeros(8, 3, 2),  # the plane's answer: the workspace centre, at the resting height
        yaw_code=yaw_code(yaw),
        keypoints=model.image_points(points).float(),
    )
    poses = model.cube_poses(pred, positions="triangulated")
    np.testing.assert_allclose(poses[..., :3].numpy(), points.numpy(), atol=1e-4)  # float32 keypoints
    np.testing.assert_allclose(poses[..., 3:].numpy(), model.cube_poses(pred)[..., 3:].numpy())
    assert (model.cube_poses(pred)[..., 2] == model.geometry.cube_z).all()
    with pytest.raises(ValueError, match="geometry must be one of plane, triangulated"):
        model.cube_poses(pred, positions="disparity")
    # A keypoint at the image's edge in one view and the other's in the other: kept in the box.
    stray = pred._replace(keypoints=torch.tensor([[[[-1.0, -1.0]] * 3, [[1.0, 1.0]] * 3]]))
    z = model.cube_poses(
        stray._replace(logit=torch.ones(1, 3), yaw_code=yaw_code(yaw[:1])), positions="triangulated"
    )
    assert ((z[..., 2] - model.geometry.cube_z).abs() <= 0.3 + 1e-12).all()


def test_triangulating_controllers_need_a_stereo_grasp_head_with_keypoints():
    from helpers import DATASET, tiny_module

    from clfnet.control.controllers import LearnedController

    controller = LearnedController(tiny_module(), DATASET).with_geometry("triangulated")
    assert controller.name == "learned-grasp-stereo-triangulated" and controller.geometry == "triangulated"
    for model, data, message in (
        ({"pool": "avg", "refine": False}, {}, "has none"),
        ({"head": "thesis", "pool": "avg", "refine": False}, {}, "has none"),
        ({}, {"mode": "mono"}, "needs two views"),
    ):
        with pytest.raises(ValueError, match=message):
            LearnedController(tiny_module(model=model, data=data), DATASET).with_geometry("triangulated")


def test_the_table_fit_keeps_a_calibrated_table_and_measures_one_that_is_off(gen):
    from clfnet.control.table import TABLE_TOLERANCE_M, TableFit

    fit = TableFit()
    present = torch.tensor([True, True, False])
    assert fit.measured is None and fit.offset == 0.0  # nothing seen yet: the config's table
    for _ in range(20):  # the pair's heights scatter by a centimetre about a calibrated table
        noise = torch.randn(3, generator=gen, dtype=torch.float64) * 0.01
        assert (
            fit(noise + torch.tensor([0.0, 0.0, 0.25]), present) == 0.0
        )  # the absent cube's stray height ignored
    assert abs(fit.measured) < TABLE_TOLERANCE_M
    fit.reset()
    offsets = [
        fit(torch.full((3,), 0.03) + torch.randn(3, generator=gen, dtype=torch.float64) * 0.01, present)
        for _ in range(20)
    ]
    assert abs(offsets[-1] - 0.03) < 0.005
    fit(torch.tensor([-1.0, -1.0, 0.0]), present)  # one step of stray keypoints: the median holds
    assert abs(fit.offset - 0.03) < 0.005
    fit.reset()
    assert (
        fit(torch.full((3,), 0.03), torch.zeros(3, dtype=torch.bool)) == 0.0
    )  # no cube seen: nothing measured
    with pytest.raises(ValueError, match="tolerance"):
        TableFit(tolerance=-0.01)


def test_the_table_fit_takes_the_heads_own_reading_of_a_calibrated_table_off():
    """A head that reads a calibrated table 3 mm high: at 12 mm its reading leaves the trained plane
    for one 12 mm up; less its bias, it keeps the plane, and a raised table is measured true."""
    from clfnet.control.table import TableFit

    present = torch.ones(3, dtype=torch.bool)
    plain, unbiased = TableFit(), TableFit(bias=0.003)
    for fit in (plain, unbiased):
        fit(torch.full((3,), 0.012, dtype=torch.float64), present)
    assert plain.offset == pytest.approx(0.012) and unbiased.offset == 0.0
    assert unbiased.measured == pytest.approx(0.009)  # what the episode row records
    unbiased.reset()
    assert unbiased(torch.full((3,), 0.033, dtype=torch.float64), present) == pytest.approx(0.03)
    with pytest.raises(ValueError, match="bias"):
        TableFit(bias=0.02)  # a reading beyond the tolerance is no calibrated table


def test_the_fitted_geometry_puts_cubes_on_a_raised_table_where_they_are(gen):
    """Cubes resting on a table 3 cm above the config's: the plane's rays put them centimetres away
    along their lines of sight; the table measured from the same keypoints' triangulation, and the
    rays cast onto it, gives them back."""
    from clfnet.control.table import TableFit
    from clfnet.models.grasp import GraspPrediction
    from clfnet.models.yaw import yaw_code

    model = grasp_regressor()
    g = model.geometry
    points = random_cubes(gen, 8)[..., :3].clone()
    points[..., 2] = g.cube_z + 0.03
    keypoints = model.image_points(points)
    pred = GraspPrediction(
        logit=torch.ones(8, 3),
        xy=model.table_points(keypoints).mean(1),  # the plane's answer, no correction
        yaw_code=yaw_code(torch.zeros(8, 3, dtype=torch.float64)),
        keypoints=keypoints,
    )
    plane = model.cube_poses(pred)[..., :3]
    assert ((plane - points).norm(dim=-1) > 0.03).all()
    above = model.triangulate(keypoints)[..., 2] - g.cube_z
    heights = torch.tensor([TableFit()(above[i], torch.ones(3, dtype=torch.bool)) for i in range(8)])
    np.testing.assert_allclose(heights.numpy(), 0.03, atol=1e-9)
    fitted = model.cube_poses(model.recast(pred, heights=heights), positions="fitted", heights=heights)
    xy = (fitted[..., :2] - torch.tensor([g.centre_x, g.centre_y])) / torch.tensor([g.half_x, g.half_y])
    xy = 3 * torch.atanh(xy / 3)  # table_points' soft box undone (RAY_BOX)
    back = torch.tensor([g.centre_x, g.centre_y]) + xy * torch.tensor([g.half_x, g.half_y])
    np.testing.assert_allclose(back.numpy(), points[..., :2].numpy(), atol=1e-9)
    np.testing.assert_allclose(fitted[..., 2].numpy(), points[..., 2].numpy(), atol=1e-12)
    for positions, given in (("fitted", None), ("plane", heights)):
        with pytest.raises(ValueError, match="heights go with positions in"):
            model.cube_poses(pred, positions=positions, heights=given)


def test_a_fitting_controller_measures_the_table_per_lane_and_forgets_it_per_episode():
    from helpers import DATASET, tiny_module

    from clfnet.control.controllers import LearnedController
    from clfnet.control.table import TableFit

    controller = LearnedController(tiny_module(), DATASET).with_geometry("fitted")
    assert controller.name == "learned-grasp-stereo-fitted" and isinstance(controller.table, TableFit)
    a, b = controller.lanes(2)
    assert a.table is not b.table and a.table is not controller.table
    a.table.steps.append(0.03)
    a.reset()
    assert a.table.measured is None
    biased = LearnedController(tiny_module(), DATASET).with_geometry("per-cube", 0.0025)
    assert biased.name == "learned-grasp-stereo-per-cube-bias+2.5mm"  # its own cells
    assert [lane.table.bias for lane in biased.lanes(2)] == [0.0025, 0.0025]
    with pytest.raises(ValueError, match="needs two views"):
        LearnedController(tiny_module(data={"mode": "mono"}), DATASET).with_geometry("fitted")


def test_an_episode_row_records_the_measured_table_only_when_fitting():
    from helpers import DATASET, above_cube, tiny_module

    from clfnet.control.controllers import LearnedController
    from clfnet.control.episode import EpisodeConfig, run_episode
    from clfnet.sim.scene import Scene

    config = EpisodeConfig(time_limit=0.2)  # a few control steps: the row, not the reach, is tested
    plain = LearnedController(tiny_module(), DATASET)
    fitted, per_cube = plain.with_geometry("fitted"), plain.with_geometry("per-cube")
    rows = {}
    for controller in (plain, fitted, per_cube):
        with Scene(DATASET.sim) as scene:
            rows[controller.name] = run_episode(scene, above_cube(), controller, config, DATASET)
    assert rows[plain.name].table_offset_m is None
    measured = rows[fitted.name].table_offset_m
    # Random weights see cubes everywhere: the median of their triangulated heights, kept in range.
    assert measured == fitted.table.measured and -0.1 <= measured <= 0.3 and len(fitted.table.steps) > 1
    # per-cube records the table it measured too, and kept each cube's heights on the way
    assert rows[per_cube.name].table_offset_m == per_cube.table.measured and per_cube.table.cubes


def test_the_ray_term_asks_each_keypoint_to_sit_on_its_cube_off_the_plane(gen):
    """Each view's ray target is where a keypoint exactly on the cube's image casts onto the plane
    (table_points of image_points): the cube's own x, y at rest, further along the line of sight raised."""
    from clfnet.models.geometry import RAY_BOX
    from clfnet.models.grasp_loss import ray_targets

    model = grasp_regressor()
    g = model.geometry
    points = points_off_the_plane(gen, model)
    cubes = torch.cat([points, torch.zeros(*points.shape[:2], 4, dtype=torch.float64)], -1)
    on_cube = model.table_points(model.image_points(points)).float()
    torch.testing.assert_close(ray_targets(cubes, g, 2), on_cube, atol=1e-6, rtol=0)
    assert ray_targets(cubes, g, 1).shape == (len(points), 1, 3, 2)  # a mono head's one view
    cubes[..., 2] = g.cube_z
    xy = torch.stack([(cubes[..., 0] - g.centre_x) / g.half_x, (cubes[..., 1] - g.centre_y) / g.half_y], -1)
    rest = RAY_BOX * torch.tanh(xy / RAY_BOX)
    torch.testing.assert_close(ray_targets(cubes, g, 2), rest[:, None].expand(-1, 2, -1, -1).float())
    assert (on_cube - rest[:, None]).abs().max() > 0.05  # raised cubes' targets moved


def test_the_per_cube_fit_finds_a_cube_on_a_block_and_keeps_the_others_on_the_table(gen):
    from clfnet.control.table import TableFit

    fit = TableFit()
    present = torch.tensor([True, True, True])
    assert torch.equal(fit.cube_offsets(3), torch.zeros(3, dtype=torch.float64))  # nothing seen
    for _ in range(30):  # the table 2 cm up; the blue cube on a 3 cm block on it; 5 mm of scatter
        truth = torch.tensor([0.02, 0.02, 0.05], dtype=torch.float64)
        fit(truth + torch.randn(3, generator=gen, dtype=torch.float64) * 0.005, present)
    offsets = fit.cube_offsets(3)
    assert offsets[0] == offsets[1] == fit.offset and abs(fit.offset - 0.02) < 0.003
    assert abs(offsets[2] - 0.05) < 0.004
    fit.reset()
    fit(torch.tensor([0.0, 0.004, 0.04], dtype=torch.float64), present)
    assert fit.cube_offsets(3).tolist() == [0.0, 0.0, 0.04]  # within the tolerance of the table: on it
    fit.reset()
    fit(torch.tensor([0.03, 0.25, 0.03], dtype=torch.float64), torch.tensor([True, False, True]))
    assert fit.cube_offsets(3).tolist() == [0.03, 0.03, 0.03] and fit.cubes.keys() == {
        0,
        2,
    }  # unseen: the table's


def test_the_per_cube_geometry_puts_cubes_on_blocks_where_they_are(gen):
    """Each cube on its own block (0-4 cm): the table's one fitted height misplaces them, each
    cube's own measured height, its rays cast onto it, gives them back."""
    from clfnet.control.table import TableFit
    from clfnet.models.grasp import GraspPrediction
    from clfnet.models.yaw import yaw_code

    model = grasp_regressor()
    g = model.geometry
    points = random_cubes(gen, 8)[..., :3].clone()
    points[..., 2] = g.cube_z + torch.tensor([0.0, 0.02, 0.04], dtype=torch.float64)
    keypoints = model.image_points(points)
    pred = GraspPrediction(
        logit=torch.ones(8, 3),
        xy=model.table_points(keypoints).mean(1),
        yaw_code=yaw_code(torch.zeros(8, 3, dtype=torch.float64)),
        keypoints=keypoints,
    )
    above = model.triangulate(keypoints)[..., 2] - g.cube_z
    results = {}
    for geometry in ("fitted", "per-cube"):
        fits = [TableFit() for _ in range(8)]
        table = torch.tensor([fit(above[i], torch.ones(3, dtype=torch.bool)) for i, fit in enumerate(fits)])
        heights = torch.stack([fit.cube_offsets(3) for fit in fits]) if geometry == "per-cube" else table
        poses = model.cube_poses(model.recast(pred, heights=heights), positions=geometry, heights=heights)
        centre, half = torch.tensor([g.centre_x, g.centre_y]), torch.tensor([g.half_x, g.half_y])
        xy = centre + 3 * torch.atanh((poses[..., :2] - centre) / half / 3) * half  # RAY_BOX undone
        results[geometry] = (torch.cat([xy, poses[..., 2:3]], -1) - points).norm(dim=-1)
    assert results["per-cube"].max() < 1e-6
    assert results["fitted"][:, [0, 2]].min() > 0.02  # one table height: the lowest and highest cubes off


def test_the_command_line_offers_every_geometry():
    from helpers import DATASET, tiny_module

    from clfnet.cli import build_parser
    from clfnet.control.controllers import LearnedController
    from clfnet.models.geometry import GEOMETRIES

    for command in ("evaluate", "robustness"):
        args = build_parser().parse_args([command, *(f"--geometry={g}" for g in GEOMETRIES)])
        assert tuple(args.geometry) == GEOMETRIES
    controller = LearnedController(tiny_module(), DATASET).with_geometry("per-cube")
    assert controller.name == "learned-grasp-stereo-per-cube" and controller.table is not None
