"""Optuna sweeps over the loss weights, dtheta and the learning rate (``clfnet sweep``, ``make sweep``).

A sweep file (``sweeps/default.yaml``) names the training config every trial starts from, the
search space, the sampler, the pruner, the per-trial budget and the objective. The objective is
a metric that means the same in every trial (validation gradient MSE by default, the gradient
cosine, or closed-loop reach), never the weighted loss L that alpha, beta and gamma change.

Storage: Optuna's journal file by default (``runs/optuna/journal.log``; safe for several worker
processes on one machine or on a shared file system), or any RDB URL for workers on many
machines (PostgreSQL: ``pip install 'clfnet[postgres]'``), with heartbeats so that a killed
worker's trial is failed after the grace period and retried once by a surviving worker. With the
journal file a worker that starts fails the trials of dead worker processes on its own host
and retries them once. Rerunning the same command resumes the study up to its trial budget; a
failed trial that was retried does not count against the budget, its retry does.

Tracking: one MLflow parent run per study, one child run per trial (params, objective, Optuna
state and trial number); the child's run id is the trial's ``mlflow_run_id`` user attribute.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import socket
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from clfnet.config import build, load_yaml, merge, parse_overrides, relative_to_cwd
from clfnet.servers import database_error, engine_options, shown
from clfnet.tracking import Tracking, resolve_tracking_uri

#: Objectives and the direction that is better.
OBJECTIVES = {
    "val/mse_dV": "minimize",
    "val/mse_V": "minimize",
    "val/cosine": "maximize",
    "val/descent_fraction": "maximize",
    "closed_loop_reach": "maximize",
}
RETRY_KEY = "retry_of"


@dataclass(frozen=True)
class Param:
    low: float
    high: float
    log: bool = True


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
    pruner: str = "median"  # median | threshold | none
    pruner_startup_trials: int = 3
    pruner_warmup_epochs: int = 1
    pruner_upper: float | None = None  # threshold pruner: prune when the objective is above this
    episodes: int = 20  # closed-loop objective: held-out episodes on the best checkpoint
    heartbeat_interval: int = 30  # RDB storage: seconds between a running trial's heartbeats ...
    grace_period: int = 120  # ... and without one before the trial is failed and retried
    space: dict[str, Param] = field(default_factory=dict)  # dotted training-config key -> range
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
        if self.sampler not in ("tpe", "random") or self.pruner not in ("median", "threshold", "none"):
            raise ValueError(f"unknown sampler {self.sampler!r} or pruner {self.pruner!r}")
        if self.pruner == "threshold" and self.pruner_upper is None:
            raise ValueError("the threshold pruner needs pruner_upper")
        if not self.space:
            raise ValueError("the sweep's space is empty: give at least one parameter range")
        for name, p in self.space.items():
            if not (p.low < p.high) or (p.log and p.low <= 0):
                raise ValueError(f"space.{name}: need 0 < low < high for a log range, low < high otherwise")

    @property
    def direction(self) -> str:
        return OBJECTIVES[self.objective]


def load_sweep(path: str | os.PathLike, overrides: dict | None = None) -> SweepConfig:
    data = merge(load_yaml(path), overrides or {})
    space = data.pop("space", {}) or {}
    if not isinstance(space, dict):
        raise ValueError(f"{path}: space must map config keys to {{low, high, log}}")
    config = build(SweepConfig, data)
    config = dataclasses.replace(
        config, space={k: build(Param, v, where=f"space.{k}") for k, v in space.items()}
    )
    config.check()
    return config


# --- storage -----------------------------------------------------------------------------------
def default_storage(config: SweepConfig) -> str:
    return str(Path(config.root) / "optuna" / "journal.log")


def open_storage(url: str, heartbeat: tuple[int, int] = (30, 120), on_fail=None):
    """A journal file path (the default) or an RDB URL with heartbeats: ``heartbeat`` is (interval,
    grace period) in seconds. A trial without a heartbeat for the grace period is failed and retried
    once; ``on_fail(study, trial)`` is then called too."""
    import warnings

    import optuna
    from optuna.storages import JournalStorage, RDBStorage, RetryHeartbeatStaleTrialCallback
    from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock

    if "://" in url:
        import sqlalchemy.exc

        warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)  # heartbeats
        retry = RetryHeartbeatStaleTrialCallback(max_retry=1)

        def failed(study, trial):
            retry(study, trial)
            if on_fail is not None:
                on_fail(study, trial)

        try:
            return RDBStorage(
                url,
                engine_kwargs=engine_options(url),
                heartbeat_interval=heartbeat[0],
                grace_period=heartbeat[1],
                heartbeat_stale_trial_callback=failed,
            )
        except (ImportError, sqlalchemy.exc.SQLAlchemyError, optuna.exceptions.StorageInternalError) as err:
            raise database_error(url, err, "the Optuna storage") from None
    path = Path(url)
    path.parent.mkdir(parents=True, exist_ok=True)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return JournalStorage(JournalFileBackend(str(path), lock_obj=JournalFileOpenLock(str(path))))


def _worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _alive(worker: str) -> bool:
    host, _, pid = worker.rpartition(":")
    if host != socket.gethostname():
        return True  # another machine's worker: its own heartbeat (RDB) decides
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError):
        return True
    return True


def fail_dead_trials(study, storage) -> list[int]:
    """Journal storage has no heartbeat: fail the RUNNING trials of dead workers on this host and
    enqueue each one's parameters again (once)."""
    from optuna.trial import TrialState

    failed = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        worker = t.user_attrs.get("worker")
        if worker and not _alive(worker):
            storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
            failed.append(t.number)
            if RETRY_KEY not in t.user_attrs and t.params:
                study.enqueue_trial(t.params, user_attrs={RETRY_KEY: t.number})
    return failed


def check_space(study, config: SweepConfig) -> None:
    """A study keeps the search space and objective it was made with: a sweep file that asks for
    others under the same study name is refused, instead of mixing two searches in one study."""
    made = {
        "objective": config.objective,
        "space": {k: [p.low, p.high, p.log] for k, p in sorted(config.space.items())},
    }
    found = study.user_attrs.get("clfnet.search")
    if found is None:
        study.set_user_attr("clfnet.search", made)
    elif found != made:

        def brief(search):
            ranges = ", ".join(
                f"{k} {lo:g}..{hi:g}{' log' if log else ''}" for k, (lo, hi, log) in search["space"].items()
            )
            return f"{search['objective']} over {ranges}"

        raise ValueError(
            f"study {study.study_name} exists with another search space ({brief(found)}; this sweep "
            f"asks for {brief(made)}): give another --study name, or the sweep file it was made with"
        )


# --- tracking ------------------------------------------------------------------------------------
def parent_run(study, config: SweepConfig, tracking: Tracking) -> str:
    """The study's MLflow parent run: made once, found again through a study user attribute."""
    run_id = study.user_attrs.get("mlflow_parent_run_id")
    if run_id:
        return run_id
    run_id = tracking.start(config.study, f"sweep-{config.study}", tags={"optuna.study": config.study})
    params = {
        "objective": config.objective,
        "direction": config.direction,
        "trials": config.trials,
        "max_epochs": config.max_epochs,
        "limit_train": config.limit_train,
        "sampler": config.sampler,
        "pruner": config.pruner,
        "base_config": config.base_config,
        **{f"space.{k}": f"{p.low}..{p.high}{' log' if p.log else ''}" for k, p in config.space.items()},
    }
    tracking.log(run_id, params=params)
    study.set_user_attr("mlflow_parent_run_id", run_id)
    return run_id


# --- the objective -------------------------------------------------------------------------------
def trial_config(config: SweepConfig, params: dict, number: int, run_id: str, uri: str):
    from clfnet.lit.config import load_config

    overrides = merge(
        config.overrides,
        {
            "trainer": {"max_epochs": config.max_epochs, "progress_bar": False},
            "run": {
                "name": f"{config.study}-trial{number:04d}",
                "experiment": config.study,
                "fresh": True,
                "run_id": run_id,
                "tracking_uri": uri,
                "root": config.root,
            },
        },
    )
    if config.limit_train is not None:
        overrides = merge(overrides, {"data": {"limit_train": config.limit_train}})
    overrides = merge(overrides, parse_overrides([f"{k}={v}" for k, v in params.items()]))
    return load_config(config.base_config, overrides)


def closed_loop_reach(checkpoint: str, episodes: int, out_dir: Path) -> float:
    from clfnet.control.controllers import LearnedController
    from clfnet.control.evaluate import evaluate

    controller = LearnedController.load(checkpoint)
    summary = evaluate(
        controller, controller.dataset, episodes=episodes, out_dir=out_dir, record=0, progress=False
    )
    return summary["reach_rate"]


def objective(trial, config: SweepConfig, tracking: Tracking, parent: str) -> float:
    import optuna
    from optuna_integration import PyTorchLightningPruningCallback

    from clfnet.lit.run import fit

    params = {k: trial.suggest_float(k, p.low, p.high, log=p.log) for k, p in config.space.items()}
    tags = {"optuna.study": config.study, "optuna.trial": str(trial.number)}
    run_id = tracking.start(config.study, f"trial-{trial.number:04d}", parent=parent, tags=tags)
    trial.set_user_attr("mlflow_run_id", run_id)
    trial.set_user_attr("worker", _worker_id())
    state, value = "FAIL", None
    try:
        train = trial_config(config, params, trial.number, run_id, tracking.uri)
        # The pruner compares per-epoch values in the study's direction: only a val/ objective has them.
        prunable = config.pruner != "none" and config.objective.startswith("val/")
        pruning = [PyTorchLightningPruningCallback(trial, monitor=config.objective)] if prunable else []
        result = fit(train, extra_callbacks=pruning)
        if config.objective == "closed_loop_reach":
            checkpoint = result.best_checkpoint or result.last_checkpoint
            with tempfile.TemporaryDirectory() as tmp:
                value = closed_loop_reach(checkpoint, config.episodes, Path(tmp))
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


def make_study(config: SweepConfig, storage, study_name: str):
    import optuna

    sampler = (
        optuna.samplers.TPESampler(seed=config.seed, n_startup_trials=min(5, config.trials))
        if config.sampler == "tpe"
        else optuna.samplers.RandomSampler(seed=config.seed)
    )
    if config.pruner == "median":
        pruner = optuna.pruners.MedianPruner(config.pruner_startup_trials, config.pruner_warmup_epochs)
    elif config.pruner == "threshold":
        bound = (
            {"upper": config.pruner_upper}
            if config.direction == "minimize"
            else {"lower": config.pruner_upper}
        )
        pruner = optuna.pruners.ThresholdPruner(**bound)
    else:
        pruner = optuna.pruners.NopPruner()
    return optuna.create_study(
        storage=storage,
        study_name=study_name,
        direction=config.direction,
        sampler=sampler,
        pruner=pruner,
        load_if_exists=True,
    )


def _counted(study) -> int:
    """Trials that count against the budget: every finished or running one, except a failure that
    was retried (its retry counts instead)."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    retried = {t.user_attrs.get(RETRY_KEY, t.system_attrs.get("failed_trial")) for t in trials}
    counted = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)
    return sum(t.state in counted or (t.state == TrialState.FAIL and t.number not in retried) for t in trials)


def _end_lost_trial(tracking: Tracking, trial) -> None:
    """The MLflow run of a trial whose worker died ends FAILED."""
    run_id = trial.user_attrs.get("mlflow_run_id")
    if run_id:
        tracking.client.set_tag(run_id, "optuna.state", "FAIL")
        tracking.end(run_id, "FAILED")


def run_worker(config: SweepConfig, storage_url: str, study_name: str, uri: str, threads: int = 0) -> None:
    """One worker process: trials until the study has ``config.trials`` of them. With heartbeats
    (RDB storage) it then stays until the other workers' trials end, so that the trial of a worker
    that died is failed after the grace period and retried here."""
    import optuna
    import torch
    from optuna.trial import TrialState

    if threads:
        torch.set_num_threads(threads)
    tracking = Tracking(uri)
    heartbeat = (config.heartbeat_interval, config.grace_period)
    storage = open_storage(storage_url, heartbeat, on_fail=lambda _, trial: _end_lost_trial(tracking, trial))
    study = make_study(config, storage, study_name)
    for number in fail_dead_trials(study, storage):
        _end_lost_trial(tracking, study.trials[number])
    parent = parent_run(study, config, tracking)

    def stop_at_budget(study, _trial):
        if _counted(study) >= config.trials:
            study.stop()

    while True:
        if _counted(study) < config.trials:
            study.optimize(
                lambda trial: objective(trial, config, tracking, parent),
                callbacks=[stop_at_budget],
                catch=(Exception,),
                gc_after_trial=True,
            )
        if "://" not in storage_url:
            return
        if not study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            if _counted(study) >= config.trials:
                return
            continue
        time.sleep(config.heartbeat_interval)
        optuna.storages.fail_stale_trials(study)


def sweep(
    config: SweepConfig,
    workers: int = 1,
    storage: str | None = None,
    study_name: str | None = None,
    tracking_uri: str | None = None,
) -> dict:
    """Run (or resume) the study with ``workers`` local processes; returns its summary."""
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if not Path(config.base_config).is_file():
        raise ValueError(f"the sweep's base_config does not exist: {relative_to_cwd(config.base_config)}")
    tracking = Tracking(resolve_tracking_uri(tracking_uri, config.root))
    uri = tracking.uri
    storage_url = storage or default_storage(config)
    name = study_name or config.study
    config = dataclasses.replace(config, study=name)
    # The study and its parent run are made here once, before the workers race for them.
    study = make_study(config, open_storage(storage_url), name)
    check_space(study, config)
    parent_run(study, config, tracking)
    if workers == 1:
        run_worker(config, storage_url, name, uri)
    else:
        threads = max(1, (os.cpu_count() or 1) // workers)
        ctx = multiprocessing.get_context("spawn")
        procs = [
            ctx.Process(target=run_worker, args=(config, storage_url, name, uri, threads))
            for _ in range(workers)
        ]
        for p in procs:
            p.start()
        try:
            for p in procs:
                p.join()
        except KeyboardInterrupt:
            for p in procs:
                p.terminate()
            raise
    return report(config, storage_url, name, uri)


def sweep_markdown(summary: dict, importance_rows: list[str]) -> str:
    """The parent run's ``report.md``: the study, its trials by state, the best trial, importances."""
    states = ", ".join(f"{n} {state.lower()}" for state, n in summary["trials"].items() if n)
    lines = [
        f"# Sweep {summary['study']}",
        "",
        f"Objective `{summary['objective']}` ({summary['direction']}); "
        f"trials: {states}; storage `{summary['storage']}`.",
        "",
    ]
    if "best_value" in summary:
        lines += [
            f"Best: {summary['best_value']:.4g} (trial {summary['best_trial']}, MLflow run "
            f"{summary['best_mlflow_run_id']}).",
            "",
            "| parameter | best value |",
            "|---|---|",
        ]
        lines += [f"| {k} | {v:.4g} |" for k, v in summary["best_params"].items()]
    else:
        lines.append("No trial completed: see the failed trials' runs.")
    lines += [
        "",
        "## Parameter importance (fANOVA)",
        "",
        *importance_rows,
        "",
        "`history.png`: the objective per trial; `importance.png`: the importances; `trials.csv`: every trial.",
    ]
    return "\n".join(lines) + "\n"


def report(config: SweepConfig, storage_url: str, name: str, uri: str) -> dict:
    """Best params, parameter importances and the optimisation history, logged to the parent run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.trial import TrialState

    study = optuna.load_study(study_name=name, storage=open_storage(storage_url))
    trials = study.get_trials(deepcopy=False)
    counts = {s.name: sum(t.state == s for t in trials) for s in TrialState}
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    summary = {
        "study": name,
        "storage": shown(storage_url),
        "objective": config.objective,
        "direction": config.direction,
        "trials": counts,
    }
    if complete:
        summary["best_value"] = study.best_value
        summary["best_params"] = study.best_params
        summary["best_trial"] = study.best_trial.number
        summary["best_mlflow_run_id"] = study.best_trial.user_attrs.get("mlflow_run_id")
    importance = {}
    if len(complete) >= 2:
        try:
            importance = optuna.importance.get_param_importances(study)
        except (RuntimeError, ValueError) as err:  # too few distinct values
            summary["importance_error"] = str(err)
    summary["importance"] = importance
    tracking = Tracking(uri)
    parent = study.user_attrs.get("mlflow_parent_run_id")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        (out / "best_params.json").write_text(json.dumps(summary, indent=2))
        rows = ["| parameter | importance |", "|---|---|"] + [
            f"| {k} | {v:.3f} |" for k, v in importance.items()
        ]
        (out / "importance.md").write_text("\n".join(rows) + "\n")
        (out / "report.md").write_text(sweep_markdown(summary, rows))  # what the MLflow UI shows first
        study.trials_dataframe().to_csv(out / "trials.csv", index=False)
        plots = {"history.png": optuna.visualization.matplotlib.plot_optimization_history}
        if importance:
            plots["importance.png"] = optuna.visualization.matplotlib.plot_param_importances
        for name, plot in plots.items() if complete else ():
            ax = plot(study)
            ax.figure.tight_layout()
            ax.figure.savefig(out / name, dpi=110)
            plt.close(ax.figure)
        if parent:
            tracking.client.log_artifacts(parent, str(out))
            metrics = {f"trials_{state.lower()}": n for state, n in counts.items()}
            metrics["best_value"] = study.best_value if complete else None
            tracking.log(parent, metrics=metrics)
    summary["mlflow_parent_run_id"] = parent
    return summary
