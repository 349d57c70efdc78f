"""The worker loop: local worker processes take trials from one study until its budget is met,
and with heartbeats stay until every other worker's trial has ended."""

from __future__ import annotations

import dataclasses
import hashlib
import multiprocessing
import os
import signal
import time
from pathlib import Path

from clfnet.config import relative_to_cwd
from clfnet.sweep.config import SweepConfig
from clfnet.sweep.objective import objective, trial_config
from clfnet.sweep.report import parent_run, report
from clfnet.sweep.storage import (
    BASELINE_KEY,
    RETRY_KEY,
    check_space,
    default_storage,
    fail_dead_trials,
    open_storage,
    worker_id,
)
from clfnet.tracking import Tracking, resolve_tracking_uri


def sampler_seed(config: SweepConfig, shared: bool) -> int:
    """The sweep's seed for a study's only worker (a rerun draws the same trials); a worker of a
    study that others share (several processes, or an RDB that other machines may join) mixes in
    its own id: with one seed, every worker's sampler draws the same parameters (issue 25's first
    2-worker sweep ran each of its first trials twice)."""
    if not shared:
        return config.seed
    return int(hashlib.sha256(f"{config.seed}:{worker_id()}".encode()).hexdigest()[:8], 16)


def make_study(config: SweepConfig, storage, study_name: str, shared: bool = False):
    import optuna

    seed = sampler_seed(config, shared)
    sampler = (
        optuna.samplers.TPESampler(seed=seed, n_startup_trials=min(5, config.trials))
        if config.sampler == "tpe"
        else optuna.samplers.RandomSampler(seed=seed)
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
    elif config.pruner == "halving":  # rung k reports at step reduction_factor**k (objective.py)
        pruner = optuna.pruners.SuccessiveHalvingPruner(
            min_resource=1, reduction_factor=config.reduction_factor, min_early_stopping_rate=0
        )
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


def counted_trials(study) -> int:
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


def run_worker(
    config: SweepConfig, storage_url: str, study_name: str, uri: str, threads: int = 0, shared: bool = False
) -> None:
    """One worker process: trials until the study has ``config.trials`` of them. With heartbeats
    (RDB storage) it then stays until the other workers' trials end, so that the trial of a worker
    that died is failed after the grace period and retried here. ``shared``: other workers draw
    from the study too (see :func:`sampler_seed`)."""
    import optuna
    import torch
    from optuna.trial import TrialState

    if threads:
        torch.set_num_threads(threads)
    tracking = Tracking(uri)
    heartbeat = (config.heartbeat_interval, config.grace_period)
    storage = open_storage(storage_url, heartbeat, on_fail=lambda _, trial: _end_lost_trial(tracking, trial))
    study = make_study(config, storage, study_name, shared=shared or "://" in storage_url)
    for number in fail_dead_trials(study, storage):
        _end_lost_trial(tracking, study.trials[number])
    parent = parent_run(study, config, tracking)

    def stop_at_budget(study, _trial):
        if counted_trials(study) >= config.trials:
            study.stop()

    while True:
        if counted_trials(study) < config.trials:
            study.optimize(
                lambda trial: objective(trial, config, tracking, parent),
                callbacks=[stop_at_budget],
                catch=(Exception,),
                gc_after_trial=True,
            )
        if "://" not in storage_url:
            return
        if not study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            if counted_trials(study) >= config.trials:
                return
            continue
        time.sleep(config.heartbeat_interval)
        optuna.storages.fail_stale_trials(study)


def baseline_params(config: SweepConfig) -> dict[str, float]:
    """The base config's own values of the searched keys: trial 0 of a new study (``baseline``).
    Each must be a number inside its range, or the sweep is refused."""
    train = trial_config(config, {}, 0, "", "")
    params = {}
    for key, p in config.space.items():
        value = train
        for part in key.split("."):
            value = getattr(value, part)
        if isinstance(value, bool) or not isinstance(value, int | float) or not p.low <= value <= p.high:
            raise ValueError(
                f"the sweep's first trial is its base config's values, and its {key} = {value!r} is "
                f"outside space.{key} {p.low:g}..{p.high:g}: widen the range, or baseline: false"
            )
        params[key] = float(value)
    return params


def sweep_estimate(config, study, workers: int) -> str:
    """The line ``clfnet sweep`` prints before it starts: the trials left and how long they take.
    From the mean duration of the study's finished trials where it has some (their workers side
    by side), else timed now: an epoch of the baseline trial's config at the sweep's budget and,
    for the closed-loop objective, an episode at most, the trials one after another on these cores."""
    import numpy as np
    from optuna.trial import TrialState

    from clfnet.compare.estimate import _duration, seconds_per_episode, seconds_per_epoch
    from clfnet.control.episode import EpisodeConfig
    from clfnet.data.store import config_of, open_store

    left = max(config.trials - counted_trials(study), 0)
    if not left:
        return f"sweep {study.study_name}: its {config.trials} trials are done: reporting"
    done = [
        (t.datetime_complete - t.datetime_start).total_seconds()
        for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED))
        if t.datetime_start and t.datetime_complete
    ]
    if done:
        total = float(np.mean(done)) * left / workers
        how = f"at the mean of its {len(done)} finished trials, {_duration(float(np.mean(done)))}"
    else:  # every rung of every trial, none pruned: at most
        per_trial, episode = 0.0, None
        for rung in [*range(len(config.rungs)), None]:
            cfg, budget = trial_config(config, {}, 0, "", "", rung), config.budget(rung)
            epoch = seconds_per_epoch(cfg)
            per_trial += epoch * budget.max_epochs
            if config.objective == "closed_loop_reach":
                if episode is None:
                    episode = seconds_per_episode(
                        cfg, config_of(open_store(cfg.data.path)), EpisodeConfig(), 1
                    )
                per_trial += episode * budget.episodes
        how = f"an epoch {_duration(epoch)} timed now" + (
            f", an episode at most {episode:.1f} s" if episode is not None else ""
        )
        if config.rungs:
            how += f"; every trial up all {len(config.rungs) + 1} rungs, none pruned"
        total = per_trial * left
    return (
        f"sweep {study.study_name}: {left} of {config.trials} trials to run, about {_duration(total)} "
        f"on {workers} worker(s) ({how})"
    )


def check_base_config(config: SweepConfig) -> None:
    """Every searched key is one of the base config's, of a type that takes the range's values: a
    trial at each range's low end builds, and the baseline trial is inside the space (before
    anything is made in the study's storage)."""
    from clfnet.config import ConfigError

    try:
        trial_config(config, {k: p.low for k, p in config.space.items()}, 0, "", "")
    except ConfigError as err:
        raise ValueError(
            f"the sweep's space does not fit its base_config {relative_to_cwd(config.base_config)}: {err}"
        ) from None
    if config.baseline:
        baseline_params(config)


def sweep(
    config: SweepConfig,
    workers: int = 1,
    storage: str | None = None,
    study_name: str | None = None,
    tracking_uri: str | None = None,
    say=None,
) -> dict:
    """Run (or resume) the study with ``workers`` local processes; returns its summary. ``say``
    (``print``, say): given the line of how long the trials left will take, before they start."""
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if not Path(config.base_config).is_file():
        raise ValueError(f"the sweep's base_config does not exist: {relative_to_cwd(config.base_config)}")
    check_base_config(config)
    tracking = Tracking(resolve_tracking_uri(tracking_uri, config.root))
    uri = tracking.uri
    storage_url = storage or default_storage(config)
    name = study_name or config.study
    config = dataclasses.replace(config, study=name)
    # The study and its parent run are made here once, before the workers race for them.
    study = make_study(config, open_storage(storage_url), name)
    check_space(study, config)
    if config.baseline and not study.get_trials(deepcopy=False):  # a new study: never on resume
        study.enqueue_trial(baseline_params(config), user_attrs={BASELINE_KEY: True})
    parent_run(study, config, tracking)
    if say is not None:
        say(sweep_estimate(config, study, workers))
    if workers == 1:
        run_worker(config, storage_url, name, uri)
    else:
        threads = max(1, (os.cpu_count() or 1) // workers)
        ctx = multiprocessing.get_context("spawn")
        procs = [
            ctx.Process(target=run_worker, args=(config, storage_url, name, uri, threads, True))
            for _ in range(workers)
        ]
        for p in procs:
            p.start()
        # A `kill` of this process alone stops its workers too: they would otherwise go on, orphaned,
        # writing to a study nobody watches (seen when a sweep was restarted over its runs folder).
        previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
        try:
            for p in procs:
                p.join()
        except KeyboardInterrupt:
            for p in procs:
                p.terminate()
            for p in procs:
                p.join(30)
            raise
        finally:
            signal.signal(signal.SIGTERM, previous)
    return report(config, storage_url, name, uri)
