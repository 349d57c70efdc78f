"""Two writers of the same work (issue 12, item 7), as real processes: the second is refused in one
line naming the first; shard jobs of one store running at the same time give the store one job
gives."""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest
import yaml
from cli import clfnet, warm
from helpers import assert_same_store, generate_command, tiny_train_config

from clfnet.lit.checkpoints import run_checkpoint_dir
from clfnet.lit.config import load_config

pytestmark = pytest.mark.slow
ENV = {**os.environ, "MLFLOW_TRACKING_URI": ""}


@pytest.fixture(autouse=True, scope="module")
def _forked_commands_ready():
    warm()  # the second command of each race is forked: its imports are paid before the first starts


def start(args):
    return subprocess.Popen(args, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(condition, proc, seconds=240):
    deadline = time.time() + seconds
    while not condition() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the first process ended before the second started: make it longer"


def refused(args, holder):
    proc = clfnet(*args[3:], env=ENV, timeout=300)  # the second, forked (tests/cli.py); the first is real
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert f"is in use by {socket.gethostname()}:{holder.pid}" in lines[0], lines[0]
    return lines[0]


def block_config(tmp_path, **extra):
    path = tmp_path / "dataset.yaml"
    path.write_text(yaml.safe_dump({"block_size": 4, **extra}))
    return str(path)


def test_a_second_generate_of_the_same_shard_is_refused(tiny_config, tmp_path):
    path = tmp_path / "data.zarr"
    cmd = generate_command(path, tiny_config, "--config", block_config(tmp_path, samples=96))
    cmd[cmd.index("--samples") + 1] = "96"
    first = start(cmd)
    wait_for(lambda: (path / "done").exists(), first)
    assert "shard 0/1 of" in refused(cmd, first)
    assert first.wait(timeout=300) == 0, first.stderr.read()[-2000:]


def test_shard_jobs_at_the_same_time_give_the_store_of_one_job(tiny_store, tiny_config, tmp_path):
    path = tmp_path / "sharded.zarr"
    cmd = generate_command(path, tiny_config, "--config", block_config(tmp_path))
    jobs = [start([*cmd, "--shard", f"{k}/2"]) for k in (0, 1)]  # racing to create the store, too
    for job in jobs:
        assert job.wait(timeout=300) == 0, job.stderr.read()[-2000:]
    assert_same_store(path, tiny_store)


def test_a_second_fit_of_a_training_run_is_refused(tiny_store, tmp_path):
    config = tmp_path / "fit.yaml"
    config.write_text(
        yaml.safe_dump(tiny_train_config(tiny_store, tmp_path / "runs", trainer={"max_epochs": 200}))
    )
    run_dir = run_checkpoint_dir(load_config(config))
    cmd = [sys.executable, "-m", "clfnet", "fit", "--config", str(config)]
    first = start(cmd)
    wait_for(lambda: (run_dir / "last.ckpt").is_file(), first)
    assert f"run {run_dir.name} is in use" in refused(cmd, first)
    assert first.poll() is None, "the first fit ended before it was stopped: make it longer"
    first.send_signal(signal.SIGINT)
    assert first.wait(timeout=120) == 130, first.stderr.read()[-3000:]


def test_a_second_evaluation_into_the_same_folder_is_refused(tmp_path):
    out = tmp_path / "eval"
    args = "evaluate --controller oracle --episodes 400 --record 0 --no-mlflow --quiet --set time_limit=2.0"
    cmd = [sys.executable, "-m", "clfnet", *args.split(), "--out", str(out)]
    first = start(cmd)
    wait_for(lambda: any(out.glob("*/episodes.jsonl")), first)
    assert "the evaluation in" in refused(cmd, first)
    assert first.poll() is None, "the first evaluation ended before it was stopped: make it longer"
    first.send_signal(signal.SIGINT)
    assert first.wait(timeout=120) == 130 and "interrupted; run the same command" in first.stderr.read()
