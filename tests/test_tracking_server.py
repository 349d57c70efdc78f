"""A real MLflow tracking server on 127.0.0.1 that dies during training (issue 12, item 6): the fit
ends in one line that says how to resume, keeps its checkpoint, and the rerun continues the same
MLflow run once the server is back."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import pytest
import yaml
from conftest import tiny_train_config

from clfnet.lit.checkpoints import run_checkpoint_dir
from clfnet.lit.run import load_config

pytestmark = pytest.mark.slow
MLFLOW = shutil.which("mlflow", path=os.path.dirname(sys.executable))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``mlflow server`` over an SQLite store and a local artifact folder, bound to loopback."""

    def __init__(self, root, port):
        self.root, self.port, self.proc = root, port, None
        self.uri = f"http://127.0.0.1:{port}"

    def start(self, seconds=90):
        command = [
            MLFLOW,
            "server",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--workers",
            "1",
            "--backend-store-uri",
            f"sqlite:///{self.root}/server.db",
            "--artifacts-destination",
            str(self.root / "artifacts"),
        ]
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
        log = open(self.root / "server.log", "ab")
        self.proc = subprocess.Popen(command, env=env, stdout=log, stderr=log, start_new_session=True)
        deadline = time.time() + seconds
        while time.time() < deadline:
            try:
                urllib.request.urlopen(f"{self.uri}/health", timeout=2)
                return
            except OSError:
                assert self.proc.poll() is None, (self.root / "server.log").read_text()[-2000:]
                time.sleep(0.2)
        raise AssertionError("the MLflow server did not answer in time")

    def stop(self):
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=60)


@pytest.fixture
def server(tmp_path):
    s = Server(tmp_path, free_port())
    s.start()
    yield s
    s.stop()


def test_training_survives_the_tracking_server_dying_and_resumes_in_the_same_run(
    server, tiny_store, tmp_path
):
    from mlflow.tracking import MlflowClient

    epochs = 30
    config = tmp_path / "fit.yaml"
    config.write_text(
        yaml.safe_dump(tiny_train_config(tiny_store, tmp_path / "runs", trainer={"max_epochs": epochs}))
    )
    run_dir = run_checkpoint_dir(load_config(config))
    env = {**os.environ, "MLFLOW_TRACKING_URI": server.uri}
    command = [sys.executable, "-m", "clfnet", "fit", "--config", str(config)]
    fit = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not (run_dir / "last.ckpt").is_file() and fit.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert fit.poll() is None, "the fit ended before the server was stopped: make it longer"
    run_id = json.loads((run_dir / "run.json").read_text())["mlflow_run_id"]
    server.stop()
    stopped = time.time()
    _, stderr = fit.communicate(timeout=300)
    lines = stderr.strip().splitlines()
    assert fit.returncode == 2 and "Traceback" not in stderr, stderr[-3000:]
    assert "stopped answering during training" in lines[-1] and f"same MLflow run {run_id}" in lines[-1]
    assert lines[-1].startswith("clfnet fit: error:")
    seconds = time.time() - stopped
    assert seconds < 120, f"noticing the lost server took {seconds:.0f} s"
    assert (run_dir / "last.ckpt").is_file() and "finished" not in json.loads(
        (run_dir / "run.json").read_text()
    )

    server.start()
    resumed = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    record = json.loads((run_dir / "run.json").read_text())
    assert record["mlflow_run_id"] == run_id and record["finished"]["epochs"] == epochs
    client = MlflowClient(server.uri)
    history = client.get_metric_history(run_id, "val/mse_dV")
    steps = [m.step for m in history]
    assert len(steps) == len(set(steps)) and len(steps) in (epochs, epochs + 1)
    assert client.get_run(run_id).info.status == "FINISHED"
