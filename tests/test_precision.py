"""The levers of the learned controller's precision (issue 22): the fusion of cube estimates over
an episode, why an unreached episode failed, and bf16 training on the CPU."""

import json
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
    tiny_module,
    tiny_train_config,
)

from clfnet.control.controllers import LearnedController, OracleController
from clfnet.control.episode import EpisodeConfig, run_episode
from clfnet.control.fusion import CubeFusion, FusionConfig
from clfnet.control.protocol import Observation, Prediction
from clfnet.control.stats import paired, summarise
from clfnet.lit.config import TrainerConfig, cpu_bf16
from clfnet.lyapunov import cube_clf
from clfnet.models.grasp import GLIMPSE_PIXELS
from clfnet.models.yaw import yaw_code, yaw_from_code
from clfnet.sim.scene import Scene

SCALE = (0.25, 0.3)  # m per normalised unit, x and y


def still_cube_estimates(rng, steps, noise_m=0.01, yaw=0.3, noise_deg=4.0):
    """Noisy per-step estimates of three still cubes: xy (normalised), yaw code, logit."""
    xy_true = torch.tensor([[0.1, -0.2], [0.5, 0.4], [-0.3, 0.0]], dtype=torch.float64)
    out = []
    for _ in range(steps):
        xy = xy_true + torch.from_numpy(rng.normal(0, noise_m, (3, 2))) / torch.tensor(SCALE)
        psi = yaw + np.radians(rng.normal(0, noise_deg, 3))
        code = yaw_code(torch.from_numpy(psi)) * 0.8  # the head's code is not of unit length
        out.append((xy, code, torch.tensor([3.0, 2.0, -4.0], dtype=torch.float64)))
    return xy_true, out


def test_fusion_is_the_identity_for_one_step_and_after_a_reset(rng):
    fusion = CubeFusion(FusionConfig(), SCALE)
    _, estimates = still_cube_estimates(rng, 5)
    for xy, code, logit in estimates[:4]:
        fusion(xy, code, logit)
    fusion.reset()  # a new episode
    xy, code, logit = estimates[4]
    fused_xy, fused_code, fused_logit = fusion(xy, code, logit)
    torch.testing.assert_close(fused_xy, xy, rtol=0, atol=1e-15)
    torch.testing.assert_close(yaw_from_code(fused_code), yaw_from_code(code), rtol=0, atol=1e-12)
    torch.testing.assert_close(fused_logit, logit, rtol=0, atol=0)


def test_fusion_reduces_the_spread_of_noisy_estimates_of_a_still_cube(rng):
    fusion = CubeFusion(FusionConfig(), SCALE)
    xy_true, estimates = still_cube_estimates(rng, 40)
    raw, fused = [], []
    for xy, code, logit in estimates:
        fused_xy, fused_code, _ = fusion(xy, code, logit)
        raw.append(((xy - xy_true) * torch.tensor(SCALE)).norm(dim=-1))
        fused.append(((fused_xy - xy_true) * torch.tensor(SCALE)).norm(dim=-1))
    # 40 estimates of 1 cm noise: the mean is about sqrt(40) = 6x closer than one estimate.
    assert fused[-1].max() < raw[-1].median() / 3 and raw[-1].median() > 0.005
    # The yaw, a circular mean on the 4 psi code, likewise: 4 degrees of noise -> well under 2.
    yaw = torch.rad2deg(yaw_from_code(fused_code))
    assert (yaw - math.degrees(0.3)).abs().max() < 2.0


def test_the_circular_mean_of_yaws_either_side_of_the_codes_wrap_is_not_their_average():
    fusion = CubeFusion(FusionConfig(), SCALE)
    xy, logit = torch.zeros(3, 2, dtype=torch.float64), torch.ones(3, dtype=torch.float64)
    for degrees in (44.0, -44.0):  # 2 degrees apart modulo 90, their arithmetic mean 0 is 44 off
        _, code, _ = fusion(xy, yaw_code(torch.full((3,), math.radians(degrees), dtype=torch.float64)), logit)
    assert torch.rad2deg(yaw_from_code(code)).abs().min() > 44.0  # 45 = -45: the cube's symmetry


def test_fusion_holds_out_an_outlier_and_starts_afresh_when_a_cube_moves(rng):
    config = FusionConfig(gate_m=0.03, moved_steps=3)
    fusion = CubeFusion(config, SCALE)
    xy_true, estimates = still_cube_estimates(rng, 20, noise_m=0.002)
    for xy, code, logit in estimates[:10]:
        before, _, _ = fusion(xy, code, logit)
    jump = torch.tensor([0.1 / SCALE[0], 0.0], dtype=torch.float64)  # cube 0 seen 10 cm away
    xy, code, logit = estimates[10]
    after, _, _ = fusion(xy + torch.stack([jump, 0 * jump, 0 * jump]), code, logit)
    torch.testing.assert_close(after[0], before[0])  # one stray estimate: held out
    assert not torch.equal(after[1], before[1])  # the other cubes go on fusing
    moved = None
    for xy, code, logit in estimates[11:13]:  # the third in a row: it moved
        moved, _, _ = fusion(xy + torch.stack([jump, 0 * jump, 0 * jump]), code, logit)
    torch.testing.assert_close(moved[0], estimates[12][0][0] + jump, rtol=0, atol=1e-15)  # afresh
    still = ((moved[1:] - xy_true[1:]) * torch.tensor(SCALE)).norm(dim=-1)
    assert still.max() < 0.002  # the still cubes kept their fusion


@pytest.mark.parametrize("gate", [0.0, -0.01, math.inf, math.nan])
def test_a_fusion_gate_out_of_range_is_refused(gate):
    with pytest.raises(ValueError, match="fusion gate must be a positive distance"):
        FusionConfig(gate_m=gate).check()


def grasp_module():
    """An untrained stereo grasp head with keypoints, 32x32 input, in the test scene."""
    torch.manual_seed(0)
    return tiny_module(model={"refine": False})


def grasp_controller():
    return LearnedController(grasp_module(), DATASET)


def test_the_fused_controller_follows_the_exact_clf_of_its_cubes_and_forgets_them_each_episode():
    plain = grasp_controller()
    fused = plain.fused(FusionConfig())
    assert fused.name == "learned-grasp-stereo-fused" and plain.fusion is None
    config = EpisodeConfig(time_limit=0.2)
    runs = {}
    for name, controller in (("plain", plain), ("fused", fused), ("fused again", fused)):
        with Scene(DATASET.sim) as scene:
            runs[name] = run_episode(scene, above_cube(), controller, config, DATASET)
    # One step fused is this step's estimate: the same V at the start of every episode (reset).
    assert runs["plain"].V_pred[0] == pytest.approx(runs["fused"].V_pred[0], rel=1e-12)
    assert runs["fused again"].V_pred == runs["fused"].V_pred
    assert runs["fused"].V_pred[1:] != runs["plain"].V_pred[1:]  # later steps pool the estimates
    # What it follows is the exact cLf of the fused cubes it reports.
    with Scene(DATASET.sim) as scene:
        scenario = above_cube()
        scene.set_cubes(scenario.cubes, scenario.present)
        scene.set_joints(scenario.start, DATASET.sampling.half_opening)
        images = {v: scene.render(v)[0] for v in fused.views}
    fused.reset()
    obs = Observation(scenario.start, images, scenario.cubes, scenario.present)
    for _ in range(3):
        V, dV = fused(obs)
    r = cube_clf(scenario.start, fused.prediction.cubes, fused.prediction.present, **DATASET.clf_scales)
    assert V == pytest.approx(float(r.V), rel=1e-12)
    np.testing.assert_allclose(dV, r.dV.numpy(), rtol=1e-12, atol=1e-15)


def test_fusion_needs_a_head_with_cube_estimates():
    module = tiny_module(model={"head": "thesis", "pool": "avg", "refine": False})
    with pytest.raises(ValueError, match="fusion needs a grasp head"):
        LearnedController(module, DATASET).fused(FusionConfig())


def test_a_bad_fusion_gate_on_the_command_line_is_one_line_and_writes_nothing(tiny_checkpoint, tmp_path):
    out = tmp_path / "eval"
    result = run(
        "evaluate", "--controller", "learned", "--checkpoint", tiny_checkpoint.last_checkpoint,
        "--fusion", "mean", "--fusion-gate", "-0.01", "--out", str(out), "--no-mlflow",
    )  # fmt: skip
    assert one_error_line(result) and "fusion gate must be a positive distance" in result.stderr
    assert not out.exists()


class EstimatingOracle(OracleController):
    """Follows the exact cLf of the cubes it 'estimates': the true ones moved by ``offset`` (m),
    and turned by ``turn_deg`` about the vertical, with the presence ``present`` (default the true
    one); ``gain`` scales the gradient it returns (0: the arm stands still). Carries the estimate as
    a learned model's ``prediction``."""

    def __init__(self, offset=(0.0, 0.0, 0.0), present=None, gain=1.0, turn_deg=0.0):
        super().__init__(**DATASET.clf_scales)
        self.offset, self.present, self.gain = np.asarray(offset), present, gain
        self.turn = math.radians(turn_deg)
        self.prediction = None

    def __call__(self, obs):
        cubes = obs.cubes.copy()
        cubes[:, :3] += self.offset
        s, c = math.sin(self.turn / 2), math.cos(self.turn / 2)  # (0, 0, s, c) times each xyzw
        x, y, z, w = cubes[:, 3:].T.copy()
        cubes[:, 3:] = np.stack([c * x - s * y, c * y + s * x, c * z + s * w, c * w - s * z], -1)
        present = obs.present if self.present is None else np.asarray(self.present)
        if self.present is not None:
            cubes[~obs.present] = obs.cubes[obs.present][0] + [0.12, 0.0, 0, 0, 0, 0, 0]  # a phantom
        V, dV = super().__call__(Observation(obs.theta, obs.images, cubes, present))
        self.prediction = Prediction(V, dV, cubes, present)
        return V, self.gain * dV


def test_why_an_episode_failed_equals_what_its_logged_states_say():
    config = EpisodeConfig(time_limit=3.0)
    knocked = above_cube()
    knocked.cubes[0, 3:] = [math.sin(math.pi / 8), 0, 0, math.cos(math.pi / 8)]  # tilted 45 degrees
    cases = [
        ("reached", above_cube(), EstimatingOracle()),
        ("estimate", above_cube(), EstimatingOracle(offset=(0.0, 0.03, 0.0))),  # settles 3 cm off
        ("stopped_short", above_cube(), EstimatingOracle(gain=0.0)),  # a right estimate, no motion
        ("wrong_cube", above_cube(), EstimatingOracle(present=[False, True, False])),
        ("approach", knocked, EstimatingOracle()),
        ("estimate", above_cube(), EstimatingOracle(turn_deg=20.0)),  # on the cube, turned 20 degrees
    ]
    rows = []
    for expected, scenario, controller in cases:
        with Scene(DATASET.sim) as scene:
            r = run_episode(scene, scenario, controller, config, DATASET, record=True)
        rows.append(r.summary())
        assert r.failure == (None if expected == "reached" else expected), (expected, r.outcome)
        if expected in ("reached", "approach"):
            continue
        # Recomputed from the last logged state: the estimate's target cube against the true one.
        last = r.states[-1]
        theta, cubes, cubes_pred = (np.array(last[k]) for k in ("theta", "cubes", "cubes_pred"))
        present_pred = np.array(last["present_pred"])
        target = int(cube_clf(theta, cubes_pred, present_pred, **DATASET.clf_scales).target)
        error = (
            np.linalg.norm(cubes_pred[target, :3] - cubes[target, :3])
            if scenario.present[target]
            else math.inf
        )
        assert r.shadow_target_error_m[-1] == pytest.approx(error, abs=1e-12)
        off = expected == "wrong_cube" or (expected == "estimate" and not controller.turn)
        assert (error > config.reach_position) == off
    summary = summarise(rows, config)
    assert summary["failure_classes"] == {"approach": 1, "wrong_cube": 1, "estimate": 2, "stopped_short": 1}
    assert [u["failure"] for u in summary["unreached"]] == [
        "estimate",
        "stopped_short",
        "wrong_cube",
        "approach",
        "estimate",
    ]
    estimate, turned = summary["unreached"][0], summary["unreached"][-1]
    assert estimate["final_estimate_error_m"] == pytest.approx(0.03, abs=1e-3)
    # the turned estimate is on the cube and 20 degrees off it: the reach test's angle alone
    assert turned["final_estimate_error_m"] < 1e-6
    assert turned["final_estimate_error_deg"] == pytest.approx(20.0, abs=1e-6)
    assert summary["estimate_misses"] == {"position": 1, "angle": 1, "both": 0}


def test_the_oracles_failures_are_classed_without_an_estimate():
    config = EpisodeConfig(time_limit=0.2)
    with Scene(DATASET.sim) as scene:
        r = run_episode(scene, above_cube(height=0.3), oracle(), config, DATASET)
    assert r.outcome == "timeout" and r.failure == "stopped_short"


def test_bf16_autocast_keeps_the_clf_and_the_camera_geometry_in_float64(gen):

    module = grasp_module()
    cubes = random_cubes(gen, 4)
    present = torch.ones(4, 3, dtype=torch.bool)
    joints = torch.rand(4, 6, generator=gen, dtype=torch.float64)
    r = cube_clf(joints, cubes, present, **DATASET.clf_scales)
    batch = {
        "images": torch.randn(4, 2, 3, 32, 32, generator=gen),
        "joints": joints,
        "cubes": cubes,
        "present": present,
        "V": r.V.float(),
        "dV": r.dV.float(),
    }
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, pred = module(batch["images"], joints, cubes, present, mask=present)
        terms = module._terms(batch)
    assert out.dtype == torch.float64 and pred.rays.dtype == torch.float64
    assert pred.xy.dtype == torch.float32  # the position is not rounded to bf16
    assert torch.isfinite(terms["loss"]).all()
    # The autocast is real: the network's own layers ran in bf16.
    assert pred.logit.dtype == torch.bfloat16


def refined_fit(tiny_store, tmp_path, precision):
    """``clfnet fit`` of the refined grasp head, one epoch of two batches, at ``precision``."""
    cfg = tiny_train_config(
        tiny_store,
        tmp_path / "runs",
        trainer={"max_epochs": 1, "limit_train_batches": 2, "precision": precision},
        model={"init": "none", "head": "grasp", "pool": "spatial_softmax", "refine": True},
    )
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    return run("fit", "--config", str(tmp_path / "c.yaml"))


def test_bf16_is_refused_before_anything_is_written_on_a_cpu_without_it(tiny_store, tmp_path):
    if cpu_bf16() is not None:
        pytest.skip(f"this CPU has bf16 ({cpu_bf16()}): there is no refusal to test")
    result = refined_fit(tiny_store, tmp_path, "bf16-mixed")
    assert "no bf16 support" in one_error_line(result, "fit")
    assert not (tmp_path / "runs").exists()


def test_a_bf16_fit_of_the_refined_grasp_head_trains_where_the_cpu_has_bf16(tiny_store, tmp_path):
    if cpu_bf16() is None:
        pytest.skip("this CPU has no bf16 (neither AMX nor AVX512-BF16): bf16 training is refused here")
    result = refined_fit(tiny_store, tmp_path, "bf16-mixed")
    assert result.returncode == 0, result.stderr[-2000:]
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}")
    (run_,) = client.search_runs([client.get_experiment_by_name("test").experiment_id])
    assert run_.data.params["precision"] == "bf16-mixed"
    metrics = run_.data.metrics
    assert all(math.isfinite(metrics[k]) for k in ("train/loss", "val/loss", "val/refined_error_px"))
    assert metrics["val/keypoint_error_px"] > 0 and metrics["val/refined_error_px"] > 0


def test_the_refined_grasp_head_is_evaluated_with_and_without_fusion_on_the_same_scenes(tiny_store, tmp_path):
    """On every CPU (float32): ``--fusion none --fusion mean`` evaluates both and pairs them."""
    result = refined_fit(tiny_store, tmp_path, "32-true")
    assert result.returncode == 0, result.stderr[-2000:]
    (checkpoint,) = (tmp_path / "runs" / "checkpoints").glob("*/last.ckpt")
    out = tmp_path / "eval"
    result = run(
        "evaluate", "--controller", "learned", "--checkpoint", str(checkpoint), "--fusion", "none",
        "--fusion", "mean", "--episodes", "2", "--record", "0", "--set", "time_limit=0.3", "--out", str(out),
        "--no-mlflow", "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert len(folders) == 2 and "fused" in folders[0] + folders[1]
    summaries = [json.loads((out / f / "summary.json").read_text()) for f in folders]
    for summary in summaries:
        assert (
            sum(summary["failure_classes"].values())
            == len(summary["unreached"])
            == 2 - round(2 * summary["reach_rate"])
        )
    assert "paired, reached: learned-grasp-stereo only" in result.stdout
    assert "why not reached: approach / wrong cube / estimate / stopped short" in result.stdout
    assert "estimate misses, the bound broken: position / angle / both" in result.stdout


def test_a_precision_lightning_does_not_name_is_refused_before_anything_is_written(tiny_store, tmp_path):
    cfg = tiny_train_config(tiny_store, tmp_path / "runs", trainer={"precision": "fp8"})
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    result = run("fit", "--config", str(tmp_path / "c.yaml"))
    assert (
        one_error_line(result)
        and "trainer.precision must be auto or one of 32-true, bf16-mixed" in result.stderr
    )
    assert not (tmp_path / "runs").exists()


def test_bf16_where_the_cpu_has_none_is_refused_and_auto_keeps_float32(monkeypatch, capsys):
    import clfnet.lit.config

    monkeypatch.setattr(clfnet.lit.config, "cpu_bf16", lambda: None)
    with pytest.raises(ValueError, match="this CPU has no bf16 support"):
        TrainerConfig(precision="bf16-mixed").resolved_precision(gpu=False)
    assert TrainerConfig(precision=None).resolved_precision(gpu=False) == "32-true"
    # auto keeps float32 there, and says so once
    assert TrainerConfig(precision="auto").resolved_precision(gpu=False, say=True) == "32-true"
    assert (
        capsys.readouterr().err
        == "trainer.precision auto: this CPU has no bf16 support, training in 32-true\n"
    )
    assert TrainerConfig(precision="auto").resolved_precision(gpu=False) == "32-true"
    assert capsys.readouterr().err == ""
    assert TrainerConfig(precision="bf16-mixed").resolved_precision(gpu=True) == "bf16-mixed"


def square_patch(centre, size=24, side=8.0, colour=(1.0, -0.5, -0.5), gen=None):
    """A ``side``-pixel square at the sub-pixel ``centre`` (x, y; pixels from the patch's
    centre) on a noisy grey patch, each pixel the square's exact area within it: (3, size, size)."""
    c = (torch.arange(size, dtype=torch.float64) - (size - 1) / 2)[None]  # pixel centres

    def cover(mid):  # overlap of [p - 0.5, p + 0.5] and [mid - side / 2, mid + side / 2]
        lo, hi = torch.maximum(c - 0.5, mid - side / 2), torch.minimum(c + 0.5, mid + side / 2)
        return (hi - lo).clamp(min=0)

    area = cover(centre[:, 1:2])[:, :, None] * cover(centre[:, 0:1])[:, None, :]  # (B, y, x)
    colour = torch.tensor(colour, dtype=torch.float64)[None, :, None, None]
    patch = area[:, None] * colour + 0.05 * torch.randn(
        len(centre), 3, size, size, generator=gen, dtype=torch.float64
    )
    return patch.float()


def refined_regressor():
    return grasp_regressor(pool="spatial_softmax", sim=DATASET.sim, refine=True)


def test_the_refined_keypoint_moves_with_a_sub_pixel_shift_of_the_image(gen):
    model = refined_regressor()
    opt = torch.optim.Adam(model.locator.parameters(), lr=1e-2)
    half = GLIMPSE_PIXELS / 2

    def locate(patches):  # the red cube's patch in one view -> its centre, pixels from the patch centre
        return model.locate(patches[:, None, None].expand(-1, 1, 3, -1, -1, -1))[:, 0, 0] * half

    for _ in range(120):  # the locator alone learns where a square is in its patch
        centre = (torch.rand(16, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 3
        loss = ((locate(square_patch(centre, gen=gen)) - centre.float()) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        base = torch.tensor([[0.3, -0.8]] * 16, dtype=torch.float64)
        for shift in ((0.5, 0.0), (0.0, 0.5), (0.25, -0.25)):
            moved = locate(square_patch(base + torch.tensor(shift), gen=gen)) - locate(
                square_patch(base, gen=gen)
            )
            np.testing.assert_allclose(moved.mean(0).numpy(), shift, atol=0.1)


def test_refined_points_place_the_position_and_start_where_the_keypoints_are(gen):
    model = refined_regressor().eval()
    pred = model(torch.randn(2, 2, 3, 64, 64, generator=gen), torch.randn(2, 72, generator=gen))
    torch.testing.assert_close(pred.refined, pred.keypoints.detach())  # the locator starts at no move
    torch.testing.assert_close(pred.refined_rays, model.table_points(pred.refined))
    # The MLP's position outputs start as a zero correction: the position is the refined rays' mean.
    torch.testing.assert_close(pred.xy.double(), pred.refined_rays.mean(1), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="model.refine moves keypoints"):
        grasp_regressor(pool="avg", refine=True)


def test_paired_counts_and_the_exact_mcnemar_test():
    a = [{"index": i, "reached": i < 12, "grasped": True} for i in range(20)]  # 0-11
    b = [{"index": i, "reached": 8 <= i < 13, "grasped": True} for i in range(20)]  # 8-12
    c = paired(a, b, "reached")
    assert (c["both"], c["only_a"], c["only_b"], c["neither"]) == (4, 8, 1, 7)
    assert c["p"] == pytest.approx(2 * (9 + 1) / 2**9)  # P(8 or more of 9 fair coins) both ways
    assert paired(a, b, "grasped") == {"both": 20, "only_a": 0, "only_b": 0, "neither": 0, "p": 1.0}
    with pytest.raises(ValueError, match="the same episodes"):
        paired(a, b[:-1], "reached")


def test_auto_precision_is_bf16_where_the_cpu_has_it(monkeypatch):
    import clfnet.lit.config

    monkeypatch.setattr(clfnet.lit.config, "cpu_bf16", lambda: "amx_bf16")
    assert TrainerConfig(precision="auto").resolved_precision(gpu=False) == "bf16-mixed"
    # and a run is what it trains: auto names the run that bf16-mixed names here, 32-true where no bf16
    from clfnet.lit.config import load_config

    def name(precision):
        return load_config(overrides={"trainer": {"precision": precision, "accelerator": "cpu"}}).run_name()

    assert name("auto") == name("bf16-mixed") != name("32-true")
    monkeypatch.setattr(clfnet.lit.config, "cpu_bf16", lambda: None)
    assert name("auto") == name("32-true")
