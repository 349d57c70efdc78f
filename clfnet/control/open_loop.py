"""The open-loop controller: the learned grasp head's estimate of the cubes from its first looks,
then the exact cLf of that fixed estimate without looking again (``clfnet robustness
--controller open-loop``). Beside the closed loop on the same scenes it measures what looking
again is worth."""

from __future__ import annotations

import numpy as np

from clfnet.control.controllers import LearnedController, LearnedWrapper
from clfnet.control.protocol import Prediction
from clfnet.lyapunov import cube_clf


class OpenLoopController(LearnedWrapper):
    """Looks ``frames`` times, then servoes blind: the learned grasp head's estimate of the cubes
    from the first ``frames`` observations (fused over them if ``learned`` fuses), then the exact
    cLf of that fixed estimate, rendering nothing more. Beside the closed loop on the same scenes
    it measures what looking again is worth (above all with a moving cube)."""

    def __init__(self, learned: LearnedController, frames: int = 1):
        if learned.head != "grasp" or learned.perception != "images":
            raise ValueError(
                f"the open-loop controller needs a grasp head that sees images, not {learned.name}"
            )
        if not (isinstance(frames, int) and frames >= 1):
            raise ValueError(f"the open-loop controller looks at least once, got frames={frames!r}")
        self.learned, self.frames = learned, frames
        self.name = f"open-loop-{learned.name}"
        self.checkpoint, self.weights_sha256 = learned.checkpoint, learned.weights_sha256
        self.training_run_id, self.model_version = learned.training_run_id, learned.model_version
        self.runtime = learned.runtime
        self.clf_scales = learned.module.clf_scales
        self.reset()

    def reset(self) -> None:
        self.seen, self.prediction = 0, None
        self.learned.reset()

    @property
    def views(self) -> tuple[str, ...]:
        return self.learned.views if self.seen < self.frames else ()

    def lanes(self, k: int) -> list[OpenLoopController]:
        return [OpenLoopController(learned, self.frames) for learned in self.learned.lanes(k)]

    @staticmethod
    def answer(lanes: list[OpenLoopController], observations) -> list[tuple[float, np.ndarray]]:
        calibrating = [obs.calibrating for obs in observations]  # a calibration pose is not a look
        looking = [i for i, lane in enumerate(lanes) if lane.seen < lane.frames or calibrating[i]]
        if looking:
            LearnedController.answer([lanes[i].learned for i in looking], [observations[i] for i in looking])
        answers = []
        for i, (lane, obs) in enumerate(zip(lanes, observations, strict=True)):
            if calibrating[i]:
                answers.append((0.0, np.zeros(6)))
                continue
            if i in looking:
                lane.seen += 1
                lane.prediction = lane.learned.prediction  # the estimate it keeps from here on
                answers.append((lane.prediction.V, lane.prediction.dV))
                continue
            fixed = lane.prediction
            r = cube_clf(obs.theta, fixed.cubes, fixed.present, **lane.clf_scales)
            lane.prediction = Prediction(float(r.V), r.dV.numpy(), fixed.cubes, fixed.present)
            answers.append((lane.prediction.V, lane.prediction.dV))
        return answers
