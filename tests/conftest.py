import atexit
import os
import shutil
import signal
import tempfile

import mlflow_template
import numpy as np
import pytest
import torch
from helpers import tiny_train_config

# Temporary files in memory where there is room (a tmpfs such as /dev/shm with 8 GiB free): every
# fit writes 187 MB checkpoints (0.48 s each to this machine's disk, 0.07 s to its tmpfs) and every
# MLflow SQLite commit waits for its fsync (0.84 ms against 0.02). TMPDIR, when set, is the user's.
RAM_DISK, RAM_DISK_FREE = "/dev/shm", 8 << 30
if (
    "TMPDIR" not in os.environ
    and os.access(RAM_DISK, os.W_OK)
    and shutil.disk_usage(RAM_DISK).free >= RAM_DISK_FREE
):
    os.environ["TMPDIR"] = RAM_DISK  # pytest's tmp_path, and the temporary files of every command started
    tempfile.tempdir = None  # gettempdir() was already called (pytest's capture) and cached /tmp

# A test run started in the background of a non-interactive shell inherits SIGINT ignored, and so
# would every process it starts (an ignored signal stays ignored across exec): the tests that stop
# a real process with Ctrl-C need it delivered.
signal.signal(signal.SIGINT, signal.default_int_handler)

# New MLflow stores copied from one migrated store (tests/mlflow_template.py); set before the
# forkserver of tests/cli.py starts, so that the commands it forks copy it too.
if mlflow_template.ENV not in os.environ:
    _template_dir = tempfile.mkdtemp(prefix="clfnet-mlflow-template-")
    atexit.register(shutil.rmtree, _template_dir, ignore_errors=True)
    os.environ[mlflow_template.ENV] = os.path.join(_template_dir, "mlflow.db")
mlflow_template.install()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


@pytest.fixture(scope="session")
def tiny_config():
    """12 samples in 3 blocks of 4 at 64x48: small enough to generate in seconds."""
    from clfnet.data.config import DatasetConfig, SimConfig
    from clfnet.sim.scene import CameraConfig

    return DatasetConfig(
        samples=12, seed=5, block_size=4, sim=SimConfig(camera=CameraConfig(width=64, height=48))
    )


@pytest.fixture(scope="session")
def tiny_store(tiny_config, tmp_path_factory):
    """A complete tiny dataset, generated once with two processes."""
    from clfnet.data.generate import generate

    path = tmp_path_factory.mktemp("data") / "tiny.zarr"
    generate(path, tiny_config, workers=2, show_progress=False)
    return path


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_store, tmp_path_factory):
    """One epoch of one batch on the tiny store: a real checkpoint and MLflow run, trained once
    for every test that only reads one (never write to it)."""
    from clfnet.lit.config import load_config
    from clfnet.lit.run import fit

    root = tmp_path_factory.mktemp("ckpt")
    cfg = tiny_train_config(
        tiny_store,
        root,
        trainer={"max_epochs": 1, "limit_train_batches": 1},
        run={"tracking_uri": f"sqlite:///{root}/mlflow.db"},
    )
    return fit(load_config(overrides=cfg))


@pytest.fixture(autouse=True)
def _own_tracking_store(monkeypatch):
    """mlflow.set_tracking_uri (called by Lightning's logger) exports MLFLOW_TRACKING_URI; a test
    must not inherit the store of the test before it."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)


@pytest.fixture(scope="session")
def postgres():
    """One private PostgreSQL cluster for the session (see tests/postgres.py)."""
    import pwd

    from postgres import Cluster, binaries

    found = binaries()
    if found is None:
        pytest.skip("PostgreSQL is not installed (Debian: apt-get install postgresql; .ci/run does it)")
    try:
        pwd.getpwnam("postgres")
    except KeyError:
        if __import__("os").geteuid() == 0:
            pytest.skip("PostgreSQL will not run as root and there is no postgres user to run it as")
    cluster = Cluster(found).start()
    yield cluster
    cluster.stop()


@pytest.fixture
def pg_database(postgres, request):
    """A fresh database on the session's cluster, named after the test; its URL."""
    import re

    return postgres.database(re.sub(r"\W", "_", request.node.name)[:60].lower())
