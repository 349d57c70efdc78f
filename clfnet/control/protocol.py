"""What an episode and a controller exchange: the scenario an episode is drawn as, the
observation a controller sees, the prediction a learned one reports, and the ``Controller``
protocol, every member the episode, the evaluation and its outputs read
(:mod:`clfnet.control.episode`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Scenario:
    index: int
    cubes: np.ndarray  # (3, 7)
    present: np.ndarray  # (3,) bool
    start: np.ndarray  # (6,) rad
    blocks: np.ndarray | None = None  # (3, 2) the blocks the cubes stand on (clfnet.data.offplane)


@dataclass
class Observation:
    """What a controller may use. ``cubes`` and ``present`` are the true state: only the oracle reads them."""

    theta: np.ndarray  # (6,) measured joint angles
    images: dict[str, np.ndarray]  # camera name -> (H, W, 3) uint8, the cameras the controller asked for
    cubes: np.ndarray
    present: np.ndarray
    calibrating: bool = False  # the arm held at a hand-eye calibration pose (its answer is unused)


@dataclass
class Prediction:
    """What a learned model predicted at one step: V, dV (6,) and, for the grasp head, the cube
    poses ``(3, 7)`` and presence ``(3,)`` it predicted. Read by the shadow diagnostics."""

    V: float
    dV: np.ndarray
    cubes: np.ndarray | None = None
    present: np.ndarray | None = None


class Controller(Protocol):
    """What the episode, the evaluation and its outputs read of a controller: every member."""

    name: str
    views: tuple[str, ...]  # cameras rendered for it every step; () renders nothing
    prediction: Prediction | None  # a learned model's prediction at the last call; None for the oracle
    checkpoint: str | None  # the weights it runs (None: the oracle)
    weights_sha256: str | None  # what those weights are, wherever they were saved
    training_run_id: str | None  # the MLflow run that trained them, where known
    model_version: str | None  # models:/NAME/VERSION when loaded as a registered model
    runtime: str | None  # what runs its network: "eager" PyTorch, "onnxruntime" (None: no network)
    calibration_deg: list[float]  # each camera's correction so far (clfnet.control.recalibrate); [] if none
    calibration_focal: list[float]  # each camera's fitted focal length over the config's; [] if none
    table_offset_m: float | None  # the table's height as measured so far (clfnet.control.table); None if not
    calibration_poses: np.ndarray | None  # (K, 6): where it asks to see the arm before each episode

    def reset(self) -> None:
        """Called as every episode starts: a controller that keeps state across steps (the fusion
        of cube estimates) forgets the last episode's there."""

    def __call__(self, obs: Observation) -> tuple[float, np.ndarray]:
        """V and dV/dtheta (6,) at the observed state: what the arm follows."""

    def lanes(self, k: int) -> list[Controller]:
        """``k`` copies of this controller for episodes stepped in lockstep: each with its own
        per-episode state (``reset``, ``prediction``, the fusion of cube estimates), the weights
        shared."""

    @staticmethod
    def answer(lanes: list[Controller], observations: list[Observation]) -> list[tuple[float, np.ndarray]]:
        """Each lane's ``(V, dV)`` for its observation, as its ``__call__`` would give it; a learned
        controller answers all of them in one batched network call."""


#: What an episode is sent for each observation it yields: the controller's V, dV (6,) and the
#: seconds of inference it cost (a lockstep worker's batched call, shared among its lanes).
Answer = tuple[float, np.ndarray, float]
