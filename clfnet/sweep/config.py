"""The sweep file: the training config every trial starts from, the search space, the sampler and
pruner, the per-trial budget and the objective (checked when it is read)."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field

from clfnet.config import build, load_yaml, merge

#: Objectives and the direction that is better.
OBJECTIVES = {
    "val/mse_dV": "minimize",
    "val/mse_V": "minimize",
    "val/cosine": "maximize",
    "val/descent_fraction": "maximize",
    "val/position_error_m": "minimize",  # the grasp head's target cube, metres
    "val/yaw_error_deg": "minimize",
    "closed_loop_reach": "maximize",
}


@dataclass(frozen=True)
class Param:
    low: float
    high: float
    log: bool = True


@dataclass(frozen=True)
class Rung:
    """One trial budget: epochs, training samples (None: all) and held-out episodes driven."""

    max_epochs: int
    episodes: int
    limit_train: int | None = None

    def below(self, other: Rung) -> bool:
        """No larger than ``other`` in any of the three and smaller in one: a step up the ladder."""
        inf = float("inf")
        mine = (self.max_epochs, inf if self.limit_train is None else self.limit_train, self.episodes)
        theirs = (other.max_epochs, inf if other.limit_train is None else other.limit_train, other.episodes)
        return all(a <= b for a, b in zip(mine, theirs, strict=True)) and mine != theirs

    def __str__(self) -> str:
        samples = "all" if self.limit_train is None else self.limit_train
        return f"{self.max_epochs} epochs on {samples} samples, {self.episodes} episodes"


@dataclass(frozen=True)
class SweepConfig:
    study: str = "clfnet-default"
    base_config: str = "configs/cpu.yaml"  # the training config each trial starts from
    objective: str = "val/mse_dV"
    trials: int = 20
    max_epochs: int = 5  # the per-trial budget ...
    limit_train: int | None = None  # ... in epochs and training samples (None: all)
    sampler: str = "tpe"  # tpe | random
    seed: int = 0
    pruner: str = "median"  # median | threshold | halving (with rungs) | none
    pruner_startup_trials: int = 3
    pruner_warmup_epochs: int = 1
    pruner_upper: float | None = None  # threshold pruner: prune when the objective is above this
    episodes: int | None = None  # closed_loop_reach: held-out episodes (seed 2) on the last checkpoint
    heartbeat_interval: int = 30  # RDB storage: seconds between a running trial's heartbeats ...
    grace_period: int = 120  # ... and without one before the trial is failed and retried
    space: dict[str, Param] = field(default_factory=dict)  # dotted training-config key -> range
    # Trial 0 of a new study is the base config's own values of the searched keys (Optuna's
    # enqueue_trial): the study's best is then never worse than the recipe at its budget.
    baseline: bool = True
    # Multi-fidelity (pruner: halving): the cheaper budgets a trial climbs, in order, before the
    # sweep's own (max_epochs, limit_train, episodes); at each rung it is trained afresh at that
    # budget and driven, and successive halving keeps the best 1/reduction_factor of the trials
    # that reached the rung by their closed-loop reach.
    rungs: tuple[Rung, ...] = ()
    reduction_factor: int = 3
    overrides: dict = field(default_factory=dict)  # training-config keys set in every trial
    root: str = "runs"

    def check(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(
                f"objective must be one of {', '.join(OBJECTIVES)} (never the weighted loss L, which "
                f"alpha, beta and gamma change), got {self.objective!r}"
            )
        if self.trials < 1 or self.max_epochs < 1:
            raise ValueError("trials and max_epochs must be at least 1")
        if not 0 < self.heartbeat_interval < self.grace_period:
            raise ValueError("need 0 < heartbeat_interval < grace_period (seconds)")
        if self.sampler not in ("tpe", "random") or self.pruner not in (
            "median",
            "threshold",
            "halving",
            "none",
        ):
            raise ValueError(f"unknown sampler {self.sampler!r} or pruner {self.pruner!r}")
        if (self.pruner == "halving") != bool(self.rungs):
            raise ValueError(
                "pruner halving goes with rungs (the cheaper budgets below the sweep's own), and rungs with it"
            )
        if self.pruner == "threshold" and self.pruner_upper is None:
            raise ValueError("the threshold pruner needs pruner_upper")
        if self.objective == "closed_loop_reach" and self.episodes is None:
            raise ValueError(
                "objective closed_loop_reach needs episodes: N, the held-out episodes each trial's model "
                "drives (at 20, one episode is 5 points of reach)"
            )
        if self.episodes is not None and self.episodes < 1:
            raise ValueError(f"episodes must be at least 1, got {self.episodes}")
        if self.rungs:
            if self.objective != "closed_loop_reach":
                raise ValueError("rungs are judged by the closed loop: they need objective closed_loop_reach")
            if self.reduction_factor < 2:
                raise ValueError(f"reduction_factor must be at least 2, got {self.reduction_factor}")
            ladder = [*self.rungs, self.budget()]
            for k, (low, high) in enumerate(zip(ladder, ladder[1:], strict=False)):
                if low.max_epochs < 1 or low.episodes < 1:
                    raise ValueError(f"rungs[{k}]: max_epochs and episodes must be at least 1")
                if not low.below(high):
                    top = "the sweep's own budget" if k + 1 == len(self.rungs) else f"rungs[{k + 1}]"
                    raise ValueError(
                        f"the rungs must climb to the sweep's own budget: rungs[{k}] ({low}) is not below "
                        f"{top} ({high})"
                    )
        if not self.space:
            raise ValueError("the sweep's space is empty: give at least one parameter range")
        for name, p in self.space.items():
            if not p.low < p.high:
                raise ValueError(f"space.{name}: low {p.low:g} is not below high {p.high:g}")
            if p.log and p.low <= 0:
                raise ValueError(
                    f"space.{name}: a log-uniform range needs low above 0, got {p.low:g} (log: false for a "
                    "range through 0)"
                )

    def budget(self, rung: int | None = None) -> Rung:
        """Rung ``rung``'s budget, or (None) the sweep's own: the top rung."""
        if rung is not None:
            return self.rungs[rung]
        return Rung(self.max_epochs, self.episodes or 0, self.limit_train)

    @property
    def direction(self) -> str:
        return OBJECTIVES[self.objective]


def load_sweep(path: str | os.PathLike, overrides: dict | None = None) -> SweepConfig:
    data = merge(load_yaml(path), overrides or {})
    space = data.pop("space", {}) or {}
    rungs = data.pop("rungs", []) or []
    if not isinstance(space, dict):
        raise ValueError(f"{path}: space must map config keys to {{low, high, log}}")
    if not isinstance(rungs, list) or not all(
        isinstance(r, dict) and {"max_epochs", "episodes"} <= set(r) for r in rungs
    ):
        raise ValueError(f"{path}: rungs must be a list of {{max_epochs, episodes, limit_train}}")
    config = build(SweepConfig, data)
    config = dataclasses.replace(
        config,
        space={k: build(Param, v, where=f"space.{k}") for k, v in space.items()},
        rungs=tuple(build(Rung, v, where=f"rungs[{k}]") for k, v in enumerate(rungs)),
    )
    config.check()
    return config
