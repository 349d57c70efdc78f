"""Running a command again (issue 16), through the CLI in processes of their own: an interrupted fit
resumes, a finished one is reported and not retrained, ``--fresh`` starts a new run beside it,
``clfnet overfit`` trains anew every time, and ``make demo`` retrains every time."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from cli import clfnet as forked
from cli import start
from helpers import tiny_train_config

from clfnet.lit.checkpoints import run_checkpoint_dir
from clfnet.lit.config import load_config

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]


def clfnet(*args, timeout=300):
    # forked from preloaded modules (tests/cli.py); the stops below use real processes
    return forked(*args, env={**os.environ, "MLFLOW_TRACKING_URI": ""}, timeout=timeout)


def write_config(cfg, path):
    path.write_text(yaml.safe_dump(cfg))
    return str(path)


def val_history(root, run_id):
    from mlflow.tracking import MlflowClient

    return MlflowClient(f"sqlite:///{root}/mlflow.db").get_metric_history(run_id, "val/mse_dV")


def inside_an_epoch(proc, checkpoint: Path, fraction: float, timeout: float = 240) -> None:
    """Wait for two epochs to end (``checkpoint`` written twice), then ``fraction`` of the time
    between them: the moment falls inside an epoch whatever the machine's speed or load (a fixed
    wait after one epoch's end landed in the pause between epochs under load: steps [7, 14, 21, 28, 35])."""
    ends = []
    written = checkpoint.stat().st_mtime if checkpoint.is_file() else 0
    deadline = time.time() + timeout
    while proc.poll() is None and time.time() < deadline and len(ends) < 2:
        if checkpoint.is_file() and checkpoint.stat().st_mtime > written:
            written = checkpoint.stat().st_mtime
            ends.append(time.time())
        time.sleep(0.01)
    time.sleep(fraction * (ends[1] - ends[0]) if len(ends) == 2 else 0.3)


def test_a_finished_fit_is_reported_and_fresh_starts_a_new_run_beside_it(tiny_store, tmp_path):
    root = tmp_path / "runs"
    config = write_config(
        tiny_train_config(tiny_store, root, trainer={"max_epochs": 2}), tmp_path / "fit.yaml"
    )
    first = clfnet("fit", "--config", config)
    assert first.returncode == 0, first.stderr[-2000:]
    run_dir = run_checkpoint_dir(load_config(config))
    state = json.loads((run_dir / "run.json").read_text())
    assert state["finished"]["epochs"] == 2 and "val/mse_dV" in state["finished"]["metrics"]
    last_bytes = (run_dir / "last.ckpt").read_bytes()

    again = clfnet("fit", "--config", config)
    assert again.returncode == 0, again.stderr[-2000:]
    assert f"run {run_dir.name} has finished (2 epochs): nothing to train" in again.stdout
    assert "final validation: " in again.stdout and "val/mse_dV" in again.stdout
    assert state["mlflow_run_id"] in again.stdout
    assert len(val_history(root, state["mlflow_run_id"])) == 2  # no new epoch was logged
    assert (run_dir / "last.ckpt").read_bytes() == last_bytes

    fresh = clfnet("fit", "--config", config, "--fresh")
    assert fresh.returncode == 0, fresh.stderr[-2000:]
    new_dir = run_dir.parent / f"{run_dir.name}-r2"
    new_state = json.loads((new_dir / "run.json").read_text())
    assert new_state["mlflow_run_id"] != state["mlflow_run_id"]
    assert len(val_history(root, new_state["mlflow_run_id"])) == 2
    assert (run_dir / "last.ckpt").read_bytes() == last_bytes  # the finished run is untouched
    assert json.loads((run_dir / "run.json").read_text()) == state
    assert run_checkpoint_dir(load_config(config)) == new_dir  # a rerun now concerns the newest


def test_an_interrupted_fit_resumes_where_it_stopped(tiny_store, tmp_path):
    """Stopped by Ctrl-C, resumed and stopped again by SIGTERM (a scheduler's), each inside an
    epoch, then resumed to the end: one MLflow run, no epoch twice, no step lost."""
    import torch
    from mlflow.tracking import MlflowClient

    root = tmp_path / "runs"
    epochs, steps_per_epoch = 14, 7  # batch 1 over the 7 training samples
    config = write_config(
        tiny_train_config(
            tiny_store, root, data={"batch_size": 1}, trainer={"max_epochs": epochs, "limit_val_batches": 1}
        ),
        tmp_path / "fit.yaml",
    )
    run_dir = run_checkpoint_dir(load_config(config))
    env = {**os.environ, "MLFLOW_TRACKING_URI": ""}

    steps = []
    for how in (signal.SIGINT, signal.SIGTERM):
        for fraction in (0.5, 0.3, 0.7, 0.4, 0.6):  # a stop can still land between two epochs
            proc = start("fit", "--config", config, env=env)  # forked (tests/cli.py)
            inside_an_epoch(proc, run_dir / "last.ckpt", fraction)
            proc.send_signal(how)
            _, stderr = proc.communicate(timeout=120)
            assert proc.returncode == 130, (
                f"the run finished before the stop: make it longer\n{stderr[-2000:]}"
            )
            assert "interrupted: where it stopped is saved" in stderr
            state = json.loads((run_dir / "run.json").read_text())
            assert "finished" not in state
            run = MlflowClient(f"sqlite:///{root}/mlflow.db").get_run(state["mlflow_run_id"])
            assert run.info.status == "KILLED"
            steps.append(torch.load(run_dir / "last.ckpt", weights_only=True)["global_step"])
            if steps[-1] % steps_per_epoch:
                break
        assert steps[-1] % steps_per_epoch, (
            f"no {how.name} saved a state inside an epoch: optimizer steps {steps}"
        )
    # No resume went back. Two equal steps are right: a stop that lands before the resumed run's first
    # optimizer step saves the state it resumed from (seen in CI: steps [7, 7, 16]).
    assert steps == sorted(steps), f"a resume started over: optimizer steps {steps}"
    done = len(val_history(root, state["mlflow_run_id"]))
    assert 1 <= done < epochs, stderr[-2000:]

    resumed = clfnet("fit", "--config", config, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    state = json.loads((run_dir / "run.json").read_text())
    assert state["finished"]["epochs"] == epochs
    assert torch.load(run_dir / "last.ckpt", weights_only=True)["global_step"] == epochs * steps_per_epoch
    history = val_history(root, state["mlflow_run_id"])  # the same MLflow run, no epoch twice
    assert sorted(m.step for m in history) == sorted({m.step for m in history})
    assert len(history) in (epochs, epochs + 1)  # + 1: stopped between validation and its checkpoint
    assert "has finished" not in resumed.stdout
    assert (
        MlflowClient(f"sqlite:///{root}/mlflow.db").get_run(state["mlflow_run_id"]).info.status == "FINISHED"
    )


def test_overfit_trains_anew_every_time(tiny_store, tmp_path):
    root = tmp_path / "runs"
    cfg = tiny_train_config(
        tiny_store,
        root,
        trainer={"max_epochs": 30},
        data={"augment": False, "val_fraction": 0.0},  # as configs/overfit.yaml: no validation split at all
        optim={"lr": 1e-3},
        overfit={"factor": 3.0},
    )
    config = write_config(cfg, tmp_path / "overfit.yaml")
    runs = []
    for _ in range(2):
        result = clfnet("overfit", "--config", config)
        assert result.returncode == 0, result.stderr[-2000:]
        assert "-fold; run id " in result.stdout
        runs.append(result.stdout.rsplit("run id ", 1)[1].split()[0])
    assert runs[0] != runs[1]
    folders = sorted(p.name for p in (root / "checkpoints").iterdir())
    assert len(folders) == 2 and folders[1] == f"{folders[0]}-r2"


def test_make_demo_trains_every_time(tmp_path):
    """The whole demo once; then a second ``make demo`` starts afresh: it removes the first demo's
    folder (its finished run, MLflow store and evaluation) before anything else, so its fit cannot
    find the first run finished. It is stopped once the folder is gone and its new data begun."""
    demo = tmp_path / "demo"
    make = [
        "make",
        "-C",
        str(REPO),
        "demo",
        f"DEMO={demo}",
        "DEMO_SAMPLES=16",
        "DEMO_EPISODES=1",
        "WORKERS=2",
    ]
    env = {**os.environ, "MLFLOW_TRACKING_URI": ""}
    result = subprocess.run(make, capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "has finished" not in result.stdout
    (state,) = (demo / "checkpoints").glob("*/run.json")
    assert json.loads(state.read_text())["finished"]["epochs"] == 3
    assert (demo / "mlflow.db").is_file() and (demo / "evaluate").is_dir()
    (demo / "data.zarr" / "zarr.json").unlink()  # the first demo's data: a new one has it again

    again = subprocess.Popen(
        make, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, start_new_session=True
    )
    deadline = time.time() + 300
    while not (demo / "data.zarr" / "zarr.json").is_file() and again.poll() is None:
        assert time.time() < deadline, "the second demo made no new data in 5 minutes"
        time.sleep(0.1)
    os.killpg(again.pid, signal.SIGTERM)
    output = again.communicate(timeout=60)[0].decode()
    assert not state.exists() and not (demo / "checkpoints").exists(), output[-2000:]
    assert not (demo / "mlflow.db").exists() and not (demo / "evaluate").exists()
