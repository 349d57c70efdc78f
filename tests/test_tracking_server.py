"""A real MLflow tracking server on 127.0.0.1, started as users start it (``clfnet server``, what
``make server`` runs; issues 12 and 14): training, inspection and a sweep log through it, with
artifacts proxied into the server's folder; a server over PostgreSQL; a server that dies during
training ends the fit in one line, and the rerun continues the same MLflow run once it is back."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from browser import Server as UIServer
from browser import free_port
from cli import clfnet as forked
from cli import start
from helpers import tiny_train_config, write_sweep
from mlflow.tracking import MlflowClient

from clfnet.lit.checkpoints import run_checkpoint_dir
from clfnet.lit.config import load_config

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]


class Server(UIServer):
    """``clfnet server`` over SQLite in ``root``, or, given ``database``, ``make server`` over it
    as a user starts it (``CLFNET_DB_URL=... make server``); artifacts go into ``root/artifacts``."""

    def __init__(self, root, database=None, args=()):
        self.root = Path(root)
        artifacts, log = self.root / "artifacts", self.root / "server.log"
        if database:
            command = ["make", "-C", str(REPO), "server", f"SERVER_ARTIFACTS={artifacts}"]
            super().__init__(
                command, log, env={"CLFNET_DB_URL": database}, port_args=lambda port: [f"SERVER_PORT={port}"]
            )
        else:
            command = [
                sys.executable,
                "-m",
                "clfnet",
                "server",
                "--store",
                f"sqlite:///{self.root}/server.db",
            ]
            super().__init__([*command, "--artifacts", str(artifacts), "--workers", "1", *args], log)
        self.uri = self.url


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """One server for the module's tests (each logs to its own experiment or run); the test that
    stops it starts it again."""
    s = Server(tmp_path_factory.mktemp("server"))
    s.start()
    yield s
    s.stop()


def clfnet(*args, uri, timeout=600):  # forked from preloaded modules (tests/cli.py)
    return forked(*args, env={**os.environ, "MLFLOW_TRACKING_URI": uri}, timeout=timeout)


def test_a_fit_on_a_postgresql_backed_server_can_be_downloaded_and_inspected(
    pg_database, tiny_store, tmp_path
):
    server = Server(tmp_path, database=pg_database)
    server.start()
    try:
        out = server.root / "server.log"
        assert f"export MLFLOW_TRACKING_URI={server.uri}" in out.read_text()
        assert "clfnet-test-password" not in out.read_text()
        config = tmp_path / "fit.yaml"
        config.write_text(
            yaml.safe_dump(tiny_train_config(tiny_store, tmp_path / "runs", trainer={"max_epochs": 2}))
        )
        fit = clfnet("fit", "--config", str(config), uri=server.uri)
        assert fit.returncode == 0, fit.stderr[-3000:]
        run_id = json.loads((run_checkpoint_dir(load_config(config)) / "run.json").read_text())[
            "mlflow_run_id"
        ]

        # Another machine needs nothing but the URI: every artifact comes through the server.
        client = MlflowClient(server.uri)
        run = client.get_run(run_id)
        assert run.info.status == "FINISHED" and run.info.artifact_uri.startswith("mlflow-artifacts:")
        assert "val/mse_dV" in run.data.metrics and run.data.params["git_commit"]
        got = tmp_path / "downloaded"
        parquet = client.download_artifacts(run_id, "per_sample/epoch_001.parquet", str(got))
        import pandas as pd

        assert len(pd.read_parquet(parquet)) == 5  # the tiny store's validation samples
        report = client.download_artifacts(run_id, "report/per_sample_report.html", str(got))
        assert "<html" in Path(report).read_text()[:500].lower()

        def files(path=""):
            for item in client.list_artifacts(run_id, path):
                yield from files(item.path) if item.is_dir else [item.path]

        checkpoints = [p for p in files() if p.endswith(".ckpt")]
        assert checkpoints, list(files())
        import torch

        state = torch.load(client.download_artifacts(run_id, checkpoints[0], str(got)), weights_only=False)
        assert state["epoch"] >= 0 and "state_dict" in state
        stored = [p for p in (server.root / "artifacts").rglob("*") if p.is_file()]
        assert any(p.name == "epoch_001.parquet" for p in stored)  # proxied into the server's folder

        inspect = clfnet("inspect", run_id, "--out", str(tmp_path / "inspect.html"), uri=server.uri)
        assert inspect.returncode == 0, inspect.stderr[-3000:]
        assert (tmp_path / "inspect.html").stat().st_size > 1000
    finally:
        server.stop()


def test_a_two_trial_sweep_logs_its_parent_and_trials_to_the_server(server, tiny_store, tmp_path):
    path = write_sweep(tmp_path, tiny_store, trials=2, pruner="none")
    result = clfnet("sweep", "--config", str(path), uri=server.uri)
    assert result.returncode == 0, result.stderr[-3000:]
    client = MlflowClient(server.uri)
    experiment = client.get_experiment_by_name("tiny")
    runs = client.search_runs([experiment.experiment_id])
    parent = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    trials = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent[0].info.run_id]
    assert len(parent) == 1 and len(trials) == 2
    assert {r.data.tags["optuna.state"] for r in trials} == {"COMPLETE"}
    report = Path(client.download_artifacts(parent[0].info.run_id, "report.md", str(tmp_path))).read_text()
    assert "trials: 2 complete" in report
    assert not (tmp_path / "runs" / "mlflow.db").exists()  # nothing went to the embedded store


def test_training_survives_the_tracking_server_dying_and_resumes_in_the_same_run(
    server, tiny_store, tmp_path
):
    from mlflow.tracking import MlflowClient

    epochs = 5  # the lost server is noticed at the next epoch's metrics (2 quick retries)
    config = tmp_path / "fit.yaml"
    config.write_text(
        yaml.safe_dump(tiny_train_config(tiny_store, tmp_path / "runs", trainer={"max_epochs": epochs}))
    )
    run_dir = run_checkpoint_dir(load_config(config))
    env = {**os.environ, "MLFLOW_TRACKING_URI": server.uri}
    fit = start("fit", "--config", config, env=env)  # forked (tests/cli.py)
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
    resumed = forked("fit", "--config", config, env=env, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    record = json.loads((run_dir / "run.json").read_text())
    assert record["mlflow_run_id"] == run_id and record["finished"]["epochs"] == epochs
    client = MlflowClient(server.uri)
    history = client.get_metric_history(run_id, "val/mse_dV")
    steps = [m.step for m in history]
    assert len(steps) == len(set(steps)) and len(steps) in (epochs, epochs + 1)
    assert client.get_run(run_id).info.status == "FINISHED"


def test_server_bad_inputs_fail_in_one_line_within_seconds(tmp_path):

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cases = [
            (["--port", str(port)], f"cannot listen on 127.0.0.1:{port} (Address already in use)"),
            (
                ["--store", f"postgresql://clfnet:secret@127.0.0.1:{free_port()}/x"],
                "cannot open the tracking store",
            ),
            (["--store", "runs/mlflow.db"], "--store must be a database URL"),
        ]
        for args, message in cases:
            start = time.time()
            result = subprocess.run(
                [sys.executable, "-m", "clfnet", "server", *args, "--artifacts", str(tmp_path / "a")],
                capture_output=True,
                text=True,
                timeout=60,
                cwd=tmp_path,
            )
            lines = result.stderr.strip().splitlines()
            assert result.returncode == 2 and len(lines) == 1 and message in lines[0], result.stderr
            assert "secret" not in lines[0] and time.time() - start < 30


def test_the_server_answers_clients_that_name_it_by_host_name(tmp_path):
    """MLflow refuses Host headers other than localhost and private addresses (DNS rebinding): a
    lab's jobs reach the server as http://trackhost:5001, so clfnet server allows this machine's
    name and each --allowed-host."""
    import http.client

    server = Server(tmp_path, args=["--allowed-host", "trackhost"])
    server.start()
    try:

        def status(host):
            connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
            connection.request(
                "GET", "/api/2.0/mlflow/experiments/search?max_results=1", headers={"Host": host}
            )
            return connection.getresponse().status

        assert status(f"trackhost:{server.port}") == 200
        assert status(f"{socket.gethostname()}:{server.port}") == 200
        assert status(f"127.0.0.1:{server.port}") == 200
        assert status(f"elsewhere.example:{server.port}") == 403  # MLflow's guard still stands
    finally:
        server.stop()
