import json
import os
import re
import shutil
import subprocess
import sys
import time

import lightning.pytorch as pl
import numpy as np
import pandas as pd
import pytest
import torch
import zarr
from cli import clfnet
from helpers import data_config, thesis_regressor, tiny_train_config

from clfnet.data.augment import AugmentConfig, affine_grid, photometric, prepare_images
from clfnet.data.datamodule import ClfDataModule
from clfnet.lit.averaging import ema_weight
from clfnet.lit.checkpoints import load_module
from clfnet.lit.config import load_config
from clfnet.lit.loss import clf_loss
from clfnet.lit.run import fit


def test_loss_terms_against_a_hand_computed_example():
    # Two samples. Output rows: row 0 at theta, rows 1..6 at theta + dtheta e_i (only V-hat used).
    out = torch.zeros(2, 7, 7)
    out[0, 0, 0], out[0, 0, 1:] = 1.0, torch.tensor([1.0, 0, 0, 0, 0, 0])
    out[0, 1:, 0] = 1.0 + 0.1 * torch.tensor(
        [1.0, 0, 0, 0, 0, 2]
    )  # finite differences 1, 0, ..., 2 (dtheta 0.1)
    out[1, 0, 0], out[1, 0, 1:] = 3.0, torch.tensor([0.0, 0, 0, 0, 0, -1])
    out[1, 1:, 0] = 3.0
    V = torch.tensor([2.0, 3.0])
    dV = torch.tensor([[1.0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 1.0]])
    t = clf_loss(out, V, dV, alpha=1.0, beta=6.0, gamma=0.5, dtheta=0.1)
    # Sample 0: (1-2)^2 = 1; gradient exact; Siamese: (1-1)^2 + (0-2)^2 over 6 = 4/6.
    # Sample 1: V exact; gradient (-1-1)^2 / 6 = 4/6; Siamese (-1-0)^2 / 6 = 1/6.
    torch.testing.assert_close(t["mse_V"], torch.tensor([1.0, 0.0]))
    torch.testing.assert_close(t["mse_dV"], torch.tensor([0.0, 4 / 6]))
    torch.testing.assert_close(t["l_c"], torch.tensor([4 / 6, 1 / 6]))
    torch.testing.assert_close(t["l_d"], torch.tensor([1.0, 6 * 4 / 6]))
    torch.testing.assert_close(t["loss"], torch.tensor([1.0 + 0.5 * 4 / 6, 4.0 + 0.5 / 6]))
    torch.testing.assert_close(t["cosine"], torch.tensor([1.0, -1.0]))
    torch.testing.assert_close(t["descent"], torch.tensor([1.0, 0.0]))
    # The batch loss is SPEC §7's L: alpha/m sum (dV)^2 + beta/(6m) sum sum + gamma l_c.
    L = 1.0 / 2 * (1 + 0) + 6.0 / 12 * (0 + 4) + 0.5 * (4 + 1) / 12
    torch.testing.assert_close(t["loss"].mean(), torch.tensor(L))


@pytest.mark.parametrize("mode,views,width", [("stereo", 2, 1096), ("mono", 1, 584)])
def test_backbone_runs_once_per_image_and_shapes(mode, views, width):
    model = thesis_regressor(mode)
    assert model.head[0].in_features == width and model.head[-1].out_features == 7
    calls = []
    model.encoder.backbone.register_forward_hook(lambda m, inp, out: calls.append(inp[0].shape[0]))
    images = torch.randn(3, views, 3, 64, 64)
    out = model(images, torch.randn(3, 7, 72))
    assert out.shape == (3, 7, 7)
    assert calls == [3 * views]  # one batched call over every view of every sample, not 7 per sample
    with pytest.raises(ValueError, match="view"):
        model(torch.randn(3, 3 - views, 3, 64, 64), torch.randn(3, 7, 72))


def test_image_features_are_shared_by_the_seven_rows():
    model = thesis_regressor("stereo").eval()
    images, rows = torch.randn(2, 2, 3, 64, 64), torch.randn(2, 7, 72)
    out = model(images, rows)
    with torch.no_grad():
        feats = model.features(images)
        for r in range(7):
            expected = model.head(torch.cat([feats, rows[:, r]], -1))
            torch.testing.assert_close(out[:, r], expected)


def test_augmentation_is_batched_and_shared_by_the_stereo_pair():
    gen = torch.Generator().manual_seed(0)
    img = (torch.rand(4, 1, 60, 80, 3, generator=gen) * 255).to(torch.uint8)
    pair = img.expand(4, 2, 60, 80, 3).contiguous()  # identical left and right
    cfg = AugmentConfig(size=32)
    shared = prepare_images(pair, cfg, train=True, generator=torch.Generator().manual_seed(1))
    assert shared.shape == (4, 2, 3, 32, 32)
    torch.testing.assert_close(shared[:, 0], shared[:, 1])  # one draw per pair
    indep = prepare_images(
        pair,
        AugmentConfig(size=32, share_geometry=False, share_photometric=False),
        True,
        torch.Generator().manual_seed(1),
    )
    assert not torch.allclose(indep[:, 0], indep[:, 1])
    assert not torch.allclose(shared[0, 0], shared[1, 0])  # each sample draws its own parameters
    val1, val2 = prepare_images(pair, cfg, train=False), prepare_images(pair, cfg, train=False)
    torch.testing.assert_close(val1, val2)  # validation is deterministic
    black = -torch.tensor([0.485, 0.456, 0.406]) / torch.tensor([0.229, 0.224, 0.225])
    torch.testing.assert_close(val1[0, 0, :, 0, 16], black)  # the padded top row
    assert not torch.allclose(val1[0, 0, :, 16, 16], black)


def test_the_augmentation_s_sampling_grid_is_torch_s_affine_grid():
    theta = torch.randn(5, 2, 3, generator=torch.Generator().manual_seed(0))
    expected = torch.nn.functional.affine_grid(theta, (5, 3, 7, 7), align_corners=False)
    torch.testing.assert_close(affine_grid(theta, 7), expected)


def test_the_colour_jitter_is_its_four_clamped_steps_pixel_by_pixel():
    rgb_to_yiq = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])

    def reference(image, brightness, contrast, saturation, turn):
        """One image ``(3, H, W)``, pixel by pixel, as SPEC §8's four steps read."""
        luma = rgb_to_yiq[0]
        x = np.clip(image * brightness, 0, 1)
        mean_grey = np.mean([luma @ x[:, i, j] for i in range(x.shape[1]) for j in range(x.shape[2])])
        x = np.clip(mean_grey + contrast * (x - mean_grey), 0, 1)
        out = np.empty_like(x)
        c, s = np.cos(2 * np.pi * turn), np.sin(2 * np.pi * turn)
        for i in range(x.shape[1]):
            for j in range(x.shape[2]):
                grey = luma @ x[:, i, j]
                pixel = np.clip(grey + saturation * (x[:, i, j] - grey), 0, 1)
                y, a, b = rgb_to_yiq @ pixel
                out[:, i, j] = np.linalg.solve(rgb_to_yiq, [y, c * a - s * b, s * a + c * b])
        return np.clip(out, 0, 1)

    images = torch.rand(3, 3, 5, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    factors = [
        torch.tensor(f, dtype=torch.float64) for f in ([1.6, 0.9, 1.0], [1.1, 0.5, 1.0], [0.9, 1.4, 0.0])
    ]
    turns = torch.tensor([0.08, -0.3, 0.25], dtype=torch.float64)
    before = images.clone()
    jittered = photometric(images, *factors, turns)
    torch.testing.assert_close(images, before)  # the input is not written
    for k in range(3):
        expected = reference(images[k].numpy(), *(float(f[k]) for f in factors), float(turns[k]))
        np.testing.assert_allclose(jittered[k].numpy(), expected, atol=1e-12)
    grey = jittered[2]  # saturation 0: every channel is the pixel's grey
    torch.testing.assert_close(grey[0], grey[1])
    torch.testing.assert_close(grey[1], grey[2])
    whole_turn = photometric(images, *(torch.ones(3, dtype=torch.float64) for _ in range(3)), torch.ones(3))
    torch.testing.assert_close(whole_turn, images)


def test_batches_trace_back_to_their_samples(tiny_store):
    dm = ClfDataModule(data_config(tiny_store))
    dm.setup()
    assert list(dm.train_indices) == list(range(7)) and list(dm.val_indices) == list(range(7, 12))
    batch = next(iter(dm.val_dataloader()))
    group = zarr.open_group(tiny_store, mode="r")
    idx = batch["index"].numpy()
    np.testing.assert_allclose(batch["V"].numpy(), group["clf"][:][idx], rtol=1e-6)
    np.testing.assert_array_equal(batch["images"][:, 1].numpy(), group["right"][:][idx])
    np.testing.assert_array_equal(batch["target"].numpy(), group["target"][:][idx])
    for key in ("margin", "visibility", "joints", "dV"):
        assert key in batch
    mono = ClfDataModule(data_config(tiny_store, mode="mono"))
    mono.setup()
    assert next(iter(mono.train_dataloader()))["images"].shape[1] == 1


def mlflow_client(root):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")


def per_sample_table(client, run_id, epoch):
    import mlflow

    path = mlflow.artifacts.download_artifacts(
        run_id=run_id, artifact_path=f"per_sample/epoch_{epoch:03d}.parquet", tracking_uri=client.tracking_uri
    )
    return pd.read_parquet(path)


@pytest.mark.slow
def test_fit_tracks_metrics_params_per_sample_tables_and_resumes(tiny_store, tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    cfg = load_config(overrides=tiny_train_config(tiny_store, tmp_path, trainer={"max_epochs": 1}))
    first = fit(cfg)
    client = mlflow_client(tmp_path)
    run = client.get_run(first.run_id)
    for key in (
        "train/loss",
        "train/l_c",
        "val/loss",
        "val/l_d",
        "val/l_d_V",
        "val/l_d_grad",
        "val/mse_V",
        "val/mse_dV",
        "val/cosine",
        "val/descent_fraction",
        "val/loss_p95",
        "val/loss_max",
    ):
        assert key in run.data.metrics, key
    params = run.data.params
    assert params["dataset.config_hash"] == zarr.open_group(tiny_store, mode="r").attrs["config_hash"]
    assert params["backbone_init"] == "random" and params["device"] == "cpu"
    assert params["loss.beta"] == "6.0" and params["dataset.val_samples"] == "5"
    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?", params["git_commit"]), params["git_commit"]  # not "unknown"
    table = per_sample_table(client, first.run_id, 0)
    assert sorted(table["index"]) == list(range(7, 12))
    for col in (
        "loss",
        "l_d",
        "l_c",
        "V_true",
        "V_pred",
        "grad_error",
        "cosine",
        "target",
        "margin",
        "vis_red_left",
        "target_visibility",
        "distance",
    ):
        assert col in table, col
    group = zarr.open_group(tiny_store, mode="r")
    np.testing.assert_allclose(table.sort_values("index")["V_true"], group["clf"][7:12], rtol=1e-6)
    worst = json.loads(
        open(client.download_artifacts(first.run_id, "per_sample/worst_epoch_000.json")).read()
    )
    assert worst["worst"][0]["loss"] == pytest.approx(table["loss"].max(), rel=1e-5)
    assert first.best_checkpoint and first.last_checkpoint
    artifacts = [a.path for a in client.list_artifacts(first.run_id)]
    assert "per_sample" in artifacts
    # Rerunning with a larger budget resumes the same run from last.ckpt.
    cfg2 = load_config(
        overrides=tiny_train_config(
            tiny_store, tmp_path, trainer={"max_epochs": 2}, run={"name": first.run_name}
        )
    )
    second = fit(cfg2)
    assert second.run_id == first.run_id
    history = client.get_metric_history(first.run_id, "val/mse_dV")
    assert len(history) == 2
    assert sorted(per_sample_table(client, first.run_id, 1)["index"]) == list(range(7, 12))
    module = load_module(second.last_checkpoint, mode="stereo")
    assert module.hparams.mode == "stereo"
    with pytest.raises(ValueError, match="stereo checkpoint; a mono model"):
        load_module(second.last_checkpoint, mode="mono")


@pytest.mark.slow
def test_ddp_two_processes_log_each_validation_sample_once(tiny_store, tmp_path):
    """A fresh run under DDP beside a finished one-process run of the same name: both ranks write
    the one new folder that rank 0 chose, and each validation sample is logged once."""
    import yaml

    cfg = tiny_train_config(tiny_store, tmp_path, trainer={"max_epochs": 1}, run={"name": "ddp"})
    path = tmp_path / "ddp.yaml"
    path.write_text(yaml.safe_dump(cfg))
    env = {**os.environ, "MLFLOW_TRACKING_URI": ""}
    assert clfnet("fit", "--config", path, env=env).returncode == 0  # forked: the run to start beside
    # A real process: Lightning starts the second rank by this process's command line.
    ddp = ["--set", "trainer.devices=2", "--set", "trainer.strategy=ddp", "--fresh"]
    result = subprocess.run(
        [sys.executable, "-m", "clfnet", "fit", "--config", str(path), *ddp],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    first, second = sorted((tmp_path / "checkpoints").iterdir())  # and no third
    assert second.name == f"{first.name}-r2" and (second / "last.ckpt").is_file()
    assert "finished" in json.loads((second / "run.json").read_text())
    run_id = next(line.split()[-1] for line in result.stdout.splitlines() if "MLflow run id" in line)
    assert json.loads((second / "run.json").read_text())["mlflow_run_id"] == run_id
    client = mlflow_client(tmp_path)
    assert client.get_run(run_id).data.params["world_size"] == "2"
    table = per_sample_table(client, run_id, 0)
    assert sorted(table["index"]) == list(range(7, 12))  # 5 samples over 2 ranks: one was repeated


def run_fit(cfg, tmp_path, env=None, timeout=120):
    import yaml

    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    env = {**os.environ, **(env or {})}
    start = time.time()
    result = clfnet("fit", "--config", path, env=env, timeout=timeout)  # forked (tests/cli.py)
    return result, time.time() - start


def test_the_cosine_schedule_falls_from_lr_to_zero_over_the_fits_steps(tiny_store, tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    overrides = tiny_train_config(tiny_store, tmp_path, optim={"lr": 1e-3, "schedule": "cosine"})
    cfg = load_config(overrides=overrides)
    plateau = load_config(overrides=tiny_train_config(tiny_store, tmp_path, optim={"lr": 1e-3}))
    assert cfg.run_name() != plateau.run_name()  # another schedule is another run
    result = fit(cfg)
    # 7 training samples in batches of 4: 2 steps an epoch, 4 in the fit; each epoch's first lr
    lrs = [m.value for m in mlflow_client(tmp_path).get_metric_history(result.run_id, "lr-Adam")]
    assert lrs == pytest.approx([1e-3, 0.5e-3], rel=1e-6)
    state = torch.load(result.last_checkpoint, weights_only=False)["lr_schedulers"][0]
    assert state["T_max"] == 4 and state["_last_lr"] == pytest.approx([0.0], abs=1e-12)


class _Weights(pl.Callback):
    """A parameter and a batch-norm buffer of the module after every optimizer step."""

    def __init__(self, names):
        self.names, self.steps = names, []

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        state = module.state_dict()
        self.steps.append({name: state[name].detach().clone() for name in self.names})


def test_the_weights_moving_average_is_what_the_checkpoint_holds(tiny_store, tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    cfg = load_config(overrides=tiny_train_config(tiny_store, tmp_path, trainer={"ema_decay": 0.6}))
    assert cfg.run_name() != load_config(overrides=tiny_train_config(tiny_store, tmp_path)).run_name()
    cfg.run.name = "ema"  # named, so that asking for a third epoch below continues it
    names = ["model.head.0.weight", "model.encoder.backbone.bn1.running_mean"]
    weights = _Weights(names)
    result = fit(cfg, extra_callbacks=[weights])
    assert len(weights.steps) == 4  # 7 training samples in batches of 4, two epochs
    # the plain mean of the first steps, then the EMA's 1 - decay = 0.4 once the window of 2.5 is full
    assert [ema_weight(0.6, n) for n in (1, 2, 3)] == pytest.approx([0.5, 0.4, 0.4])
    checkpoint = torch.load(result.last_checkpoint, weights_only=True)
    for name in names:
        expected = weights.steps[0][name]
        for n, step in enumerate(weights.steps[1:], start=1):
            expected = expected + (step[name] - expected) * ema_weight(0.6, n)
        assert torch.allclose(checkpoint["state_dict"][name], expected, atol=1e-6), name
        assert torch.equal(checkpoint["current_model_state"][name], weights.steps[-1][name])
        assert not torch.allclose(expected, weights.steps[-1][name], atol=1e-6)  # the average is not the last
    loaded = load_module(result.last_checkpoint)  # what clfnet evaluate and the export read
    assert torch.allclose(loaded.state_dict()[names[0]], checkpoint["state_dict"][names[0]])
    # A fit continued to a third epoch continues the average (from the trained weights) too
    more = tiny_train_config(
        tiny_store, tmp_path, trainer={"ema_decay": 0.6, "max_epochs": 3}, run={"name": "ema"}
    )
    weights.steps.clear()
    fit(load_config(overrides=more), extra_callbacks=[weights])
    continued = torch.load(result.last_checkpoint, weights_only=True)
    assert len(weights.steps) == 2, len(weights.steps)
    assert int(continued["averaging_state"]["n_averaged"]) == 6
    expected = checkpoint["state_dict"][names[0]]
    for step in weights.steps:
        expected = expected + (step[names[0]] - expected) * 0.4
    assert torch.allclose(continued["state_dict"][names[0]], expected, atol=1e-6)


def test_bad_training_inputs_fail_clearly(tiny_store, tmp_path):
    root = tmp_path / "runs"
    env = {"MLFLOW_TRACKING_URI": ""}
    cases = [
        (tiny_train_config(tmp_path / "missing.zarr", root), "does not exist"),
        (tiny_train_config(tiny_store, root, data={"val_fraction": 0.0}), "validation split is empty"),
        (tiny_train_config(tiny_store, root, data={"mode": "both"}), "mode must be"),
        (tiny_train_config(tiny_store, root, trainer={"max_epoch": 1}), "unknown key"),
        (tiny_train_config(tiny_store, root, optim={"schedule": "linear"}), "optim.schedule must be one of"),
        (
            tiny_train_config(tiny_store, root, trainer={"ema_decay": 1.0}),
            "trainer.ema_decay must be between",
        ),
    ]
    for cfg, message in cases:
        result, _ = run_fit(cfg, tmp_path, env)
        assert result.returncode == 2 and message in result.stderr, (message, result.stderr[-2000:])
        assert "Traceback" not in result.stderr
    assert not (root / "mlflow.db").exists()  # nothing reached the tracking store
    result, seconds = run_fit(
        tiny_train_config(tiny_store, root), tmp_path, {"MLFLOW_TRACKING_URI": "http://127.0.0.1:9"}
    )
    assert result.returncode == 2 and "does not answer" in result.stderr
    assert seconds < 60


def test_wrong_schema_and_nan_labels_fail_clearly(tiny_store, tmp_path):
    bad = tmp_path / "bad.zarr"
    shutil.copytree(tiny_store, bad)
    zarr.open_group(bad, mode="r+").attrs["schema_version"] = 0
    with pytest.raises(ValueError, match="schema version 0"):
        ClfDataModule(data_config(bad)).setup()
    nan = tmp_path / "nan.zarr"
    shutil.copytree(tiny_store, nan)
    group = zarr.open_group(nan, mode="r+")
    clf = group["clf"][:]
    clf[2] = np.nan
    group["clf"][:] = clf
    root = tmp_path / "runs"
    result, _ = run_fit(
        tiny_train_config(nan, root, trainer={"max_epochs": 1}), tmp_path, {"MLFLOW_TRACKING_URI": ""}
    )
    assert result.returncode == 2 and "non-finite loss for sample(s) [2]" in result.stderr
    runs = mlflow_client(root).search_runs(
        experiment_ids=[mlflow_client(root).get_experiment_by_name("test").experiment_id]
    )
    assert [r.info.status for r in runs] == ["FAILED"]


def test_resume_refuses_a_checkpoint_of_another_mode(tiny_store, tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    cfg = tiny_train_config(
        tiny_store, tmp_path, trainer={"max_epochs": 1, "limit_train_batches": 1}, run={"name": "fixed"}
    )
    fit(load_config(overrides=cfg))
    cfg["data"]["mode"] = "mono"
    with pytest.raises(ValueError, match="stereo checkpoint; a mono model"):
        fit(load_config(overrides=cfg))


def test_exact_labels_pay_the_siamese_term_that_info_reports(tiny_store):
    from clfnet.data.store import config_of
    from clfnet.data.summary import exact_siamese_term, summary
    from clfnet.lyapunov import cube_clf

    group = zarr.open_group(tiny_store, mode="r")
    joints, cubes, present = group["joints"][:], group["cubes"][:], group["present"][:]
    scales = config_of(group).clf_scales
    reported = exact_siamese_term(joints, cubes, present, 0.05, **scales)
    # The same number from the training loss, fed the exact V at theta and at theta + dtheta e_i.
    theta = torch.from_numpy(joints)
    args = (torch.from_numpy(cubes), torch.from_numpy(present))
    out = torch.zeros(len(theta), 7, 7, dtype=torch.float64)
    exact = cube_clf(theta, *args, **scales)
    out[:, 0, 0], out[:, 0, 1:] = exact.V, exact.dV
    for i in range(6):
        out[:, i + 1, 0] = cube_clf(theta + 0.05 * torch.eye(6, dtype=theta.dtype)[i], *args, **scales).V
    terms = clf_loss(out, exact.V, exact.dV, alpha=1, beta=6, gamma=0.5, dtheta=0.05)
    np.testing.assert_allclose(terms["l_c"].numpy(), reported, rtol=1e-10)
    assert (terms["l_d"] == 0).all() and (reported > 0).all()
    smaller = exact_siamese_term(joints, cubes, present, 0.005, **scales)
    assert np.median(smaller) < np.median(reported) / 10  # a truncation error, shrinking with dtheta
    assert "exact l_c" in summary(tiny_store)
