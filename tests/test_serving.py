"""A registered controller anyone can load and serve (clfnet.export, clfnet.pyfunc_model): the
exported network answers as the checkpoint does, the pyfunc model loads through models:/ in a
process that cannot import clfnet and over HTTP from `mlflow models serve`, and wrong inputs are
refused with what was expected."""

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
import torch
from cli import clfnet
from helpers import one_error_line, tiny_train_config

pytestmark = pytest.mark.slow

NAME = "clfnet-grasp-stereo"


@pytest.fixture(scope="module")
def registered(tiny_store, tmp_path_factory):
    """One epoch of one batch of the grasp head, registered with its pyfunc model and aliased champion."""
    from mlflow import MlflowClient

    from clfnet.lit.config import load_config
    from clfnet.lit.run import fit

    root = tmp_path_factory.mktemp("served")
    uri = f"sqlite:///{root}/mlflow.db"
    cfg = tiny_train_config(
        tiny_store,
        root,
        trainer={"max_epochs": 1, "limit_train_batches": 1},
        model={"init": "none", "head": "grasp", "pool": "spatial_softmax", "refine": True},
        run={"tracking_uri": uri, "pyfunc": True},
    )
    result = fit(load_config(overrides=cfg))
    client = MlflowClient(uri, registry_uri=uri)
    (version,) = client.search_model_versions(f"name = '{NAME}'")
    client.set_registered_model_alias(NAME, "champion", version.version)
    return {"uri": uri, "root": root, "checkpoint": result.last_checkpoint, "version": version}


def observation_batch(n=3, seed=0):
    """``n`` stereo pairs rendered in the tiny store's scene (its 64x48 cameras) at random arm poses,
    and their joints."""
    from clfnet.data.config import DatasetConfig
    from clfnet.sim.scene import CameraConfig, Scene, SimConfig

    sim = SimConfig(camera=CameraConfig(width=64, height=48))
    rng = np.random.default_rng(seed)
    joints = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0]) + rng.normal(0, 0.15, (n, 6))
    left, right = [], []
    with Scene(sim) as scene:
        dataset = DatasetConfig(samples=1, sim=sim)
        for theta in joints:
            scene.set_joints(theta, dataset.sampling.half_opening)
            left.append(scene.render("left")[0])
            right.append(scene.render("right")[0])
    return {"left": np.stack(left), "right": np.stack(right), "joints": joints}


def checkpoint_answers(checkpoint, batch) -> dict:
    """What the checkpoint's controller computes for each observation, one at a time (the loop's
    path: the command through the table's barrier of the default episode)."""
    from clfnet.control.barrier import guard
    from clfnet.control.controllers import LearnedController
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.protocol import Observation
    from clfnet.lyapunov import velocity_command

    controller = LearnedController.load(checkpoint)
    table, opening = controller.dataset.sim.scene.table_top_z, controller.dataset.sampling.half_opening
    out = {"V": [], "dV": [], "velocity": [], "cubes": [], "present": []}
    for k in range(len(batch["joints"])):
        images = {"left": batch["left"][k], "right": batch["right"][k]}
        V, dV = controller(Observation(batch["joints"][k], images, None, None))
        out["V"].append(V)
        out["dV"].append(dV)
        velocity = velocity_command(torch.tensor(max(V, 0.0)), torch.as_tensor(dV))
        out["velocity"].append(
            guard(velocity, batch["joints"][k], table, opening, EpisodeConfig())[0].numpy()
        )
        out["cubes"].append(controller.prediction.cubes)
        out["present"].append(controller.prediction.present)
    return {k: np.asarray(v) for k, v in out.items()}


def assert_answers_alike(got: dict, want: dict):
    for key in ("V", "dV", "velocity", "cubes"):
        np.testing.assert_allclose(
            np.asarray(got[key], dtype=float), want[key], rtol=1e-4, atol=1e-9, err_msg=key
        )
    np.testing.assert_array_equal(np.asarray(got["present"], dtype=bool), want["present"])


def test_the_exported_network_answers_as_the_checkpoint(registered):
    """The network that is exported (eager here; the exported graph itself answers through the
    pyfunc model, below) computes, for a batch, what the loop's controller computes one at a time."""
    from clfnet.control.controllers import LearnedController
    from clfnet.export import ControllerNetwork

    batch = observation_batch()
    controller = LearnedController.load(registered["checkpoint"])
    images = torch.from_numpy(np.stack([batch["left"], batch["right"]], 1))
    with torch.no_grad():
        network = ControllerNetwork(controller.module.eval(), controller.dataset)
        outputs = network(images, torch.from_numpy(batch["joints"]))
    got = dict(zip(("V", "dV", "velocity", "cubes", "present"), (t.numpy() for t in outputs), strict=True))
    assert_answers_alike(got, checkpoint_answers(registered["checkpoint"], batch))


WITHOUT_CLFNET = """
import json, sys
sys.modules["clfnet"] = None  # nothing of clfnet can be imported: the model must bring what it needs
import numpy as np, mlflow.pyfunc
model = mlflow.pyfunc.load_model(sys.argv[1])
batch = dict(np.load(sys.argv[2]))
answers = {k: np.asarray(v).tolist() for k, v in model.predict(batch).items()}
errors = []
for bad in (
    {**batch, "left": batch["left"].astype(np.float32)},
    {k: v for k, v in batch.items() if k != "right"},
    {**batch, "joints": batch["joints"][:, :5]},
    {**batch, "left": batch["left"][:2]},
):
    try:
        model.predict(bad)
        errors.append("accepted")
    except Exception as err:
        errors.append(str(err).splitlines()[-1][-200:])
print(json.dumps({"answers": answers, "errors": errors}))
"""


def test_the_pyfunc_loads_through_models_uri_without_clfnet_and_refuses_wrong_inputs(registered, tmp_path):
    batch = observation_batch()
    np.savez(tmp_path / "batch.npz", **batch)
    env = {**os.environ, "MLFLOW_TRACKING_URI": registered["uri"]}
    run = subprocess.run(
        [sys.executable, "-c", WITHOUT_CLFNET, f"models:/{NAME}@champion", str(tmp_path / "batch.npz")],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    found = json.loads(run.stdout.strip().splitlines()[-1])
    assert_answers_alike(found["answers"], checkpoint_answers(registered["checkpoint"], batch))
    wrong_dtype, missing_view, wrong_joints, wrong_batch = found["errors"]
    assert "dtype of input float32 does not match expected dtype uint8" in wrong_dtype
    assert "missing inputs ['right']" in missing_view
    assert "does not match expected shape (-1, 6)" in wrong_joints
    assert "left must be uint8 (3, 48, 64, 3)" in wrong_batch and "got uint8 (2, 48, 64, 3)" in wrong_batch
    version = registered["version"]
    assert version.source.endswith("/pyfunc") and version.tags["clfnet.checkpoint_source"].endswith(
        "last.ckpt"
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mlflow_models_serve_answers_over_http_as_the_checkpoint(registered, tmp_path):
    port = free_port()
    bin_dir = os.path.dirname(sys.executable)  # mlflow starts uvicorn by name: the environment's own
    env = {**os.environ, "MLFLOW_TRACKING_URI": registered["uri"], "PATH": f"{bin_dir}:{os.environ['PATH']}"}
    mlflow_cli = os.path.join(bin_dir, "mlflow")
    server = subprocess.Popen(
        [mlflow_cli, "models", "serve", "-m", f"models:/{NAME}@champion", "--env-manager", "local",
         "-h", "127.0.0.1", "-p", str(port), "-w", "1"],
        env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=open(tmp_path / "server.log", "w"),
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=2)
                break
            except OSError:
                assert server.poll() is None and time.monotonic() < deadline, (
                    tmp_path / "server.log"
                ).read_text()[-3000:]
                time.sleep(1)
        batch = observation_batch(n=2, seed=1)
        body = json.dumps({"inputs": {k: v.tolist() for k, v in batch.items()}}).encode()
        request = urllib.request.Request(
            f"http://127.0.0.1:{port}/invocations", body, {"Content-Type": "application/json"}
        )
        seconds = []
        for _ in range(5):  # bounded: five requests on the loopback
            start = time.perf_counter()
            with urllib.request.urlopen(request, timeout=60) as reply:
                answer = json.loads(reply.read())["predictions"]
            seconds.append(time.perf_counter() - start)
        assert_answers_alike(answer, checkpoint_answers(registered["checkpoint"], batch))
        print(f"HTTP round trip of 2 stereo observations: median {1000 * sorted(seconds)[2]:.0f} ms")
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_a_head_that_cannot_be_exported_is_one_line_and_its_checkpoint_is_still_registered(
    tiny_store, tmp_path
):
    from mlflow import MlflowClient

    from clfnet.lit.config import load_config
    from clfnet.lit.run import fit

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    cfg = tiny_train_config(
        tiny_store,
        tmp_path / "runs",
        trainer={"max_epochs": 1, "limit_train_batches": 1},
        data={"perception": "true_state"},
        run={"tracking_uri": uri, "pyfunc": True},
    )
    with pytest.warns(UserWarning, match="pyfunc model was not exported .*NotExportable"):
        result = fit(load_config(overrides=cfg))
    client = MlflowClient(uri, registry_uri=uri)
    (version,) = client.search_model_versions("name = 'clfnet-thesis-stereo'")
    assert version.source.endswith("last.ckpt")  # the checkpoint, registered alone
    out = tmp_path / "model"
    proc = clfnet("export", "--checkpoint", result.last_checkpoint, "--out", str(out))
    assert "reads the simulator's cube poses" in one_error_line(proc, "export")
    assert not out.exists()
