"""``clfnet compare`` (issue 24): two variants trained alike, driven in the same scenes, paired.

The statistics on constructed outcomes are in tests/test_compare_stats.py; here the protocol:
the pairing, an interrupted compare resumed, the reuse of a finished run, the MLflow parent with
its children and paired table, and bad input refused before anything trains."""

import dataclasses
import json
import re
import signal
import time

import pandas as pd
import pytest
import yaml
from cli import clfnet, start
from helpers import tiny_train_config
from mlflow import MlflowClient

from clfnet.compare import PAIRED_TABLE, check_pairing, min_pairs, plan


def grasp_config(tmp_path, tiny_store, name="grasp.yaml", **sections):
    """A tiny grasp-head config, one epoch, written to ``name``; ``sections`` override it."""
    sections = {
        "model": {"init": "none", "head": "grasp", "pool": "spatial_softmax"},
        "trainer": {"max_epochs": 1},
    } | sections
    cfg = tiny_train_config(tiny_store, tmp_path / "runs", **sections)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.slow
def test_compare_pairs_the_modes_resumes_after_an_interruption_and_reuses_finished_runs(tiny_store, tmp_path):
    config = grasp_config(tmp_path, tiny_store)
    out = tmp_path / "compare"
    command = ["compare", "--config", config, "--seeds", "1", "--episodes", "6", "--out", out]
    command += ["--episode-set", "time_limit=0.2"]
    # The stereo run of seed 0, trained by `clfnet fit` first (as `make learn-cpu` does), is compare's own.
    fitted = clfnet("fit", "--config", config, timeout=600)
    assert fitted.returncode == 0, fitted.stderr
    fit_run = re.search(r"MLflow run id (\w+)", fitted.stdout + fitted.stderr).group(1)

    # Interrupted between the two trainings: while the stereo model drives its scenes.
    first = start(*command)  # forked (tests/cli.py)
    log = out / "grasp-stereo-seed0" / "episodes.jsonl"
    deadline = time.time() + 300
    while not (log.is_file() and len(log.read_text().splitlines()) >= 2) and first.poll() is None:
        assert time.time() < deadline, "no episode in 5 minutes"
        time.sleep(0.1)
    first.send_signal(signal.SIGINT)
    _, stderr = first.communicate(timeout=120)
    assert first.returncode != 0, "the compare ended before the interruption"
    assert re.search(r"compare: 1 training\(s\) and 12 episode\(s\) to run, about \d+ min at most", stderr)
    assert not (out / "grasp-mono-seed0").exists()  # stopped before the mono model trained

    result = clfnet(*command, timeout=900)
    assert result.returncode == 0, result.stderr
    assert "compare: 1 training(s) and" in result.stderr  # the mono training is left, and some episodes
    rows = json.loads((out / "rows.json").read_text())
    assert [r["variant"] for r in rows] == ["grasp-stereo", "grasp-mono"]
    assert rows[0]["run_id"] == fit_run  # reused, not trained again
    episodes = [json.loads(line) for line in log.read_text().splitlines()[1:]]
    assert sorted(e["index"] for e in episodes) == list(range(6))  # resumed: no episode driven twice

    # The pairing: both evaluations drove the same scene list, held-out scenes of seed 0.
    headers = [
        json.loads((out / f"{v}-seed0/episodes.jsonl").read_text().splitlines()[0])
        for v in ("grasp-stereo", "grasp-mono")
    ]
    assert [(h["seed"], h["scenes"]) for h in headers] == [(0, "heldout")] * 2
    assert headers[0]["dataset_config_hash"] == headers[1]["dataset_config_hash"]
    paired = pd.read_csv(out / "paired.csv")
    assert len(paired) == 2 * 6 and set(paired.scene_seed) == {0}
    stereo, mono = (paired[paired.variant == v].scene.tolist() for v in ("grasp-stereo", "grasp-mono"))
    assert stereo == mono == list(range(6))
    assert {"seen_left", "seen_right", "distance_m", "views", "reached"} <= set(paired.columns)

    report = (out / "report.md").read_text()
    for metric in (
        "| val/mse_dV |",
        "| reach_rate |",
        "| train_s |",
        "| inference_hz |",
        "| unreached_estimate |",
    ):
        assert metric in report
    assert all(r["val/mse_dV"] is not None and r["inference_hz"] > 0 for r in rows)
    assert all(r["shadow_cosine_mean"] is not None for r in rows)  # the learned models' shadow diagnostics
    assert "## stereo minus mono, scene by scene" in report and "| reached |" in report
    assert "## Where a second view should help" in report and "| views | both views clear |" in report
    answer = result.stdout.strip().splitlines()[-1]
    assert answer.startswith("stereo against mono: no") or " reach against mono by " in answer
    assert (out / "compare.png").stat().st_size > 0

    client = MlflowClient(f"sqlite:///{tmp_path}/runs/mlflow.db")
    parents = client.search_runs(
        [e.experiment_id for e in client.search_experiments()], "tags.mlflow.runName LIKE 'compare-%'"
    )
    (parent,) = parents
    children = [r["run_id"] for r in rows] + [r["evaluation_run_id"] for r in rows]
    assert all(client.get_run(c).data.tags["mlflow.parentRunId"] == parent.info.run_id for c in children)
    assert len(set(children)) == 4  # two trainings, two evaluations
    table = client.load_table(parent.info.experiment_id, PAIRED_TABLE, run_ids=[parent.info.run_id])
    assert len(table) == 12 and set(table.variant) == {"grasp-stereo", "grasp-mono"}
    assert (
        "grasp-stereo/val_mse_dV" in parent.data.metrics
        and "paired/reached_difference" in parent.data.metrics
        and parent.data.tags["clfnet.answer"] == answer
    )
    for r in rows:  # the two modes differ in data.mode alone
        assert len(client.get_metric_history(r["run_id"], "val/mse_dV")) == 1
    stereo, mono = (client.get_run(r["run_id"]).data.params for r in rows)
    assert {k for k in stereo.keys() | mono.keys() if stereo.get(k) != mono.get(k)} == {"data.mode", "mode"}

    again = clfnet(*command, timeout=600)  # everything done: reported, nothing trained or driven
    assert again.returncode == 0, again.stderr
    assert "every training and episode is done" in again.stderr
    rerun = json.loads((out / "rows.json").read_text())
    assert [(r["run_id"], r["reach_rate"]) for r in rerun] == [(r["run_id"], r["reach_rate"]) for r in rows]
    assert all(len(client.get_metric_history(r["run_id"], "val/mse_dV")) == 1 for r in rows)


def test_bad_compares_fail_in_one_line_before_anything_trains(tiny_store, tmp_path):
    from clfnet.data.generate import generate
    from clfnet.data.store import config_of, open_store
    from clfnet.sim.scene import CameraConfig

    a = grasp_config(tmp_path, tiny_store, "a.yaml")
    b = grasp_config(tmp_path, tiny_store, "b.yaml", optim={"lr": 1e-4}, loss={"alpha": 2.0})
    other = tmp_path / "other.zarr"  # another camera: other scenes
    dataset = config_of(open_store(tiny_store))
    sim = dataclasses.replace(dataset.sim, camera=CameraConfig(width=64, height=48, baseline=0.2))
    generate(
        other, dataclasses.replace(dataset, samples=2, block_size=2, sim=sim), workers=1, show_progress=False
    )
    c = grasp_config(tmp_path, other, "c.yaml")
    cases = [
        (["--config", a, "--config", b], "differ in loss.alpha (1.0 against 2.0), optim.lr"),
        (["--config", a, "--config", b, "--vary", "optim"], "more than --vary optim: also in loss.alpha"),
        (["--config", a, "--config", a], "train the same model"),
        (["--config", a, "--config", c, "--vary", "data.path"], "trained for different scenes"),
        (["--config", a, "--config", b, "--config", a], "got 3"),
        (["--config", a, "--seeds", "0"], "must be at least 1"),
        (
            ["--config", a, "--seeds", "3", "--episodes", "1"],
            f"fewer than {min_pairs()} (even if all went one way)",
        ),
        (["--config", a, "--vary", "model"], "--vary is for two --config files"),
    ]
    for args, message in cases:
        result = clfnet("compare", *args, "--out", tmp_path / "out", timeout=120)
        (line,) = result.stderr.strip().splitlines()
        assert result.returncode == 2 and line.startswith("clfnet compare: error:") and message in line, args
        assert not (tmp_path / "runs").exists() and not (tmp_path / "out").exists(), args  # nothing trained
    assert min_pairs() == 6  # 2 x 0.5^6 = 0.031 < 0.05 <= 2 x 0.5^5


def test_two_configs_are_the_variants_named_by_their_files(tiny_store, tmp_path):
    a = grasp_config(tmp_path, tiny_store, "bf16.yaml", trainer={"max_epochs": 1, "precision": "bf16-mixed"})
    b = grasp_config(tmp_path, tiny_store, "f32.yaml", trainer={"max_epochs": 1, "precision": "32-true"})
    variants, axis = plan([str(a), str(b)], ["trainer.precision"], {})
    assert [v.name for v in variants] == ["bf16", "f32"] and axis == ["trainer.precision"]
    assert all(v.overrides == {} for v in variants)
    variants, axis = plan([str(a)], None, {})  # one config: its two modes
    assert [(v.name, v.label, v.overrides) for v in variants] == [
        ("grasp-stereo", "stereo", {"data": {"mode": "stereo"}}),
        ("grasp-mono", "mono", {"data": {"mode": "mono"}}),
    ] and axis == ["data.mode"]


def test_evaluations_of_other_scenes_are_not_paired():
    rows = [{"scene_seed": 0, "scenes": "heldout"}, {"scene_seed": 1, "scenes": "heldout"}]
    episodes = {("a", 0): [{"index": 0}], ("b", 0): [{"index": 0}]}
    with pytest.raises(ValueError, match="different scene sets"):
        check_pairing(rows, episodes)
    rows[1]["scene_seed"] = 0
    check_pairing(rows, episodes)
    episodes["b", 0] = [{"index": 1}]
    with pytest.raises(ValueError, match="different episodes"):
        check_pairing(rows, episodes)


def test_compare_reports_mean_and_spread_over_seeds(tmp_path):
    from clfnet.compare import write_report
    from clfnet.tracking import Tracking

    tracking = Tracking(f"sqlite:///{tmp_path}/mlflow.db")
    rows = []
    for seed, (mse, reach) in enumerate([(1.0, 0.25), (3.0, 0.75)]):
        run = tracking.start("test-compare", f"seed{seed}")
        row = {
            "variant": "grasp-stereo",
            "label": "stereo",
            "scene_seed": 0,
            "scenes": "heldout",
            "head": "grasp",
            "mode": "stereo",
            "seed": seed,
            "run_id": run,
            "train_s": 10.0 + seed,
            "inference_hz": 50.0,
            "loop_hz": 20.0,
            "reach_rate": reach,
            # why the unreached episodes failed, counted (clfnet.control.episode.failure_class)
            **{f"unreached_{c}": 0 for c in ("approach", "wrong_cube", "stopped_short")},
            "unreached_estimate": 2 + 2 * seed,
        }
        rows.append(
            {
                **{
                    k: None
                    for k in (
                        "val/mse_V",
                        "val/cosine",
                        "val/descent_fraction",
                        "val/position_error_m",
                        "grasp_rate",
                        "V_decrease_fraction",
                        "shadow_cosine_mean",
                        "shadow_target_error_median_m",
                    )
                },
                **row,
                "val/mse_dV": mse,
            }
        )
    (tmp_path / "report").mkdir()
    episodes = {("grasp-stereo", seed): [] for seed in (0, 1)}
    out = tmp_path / "report"
    result = write_report(rows, episodes, None, out, tracking, "test-compare", ["a.yaml"], ["data.mode"], 5)
    lines = result["report"].splitlines()
    assert "| val/mse_dV | 2 ± 1.4 |" in lines  # mean 2, sample standard deviation sqrt(2)
    assert "| reach_rate | 0.5 ± 0.35 |" in lines and "| val/cosine | - |" in lines
    assert "| unreached_estimate | 3 ± 1.4 |" in lines
    metrics = tracking.client.get_run(result["mlflow_parent_run_id"]).data.metrics
    assert metrics["grasp-stereo/val_mse_dV"] == 2.0 and metrics["grasp-stereo/reach_rate"] == 0.5
    assert result["paired"] == {} and result["answer"] is None  # one variant: nothing to pair
