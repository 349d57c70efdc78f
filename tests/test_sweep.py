import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import optuna
import pytest
from cli import clfnet, start
from helpers import write_sweep
from mlflow import MlflowClient
from optuna.trial import TrialState

from clfnet.lit.config import load_config
from clfnet.sweep import load_sweep, sweep
from clfnet.sweep.closed_loop import METRICS
from clfnet.sweep.storage import fail_dead_trials, open_storage

pytestmark = pytest.mark.slow


def study_of(tmp_path, name="tiny"):
    return optuna.load_study(study_name=name, storage=open_storage(str(tmp_path / "runs/optuna/journal.log")))


def test_sweep_logs_parent_and_child_runs_reports_to_the_pruner_and_resumes(tiny_store, tmp_path):
    config = load_sweep(write_sweep(tmp_path, tiny_store))
    summary = sweep(config)
    study = study_of(tmp_path)
    trials = study.get_trials()
    assert [t.number for t in trials] == [0, 1, 2]
    assert {t.state for t in trials} <= {TrialState.COMPLETE, TrialState.PRUNED}
    assert trials[0].state == TrialState.COMPLETE  # the median pruner waits for one finished trial
    assert summary["trials"]["COMPLETE"] + summary["trials"]["PRUNED"] == 3
    # Trial 0 is the base config's own values, marked; the sampler draws the others.
    base = load_config(config.base_config)
    assert trials[0].params == {"loss.alpha": base.loss.alpha, "optim.lr": base.optim.lr}
    assert trials[0].user_attrs["baseline"]
    assert not any(t.user_attrs.get("baseline") for t in trials[1:])
    assert summary["baseline_trial"] == 0 and summary["baseline_value"] == trials[0].value
    for t in trials:
        assert set(t.params) == {"loss.alpha", "optim.lr"} and 0.5 <= t.params["loss.alpha"] <= 2.0
        # Every epoch reports to the pruner, in order; a pruned trial stops at the epoch it was pruned,
        # where its best value so far was worse than the median of the trials completed before it.
        steps = sorted(t.intermediate_values)
        assert steps == list(range(len(steps))) and len(steps) <= 2
        if t.state == TrialState.COMPLETE:
            assert len(steps) == 2
        else:
            earlier = [
                u.intermediate_values[steps[-1]] for u in trials[: t.number] if u.state == TrialState.COMPLETE
            ]
            assert min(t.intermediate_values.values()) > np.median(earlier)
    client = MlflowClient(f"sqlite:///{tmp_path}/runs/mlflow.db")
    parent = summary["mlflow_parent_run_id"]
    assert parent == study.user_attrs["mlflow_parent_run_id"]
    for t in trials:
        run = client.get_run(t.user_attrs["mlflow_run_id"])
        assert run.data.tags["mlflow.parentRunId"] == parent and run.data.tags["optuna.trial"] == str(
            t.number
        )
        assert run.data.tags["optuna.state"] == t.state.name
        assert run.info.status == ("FINISHED" if t.state == TrialState.COMPLETE else "KILLED")
        assert float(run.data.params["loss.alpha"]) == pytest.approx(t.params["loss.alpha"])
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    for t in complete:
        assert client.get_run(t.user_attrs["mlflow_run_id"]).data.metrics["objective"] == pytest.approx(
            t.value
        )
    assert summary["best_value"] == min(t.value for t in complete)
    names = {a.path for a in client.list_artifacts(parent)}
    assert {"best_params.json", "importance.md", "trials.csv", "history.png", "report.md"} <= names
    assert ("importance.png" in names) == bool(summary["importance"])
    assert client.search_registered_models() == []  # a trial is a candidate, not a registered model
    report = (Path(client.download_artifacts(parent, "report.md", str(tmp_path)))).read_text()
    assert f"Best: {summary['best_value']:.4g} (trial {summary['best_trial']}" in report
    assert f"Baseline, the base config's own values: {summary['baseline_value']:.4g} (trial 0)" in report
    # The same command again: the study is complete, nothing runs; a larger budget resumes it.
    assert sum(sweep(config)["trials"].values()) == 3
    more = load_sweep(write_sweep(tmp_path, tiny_store), {"trials": 4})
    assert sum(sweep(more)["trials"].values()) == 4 and len(study_of(tmp_path).trials) == 4
    assert [t.number for t in study_of(tmp_path).trials if t.user_attrs.get("baseline")] == [0]  # not again
    # How long the trials left take: from the finished trials' mean duration, the workers side by side.
    from clfnet.sweep.workers import sweep_estimate

    line = sweep_estimate(load_sweep(write_sweep(tmp_path, tiny_store), {"trials": 6}), study_of(tmp_path), 2)
    assert (
        line.startswith("sweep tiny: 2 of 6 trials to run, about ")
        and "mean of its 4 finished trials" in line
    )
    assert sweep_estimate(more, study_of(tmp_path), 1) == "sweep tiny: its 4 trials are done: reporting"

    # Every finished trial's model in the loop, the metrics ranked against it, in the report.
    from clfnet.control.episode import EpisodeConfig
    from clfnet.sweep import closed_loop

    looped = closed_loop(more, episodes=2, episode=EpisodeConfig(time_limit=0.2))
    finished = [t for t in study_of(tmp_path).trials if t.state == TrialState.COMPLETE]
    assert [r["metric"] for r in looped["closed_loop"]] == list(METRICS)
    assert {r["n"] for r in looped["closed_loop"]} == {len(finished), 0}  # the thesis head has no pose error
    names = {a.path for a in client.list_artifacts(parent)}
    assert {"closed_loop.csv", "closed_loop.json", "closed_loop.png"} <= names
    report = (Path(client.download_artifacts(parent, "report.md", str(tmp_path / "again")))).read_text()
    assert "## The closed loop" in report and "| val/mse_dV |" in report
    for t in finished:  # each trial's rates on its own run, from its evaluation on held-out seed 2
        summary = json.loads(
            (tmp_path / f"runs/sweeps/tiny/trial{t.number:04d}-heldout-seed2/summary.json").read_text()
        )
        assert summary["episodes"] == 2 and summary["seed"] == 2 and summary["scenes"] == "heldout"
        metrics = client.get_run(t.user_attrs["mlflow_run_id"]).data.metrics
        assert metrics["closed_loop/reach_rate"] == summary["reach_rate"]


def test_pruned_and_failing_trials_do_not_stop_the_study(tiny_store, tmp_path):
    # A threshold no trial can meet prunes every trial at its first epoch.
    pruned = sweep(load_sweep(write_sweep(tmp_path, tiny_store, pruner="threshold", pruner_upper=1e-9)))
    assert pruned["trials"]["PRUNED"] == 3 and "best_value" not in pruned
    study = study_of(tmp_path)
    client = MlflowClient(f"sqlite:///{tmp_path}/runs/mlflow.db")
    for t in study.trials:
        assert list(t.intermediate_values) == [0]
        assert client.get_run(t.user_attrs["mlflow_run_id"]).data.tags["optuna.state"] == "PRUNED"
    # A learning rate that blows the loss up: every trial fails, the study still runs all three.
    path = write_sweep(
        tmp_path,
        tiny_store,
        name="nan.yaml",
        study="nan",
        space={"optim.lr": {"low": 1e8, "high": 1e9}},
        baseline=False,
    )
    result = clfnet("sweep", "--config", path, timeout=300)
    assert result.returncode == 1 and "no trial completed" in result.stderr
    # Before it started, a new study said how long it would take, timed on its base config.
    (said,) = [line for line in result.stdout.splitlines() if line.startswith("sweep nan:")]
    assert (
        said.startswith("sweep nan: 3 of 3 trials to run, about ")
        and "an epoch" in said
        and "timed now" in said
    )
    failed = study_of(tmp_path, "nan").trials
    assert [t.state for t in failed] == [TrialState.FAIL] * 3
    assert {client.get_run(t.user_attrs["mlflow_run_id"]).info.status for t in failed} == {"FAILED"}


def test_two_workers_share_one_journal(tiny_store, tmp_path):
    summary = sweep(load_sweep(write_sweep(tmp_path, tiny_store), {"trials": 4, "pruner": "none"}), workers=2)
    trials = study_of(tmp_path).trials
    assert sorted(t.number for t in trials) == [0, 1, 2, 3] and summary["trials"]["COMPLETE"] == 4
    assert len({t.user_attrs["worker"] for t in trials}) == 2  # both processes took trials
    assert len({tuple(t.params.values()) for t in trials}) == 4  # each worker's sampler draws its own


def test_the_closed_loop_objective_drives_the_scenes_of_the_closed_loop_report(tiny_store, tmp_path):
    config = load_sweep(
        write_sweep(tmp_path, tiny_store, trials=1, max_epochs=1, objective="closed_loop_reach", episodes=1)
    )
    sweep(config)
    (trial,) = study_of(tmp_path).trials
    summary = json.loads((tmp_path / "runs/sweeps/tiny/trial0000-heldout-seed2/summary.json").read_text())
    assert trial.value == summary["reach_rate"] and (summary["seed"], summary["episodes"]) == (2, 1)
    assert Path(trial.user_attrs["checkpoint"]).is_file()


def test_the_rungs_prune_by_the_closed_loop_reach(tiny_store, tmp_path, monkeypatch):
    """Each trial is trained afresh and driven at the cheap rung, then at the sweep's own budget if
    successive halving keeps it. The fits and episodes are real; the tiny models reach nothing, so
    the rung's reach is set per trial (0.5, 0.9, 0.1) to give halving a ranking to act on."""
    import clfnet.sweep.objective as objective_module

    real = objective_module.drive_trial
    reaches = {0: 0.5, 1: 0.9, 2: 0.1}

    def drive(checkpoint, root, study, number, episodes, rung=None, **kwargs):
        summary = real(checkpoint, root, study, number, episodes, rung=rung, **kwargs)
        return {**summary, "reach_rate": reaches[number]} if rung is not None else summary

    monkeypatch.setattr(objective_module, "drive_trial", drive)
    rung = {"max_epochs": 1, "limit_train": 4, "episodes": 1}
    spec = {"objective": "closed_loop_reach", "episodes": 1, "max_epochs": 1, "pruner": "halving"}
    config = load_sweep(write_sweep(tmp_path, tiny_store, trials=3, rungs=[rung], reduction_factor=2, **spec))
    sweep(config)
    trials = study_of(tmp_path).trials
    # Halving with factor 2 promotes the best half of the trials at the rung so far: trial 0 alone,
    # trial 1 (0.9, the best of two), and not trial 2 (0.1).
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.COMPLETE, TrialState.PRUNED]
    assert [t.intermediate_values for t in trials] == [{1: 0.5}, {1: 0.9}, {1: 0.1}]
    sweeps = tmp_path / "runs/sweeps/tiny"
    for t in trials:
        assert (sweeps / f"trial{t.number:04d}-rung0-heldout-seed2/summary.json").is_file()
        top = sweeps / f"trial{t.number:04d}-heldout-seed2/summary.json"
        assert top.is_file() == (t.state == TrialState.COMPLETE)  # a pruned trial never climbs
        if top.is_file():
            assert t.value == json.loads(top.read_text())["reach_rate"]
    client = MlflowClient(f"sqlite:///{tmp_path}/runs/mlflow.db")
    rungs = client.search_runs(
        [client.get_experiment_by_name("tiny").experiment_id], "tags.`optuna.rung` = '0'"
    )
    assert sorted(r.data.tags["mlflow.parentRunId"] for r in rungs) == sorted(
        t.user_attrs["mlflow_run_id"] for t in trials
    )
    assert sorted(r.data.metrics["closed_loop/reach_rate"] for r in rungs) == [0.1, 0.5, 0.9]


def test_a_kill_of_the_sweep_stops_its_workers_too(tiny_store, tmp_path):
    path = write_sweep(tmp_path, tiny_store, trials=4, max_epochs=50, pruner="none")
    parent = start("sweep", "--config", path, "--workers", "2")  # forked (tests/cli.py)
    deadline, workers = time.time() + 180, set()
    while len(workers) < 2 and time.time() < deadline:
        time.sleep(0.5)
        if (tmp_path / "runs/optuna/journal.log").exists():
            trials = study_of(tmp_path).trials
            workers = {
                int(t.user_attrs["worker"].rpartition(":")[2]) for t in trials if "worker" in t.user_attrs
            }
    assert len(workers) == 2, parent.communicate()[1] if parent.poll() is not None else "no two workers"
    parent.send_signal(signal.SIGTERM)  # the parent alone, as `kill PID` does
    parent.communicate(timeout=60)

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True

    deadline = time.time() + 30
    while any(alive(pid) for pid in workers) and time.time() < deadline:
        time.sleep(0.2)
    assert not any(alive(pid) for pid in workers)  # no orphan goes on with the study


def test_a_dead_workers_trial_is_failed_and_retried(tmp_path):
    storage = open_storage(str(tmp_path / "journal.log"))
    study = optuna.create_study(study_name="x", storage=storage)
    trial = study.ask({"lr": optuna.distributions.FloatDistribution(1e-4, 1e-2, log=True)})
    trial.set_user_attr("worker", f"{__import__('socket').gethostname()}:999999999")  # no such process
    alive = study.ask()
    alive.set_user_attr("worker", f"{__import__('socket').gethostname()}:{__import__('os').getpid()}")
    assert fail_dead_trials(study, storage) == [trial.number]
    states = {t.number: t.state for t in study.get_trials()}
    assert states[trial.number] == TrialState.FAIL and states[alive.number] == TrialState.RUNNING
    waiting = study.get_trials(states=(TrialState.WAITING,))
    assert (
        len(waiting) == 1 and waiting[0].system_attrs["fixed_params"] == trial.params
    )  # enqueued for a retry
    assert fail_dead_trials(study, storage) == []  # once


def test_bad_sweep_files_are_one_line_exit_2_and_make_no_study(tmp_path, tiny_store):
    cases = [
        ({"objective": "val/loss"}, "never the weighted loss"),
        ({"space": {}}, "space is empty"),
        ({"space": {"loss.alpah": {"low": 0.5, "high": 2.0}}}, "unknown key(s): loss.alpah"),
        (
            {"space": {"loss.alpha": {"low": 2.0, "high": 0.5}}},
            "space.loss.alpha: low 2 is not below high 0.5",
        ),
        ({"space": {"loss.beta": {"low": 0, "high": 1}}}, "a log-uniform range needs low above 0"),
        ({"objective": "closed_loop_reach"}, "closed_loop_reach needs episodes: N"),
        ({"samplr": "tpe"}, "unknown key"),
        ({"base_config": str(tmp_path / "missing.yaml")}, "does not exist"),
        ({"pruner": "halving"}, "pruner halving goes with rungs"),
        (
            {
                "objective": "closed_loop_reach",
                "episodes": 20,
                "max_epochs": 2,
                "pruner": "halving",
                "rungs": [{"max_epochs": 4, "episodes": 10}],
            },
            "rungs[0] (4 epochs on all samples, 10 episodes) is not below the sweep's own budget",
        ),
        (
            {"pruner": "halving", "rungs": [{"max_epochs": 1, "episodes": 5}]},
            "need objective closed_loop_reach",
        ),
        (
            {"space": {"loss.alpha": {"low": 2.0, "high": 4.0}}},
            "its loss.alpha = 1.0 is outside space.loss.alpha 2..4: widen the range, or baseline: false",
        ),
    ]
    for extra, message in cases:
        path = write_sweep(tmp_path, tiny_store, name="bad.yaml", **extra)
        result = clfnet("sweep", "--config", path, timeout=120)
        (line,) = result.stderr.strip().splitlines()
        assert result.returncode == 2 and line.startswith("clfnet sweep: error:") and message in line, extra
        assert not (tmp_path / "runs").exists(), extra  # nothing in the study's storage, no MLflow run
