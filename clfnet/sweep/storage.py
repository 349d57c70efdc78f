"""Where a study lives: Optuna's journal file or an RDB (PostgreSQL) with heartbeats, the dead
workers' trials, and the search space a study keeps."""

from __future__ import annotations

import functools
import os
import socket
import sys
import threading
import time
from pathlib import Path

from clfnet.servers import database_error, engine_options, shown
from clfnet.sweep.config import SweepConfig

RETRY_KEY = "retry_of"  # user attribute of a trial that runs a dead worker's parameters again
BASELINE_KEY = "baseline"  # user attribute of the trial of the base config's own values

#: How long a study's call waits for its database to answer again (a restarted or failed-over
#: server) before its error stands: within the heartbeat's grace period, so that no live trial is
#: taken for a dead worker's while the database was away.
RECONNECT_SECONDS = 60.0


def lost_connection(err: BaseException) -> bool:
    """Whether ``err`` (Optuna's StorageInternalError or SQLAlchemy's own) is the database not
    answering (a restart, a dropped connection), which a later call may not meet again, rather
    than a refused statement, which every retry would meet."""
    import sqlalchemy.exc

    seen = 0
    while err is not None and seen < 8:
        if isinstance(err, sqlalchemy.exc.OperationalError | sqlalchemy.exc.InterfaceError) or (
            isinstance(err, sqlalchemy.exc.DBAPIError) and err.connection_invalidated
        ):
            return True
        err, seen = err.__cause__ or err.__context__, seen + 1
    return False


_calls = threading.local()  # the outermost storage call of a thread retries, the calls it makes do not


def _reconnecting(method):
    @functools.wraps(method)
    def call(self, *args, **kwargs):
        if getattr(_calls, "depth", 0):
            return method(self, *args, **kwargs)
        lost, delay = None, 0.25
        _calls.depth = 1
        try:
            while True:
                try:
                    result = method(self, *args, **kwargs)
                except Exception as err:
                    now = time.monotonic()
                    if not lost_connection(err) or (
                        lost is not None and now - lost + delay > self.reconnect_seconds
                    ):
                        raise
                    if lost is None:
                        lost = now
                        reason = str(getattr(err.__cause__, "orig", None) or err).strip().splitlines()[0]
                        print(
                            f"clfnet sweep: the study's database {shown(self.url)} does not answer ({reason}); "
                            f"retrying for up to {self.reconnect_seconds:.0f} s",
                            file=sys.stderr,
                            flush=True,
                        )
                    time.sleep(delay)
                    delay = min(2 * delay, 4.0)
                    continue
                if lost is not None:
                    print(
                        f"clfnet sweep: the study's database answers again after {time.monotonic() - lost:.1f} s "
                        f"({method.__name__})",
                        file=sys.stderr,
                        flush=True,
                    )
                return result
        finally:
            _calls.depth = 0

    return call


@functools.cache
def _reconnecting_storage():
    """Optuna's RDBStorage whose every call, when the database stops answering, waits for it (up to
    ``reconnect_seconds``) and runs again on a new connection (the pool's pre-ping drops the dead
    ones). A call that failed in a transaction was rolled back, so running it again adds nothing twice
    (but for a commit whose answer the restart cut off: then a trial may be made twice, and the
    extra one, with no heartbeat, is failed after the grace period)."""
    from optuna.storages import BaseStorage, RDBStorage

    names = {
        name
        for name in dir(BaseStorage)
        if not name.startswith("__") and callable(getattr(BaseStorage, name))
    } | {  # the heartbeat's, and those Optuna's cache in front of every RDB storage calls
        "record_heartbeat",
        "_get_stale_trial_ids",
        "get_heartbeat_interval",
        "get_heartbeat_stale_trial_callback",
        "_create_new_trial",
        "_set_trial_param",
        "_get_best_trial_id",
        "_get_trials",
    }

    def __init__(self, *args, **kwargs):
        """Opening does not wait: a database that is not there is an error now."""
        _calls.depth = getattr(_calls, "depth", 0) + 1
        try:
            RDBStorage.__init__(self, *args, **kwargs)
        finally:
            _calls.depth -= 1

    namespace = {"reconnect_seconds": RECONNECT_SECONDS, "__init__": __init__, "__module__": __name__}
    namespace |= {
        name: _reconnecting(getattr(RDBStorage, name)) for name in names if hasattr(RDBStorage, name)
    }
    return type("ReconnectingRDBStorage", (RDBStorage,), namespace)


def default_storage(config: SweepConfig) -> str:
    return str(Path(config.root) / "optuna" / "journal.log")


def open_storage(url: str, heartbeat: tuple[int, int] = (30, 120), on_fail=None):
    """A journal file path (the default) or an RDB URL with heartbeats: ``heartbeat`` is (interval,
    grace period) in seconds. A trial without a heartbeat for the grace period is failed and retried
    once; ``on_fail(study, trial)`` is then called too. An RDB that stops answering is waited for
    (:data:`RECONNECT_SECONDS`) by every call."""
    import warnings

    import optuna
    from optuna.storages import JournalStorage, RetryHeartbeatStaleTrialCallback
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
            return _reconnecting_storage()(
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
