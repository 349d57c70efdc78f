"""An exponential moving average of the weights (``trainer.ema_decay``).

The recipe trains at a constant learning rate for three epochs, so its last weights are one draw
from the steps' noise: two trainings that differ only in their seed reached 93% and 86% of the
same scenes (docs/results.md, "the yardstick"). An average over the last few hundred steps is the
usual answer. Lightning's :class:`~lightning.pytorch.callbacks.WeightAveraging` keeps the average
beside the module, swaps it in for every validation, copies it into the module when the fit ends,
and saves it as each checkpoint's ``state_dict`` (the trained weights go to
``current_model_state``, from which a resumed fit continues). So everything that reads a
checkpoint (``clfnet evaluate``, the export, the registry) gets the average without knowing it.
"""

from __future__ import annotations

from lightning.pytorch.callbacks import WeightAveraging


def ema_weight(decay: float, averaged_steps: int) -> float:
    """The weight of the newest step in the average after ``averaged_steps`` earlier ones: the
    plain mean's ``1 / (n + 1)`` until the window of ``1 / (1 - decay)`` steps is full, then the
    EMA's ``1 - decay``. The first steps (a network far from its trained weights) thus never
    dominate the average, as an EMA started from the initial weights would let them for its first
    window."""
    return max(1.0 - decay, 1.0 / (averaged_steps + 1.0))


class WeightEMA(WeightAveraging):
    """The moving average of the module's parameters and buffers (the trunk's batch-norm
    statistics included), updated after every optimizer step."""

    def __init__(self, decay: float):
        def average(averaged, current, averaged_steps):
            return averaged + (current - averaged) * ema_weight(decay, int(averaged_steps))

        super().__init__(avg_fn=average)
        self.decay = decay
