"""Where a study lives: Optuna's journal file or an RDB (PostgreSQL) with heartbeats, the dead
workers' trials, and the search space a study keeps."""

from __future__ import annotations

import os
import socket
from pathlib import Path

from clfnet.servers import database_error, engine_options
from clfnet.sweep.config import SweepConfig

RETRY_KEY = "retry_of"  # user attribute of a trial that runs a dead worker's parameters again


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


def worker_id() -> str:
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
