"""The learned controller's network in ONNX Runtime (issue 34): the same V, dV and cube estimates as
eager PyTorch within 1e-4 relative, the same outcomes in the loop, and a worker rebuilds it."""

import pickle

import numpy as np
import pytest
import torch
from helpers import DATASET, tiny_module

from clfnet.control.controllers import LearnedController
from clfnet.control.episode import EpisodeConfig
from clfnet.control.fusion import FusionConfig
from clfnet.control.protocol import Observation
from clfnet.control.runner import Evaluation

#: The grasp head with a tool keypoint runs recalibrated (its tool and placing points come out of ONNX
#: too); the plain one also triangulated (its placing points come out without a tool).
HEADS = {
    "grasp": {},
    "grasp-triangulated": {},
    "grasp-fitted": {},
    "grasp-tool": {"tool_keypoint": True},
    "grasp-grid": {"glimpse_grid": 3},
    "grasp-glimpse-32": {"glimpse_pixels": 32},
    "thesis": {"head": "thesis", "refine": False},
}


def observations(n, seed=0):
    gen = np.random.default_rng(seed)
    cam = DATASET.sim.camera
    return [
        Observation(
            theta=np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0]) + gen.normal(0, 0.2, 6),
            images={
                v: gen.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8) for v in ("left", "right")
            },
            cubes=None,
            present=None,
        )
        for _ in range(n)
    ]


def relative(a, b):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


@pytest.mark.parametrize("head", HEADS)
def test_onnx_runtime_gives_eager_pytorchs_answers(head):
    # Seeded weights: the thesis head's dV is a difference quotient of its Siamese rows, whose
    # float32 error some random draws amplify past 1e-4 (2 of 21 unseeded runs failed on one day).
    torch.manual_seed(0)
    module = tiny_module(model=HEADS[head])
    eager = LearnedController(module, DATASET)
    ort = LearnedController(module, DATASET, runtime="onnxruntime")
    if head == "grasp-tool":
        eager, ort = eager.recalibrated(), ort.recalibrated()
    if head in ("grasp-triangulated", "grasp-fitted"):
        geometry = head.removeprefix("grasp-")
        eager, ort = eager.with_geometry(geometry), ort.with_geometry(geometry)
    assert ort.weights_sha256 == eager.weights_sha256  # the same weights, whatever runs them
    assert type(module.model).__name__ != "OnnxRuntimeNetwork"  # the caller's module is left alone
    obs = observations(4)
    want = LearnedController.answer(eager.lanes(4), obs)
    lanes = ort.lanes(4)
    got = LearnedController.answer(lanes, obs)
    for (V, dV), (V_ref, dV_ref) in zip(got, want, strict=True):
        assert relative(V, V_ref) < 1e-4 and relative(dV, dV_ref) < 1e-4
    if head != "thesis":
        eager_lanes = eager.lanes(4)
        LearnedController.answer(eager_lanes, obs)
        for a, b in zip(lanes, eager_lanes, strict=True):
            assert relative(a.prediction.cubes, b.prediction.cubes) < 1e-4
            assert (a.prediction.present == b.prediction.present).all()
    # A pool worker gets a pickled copy without the session and builds its own.
    copy = pickle.loads(pickle.dumps(ort))
    assert copy.module.model._session is None
    V, dV = copy(obs[0])
    assert relative(V, want[0][0]) < 1e-4 and relative(dV, want[0][1]) < 1e-4


def test_onnx_runtime_in_the_loop_keeps_the_outcomes(tmp_path):
    module = tiny_module()
    config = EpisodeConfig(time_limit=1.0)
    summaries = {}
    for runtime in ("eager", "onnxruntime"):
        controller = LearnedController(module, DATASET, runtime=runtime).fused(FusionConfig())
        evaluation = Evaluation(DATASET, 3, tmp_path / runtime, config=config, record=0, progress=False)
        summaries[runtime] = evaluation.run(controller)
    for a, b in zip(summaries["eager"].rows, summaries["onnxruntime"].rows, strict=True):
        assert (a["outcome"], a["steps"]) == (b["outcome"], b["steps"])
        assert b["position_error"] == pytest.approx(a["position_error"], abs=1e-5)
    assert summaries["onnxruntime"].summary["runtime"] == "onnxruntime"


def test_runtime_is_checked():
    with pytest.raises(ValueError, match="runtime must be one of"):
        LearnedController(tiny_module(), DATASET, runtime="tensorrt")
    state = tiny_module(model={"pool": "avg", "refine": False}, data={"perception": "true_state"})
    with pytest.raises(ValueError, match="runs a network that sees images"):
        LearnedController(state, DATASET, runtime="onnxruntime")
