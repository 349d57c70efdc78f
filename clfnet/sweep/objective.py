"""What one trial does: its training config, the fit with the pruner's callback, the objective
value, and its MLflow child run."""

from __future__ import annotations

import math

from clfnet.config import merge, parse_overrides
from clfnet.sweep.closed_loop import drive_trial
from clfnet.sweep.config import SweepConfig
from clfnet.sweep.storage import worker_id
from clfnet.tracking import Tracking


def trial_config(
    config: SweepConfig, params: dict, number: int, run_id: str, uri: str, rung: int | None = None
):
    """Trial ``number``'s training config at the budget of ``rung`` (None: the sweep's own)."""
    from clfnet.lit.config import load_config

    budget = config.budget(rung)
    overrides = merge(
        config.overrides,
        {
            "trainer": {"max_epochs": budget.max_epochs, "progress_bar": False},
            "run": {
                "name": f"{config.study}-trial{number:04d}" + ("" if rung is None else f"-rung{rung}"),
                "experiment": config.study,
                "fresh": True,
                "run_id": run_id,
                "register": False,  # a trial is a candidate, not a model to use
                "tracking_uri": uri,
                "root": config.root,
            },
        },
    )
    if budget.limit_train is not None:
        overrides = merge(overrides, {"data": {"limit_train": budget.limit_train}})
    overrides = merge(overrides, parse_overrides([f"{k}={v}" for k, v in params.items()]))
    return load_config(config.base_config, overrides)


def objective(trial, config: SweepConfig, tracking: Tracking, parent: str) -> float:
    import optuna
    from optuna_integration import PyTorchLightningPruningCallback

    from clfnet.lit.run import fit

    params = {k: trial.suggest_float(k, p.low, p.high, log=p.log) for k, p in config.space.items()}
    tags = {"optuna.study": config.study, "optuna.trial": str(trial.number)}
    run_id = tracking.start(config.study, f"trial-{trial.number:04d}", parent=parent, tags=tags)
    trial.set_user_attr("mlflow_run_id", run_id)
    trial.set_user_attr("worker", worker_id())
    state, value = "FAIL", None
    try:
        for rung in range(len(config.rungs)):  # the cheaper budgets first, pruned by their reach
            reach = rung_reach(trial, config, params, rung, tracking, run_id)
            trial.report(reach, step=config.reduction_factor**rung)
            if trial.should_prune():
                raise optuna.TrialPruned(f"rung {rung}: reach {reach:.2f}")
        train = trial_config(config, params, trial.number, run_id, tracking.uri)
        # The pruner compares per-epoch values in the study's direction: only a val/ objective has them.
        prunable = config.pruner != "none" and config.objective.startswith("val/")
        pruning = [PyTorchLightningPruningCallback(trial, monitor=config.objective)] if prunable else []
        result = fit(train, extra_callbacks=pruning)
        trial.set_user_attr("checkpoint", str(result.last_checkpoint))
        if config.objective == "closed_loop_reach":  # the scenes of --closed-loop, driven once
            summary = drive_trial(
                result.last_checkpoint, config.root, config.study, trial.number, config.episodes
            )
            value = summary["reach_rate"]
        else:
            value = result.metrics.get(config.objective)
        if value is None or not math.isfinite(value):
            raise RuntimeError(f"trial {trial.number}: objective {config.objective} is {value}")
        state = "COMPLETE"
        return value
    except BaseException as err:
        state = "PRUNED" if isinstance(err, optuna.TrialPruned) else "FAIL"
        raise
    finally:
        tracking.client.set_tag(run_id, "optuna.state", state)
        tracking.log(run_id, metrics={"objective": value})
        tracking.end(run_id, {"COMPLETE": "FINISHED", "PRUNED": "KILLED"}.get(state, "FAILED"))


def rung_reach(
    trial, config: SweepConfig, params: dict, rung: int, tracking: Tracking, trial_run: str
) -> float:
    """Trial ``trial`` trained afresh at ``rung``'s budget and driven in its episodes: the reach.
    Each rung is a child run of the trial's MLflow run, its episodes in their own folder."""
    from clfnet.lit.run import fit

    budget = config.budget(rung)
    tags = {"optuna.study": config.study, "optuna.trial": str(trial.number), "optuna.rung": str(rung)}
    with tracking.run(
        config.study, f"trial-{trial.number:04d}-rung{rung}", parent=trial_run, tags=tags
    ) as run_id:
        result = fit(trial_config(config, params, trial.number, run_id, tracking.uri, rung))
        summary = drive_trial(
            result.last_checkpoint, config.root, config.study, trial.number, budget.episodes, rung=rung
        )
        tracking.log(run_id, metrics={"closed_loop/reach_rate": summary["reach_rate"]})
    return summary["reach_rate"]
