"""Inputs that could run code or reach outside their place are refused (one line, exit 2), and
nothing they carry is executed."""

import os
from pathlib import Path

import pytest
import torch
from cli import clfnet as forked
from helpers import one_error_line

ROOT = Path(__file__).resolve().parents[1]


def clfnet(*args, cwd=ROOT, tmp=None):  # forked from preloaded modules (tests/cli.py)
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp}/mlflow.db"} if tmp else None
    return forked(*args, cwd=cwd, env=env, timeout=180)


class WritesAFile:
    """Unpickled, this object would create ``path``: what a malicious checkpoint could do."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_a_checkpoint_that_would_run_code_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": WritesAFile(marker)}, evil)
    # The payload is real: an unrestricted load runs it.
    torch.load(evil, weights_only=False)
    assert marker.is_file()
    marker.unlink()
    proc = clfnet(
        "evaluate", "--controller", "learned", "--checkpoint", str(evil), "--no-mlflow", tmp=tmp_path
    )
    assert "not a readable clfnet checkpoint" in one_error_line(proc, "evaluate")
    assert not marker.exists()


def test_yaml_that_would_build_python_objects_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    config = tmp_path / "evil.yaml"
    config.write_text(f'data: !!python/object/apply:os.system ["touch {marker}"]\n')
    proc = clfnet("fit", "--config", str(config), tmp=tmp_path)
    assert "is not valid YAML" in one_error_line(proc, "fit")
    assert not marker.exists()


@pytest.mark.parametrize("run_id", ["../../etc/passwd", "a/b", "..", "x" * 65, ""])
def test_inspect_refuses_what_is_not_a_run_id(run_id, tmp_path):
    proc = clfnet("inspect", run_id, "--no-log", tmp=tmp_path)
    assert "is not an MLflow run id" in one_error_line(proc, "inspect")
    assert not (tmp_path / "runs").exists() and not (ROOT / "runs" / "reports" / "passwd.html").exists()
