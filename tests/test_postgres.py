"""Optuna sweeps on a real PostgreSQL server (issue 14): two workers on one study, a worker killed
in the middle of a trial, the server restarted in the middle of both workers' trials (issue 25),
and the bad inputs a lab meets first (a database that does not answer, a wrong password, a study
name taken by another search, no driver)."""

import functools
import os
import signal
import socket
import subprocess
import sys
import time

import optuna
import pytest
from browser import free_port
from cli import clfnet as forked
from cli import start
from helpers import write_sweep
from mlflow import MlflowClient
from optuna.trial import TrialState

from clfnet.sweep import load_sweep
from clfnet.sweep.storage import check_space, open_storage
from clfnet.sweep.workers import make_study

pytestmark = pytest.mark.slow
HOST = socket.gethostname()


def clfnet(*args, timeout=600):  # forked from preloaded modules (tests/cli.py)
    return forked(*args, timeout=timeout)


@functools.cache
def storage_of(url):
    """One storage (one connection pool) per database: the tests poll, and an engine per poll would
    leave its connections open until PostgreSQL refuses more (max_connections)."""
    return open_storage(url)


def trials_of(url, name="tiny"):
    return optuna.load_study(study_name=name, storage=storage_of(url)).get_trials()


def test_two_workers_share_one_postgresql_study_through_a_server_restart_and_a_rerun_resumes_it(
    postgres, pg_database, tiny_store, tmp_path
):
    # Every epoch writes its value (a pruner that never prunes: it waits for 100 trials first), and
    # the heartbeat every second: the restart meets both the trials' and the heartbeats' calls.
    path = write_sweep(
        tmp_path,
        tiny_store,
        trials=4,
        max_epochs=4,
        pruner="median",
        pruner_startup_trials=100,
        heartbeat_interval=1,
        grace_period=30,
    )
    sweep = ["sweep", "--config", str(path), "--storage", pg_database]
    storage_of(pg_database)  # Optuna's tables, made once here
    workers = start(*sweep, "--workers", "2")  # forked (tests/cli.py); its workers are spawned

    def running():
        try:
            return [t for t in trials_of(pg_database) if t.state == TrialState.RUNNING]
        except KeyError:  # the study is not made yet
            return []

    deadline = time.time() + 240
    while len(running()) < 2 and time.time() < deadline and workers.poll() is None:
        time.sleep(0.2)
    during = running()
    assert len(during) == 2, "both workers never had a trial running at once"
    postgres.restart(down=5)  # pg_ctl -m fast: both workers' connections are cut mid-trial, for 5 s
    stdout, stderr = workers.communicate(timeout=600)
    assert workers.returncode == 0, stderr[-3000:]
    assert "clfnet-test-password" not in stdout + stderr  # the storage is shown without its password
    assert "Traceback" not in stderr, stderr[-3000:]  # no thread died (the heartbeat's, say)
    assert "does not answer" in stderr and "answers again after" in stderr  # noticed, and waited out
    stalls = [
        float(s.split("answers again after ")[1].split(" s")[0])
        for s in stderr.splitlines()
        if "again after" in s
    ]
    print(f"\nrestarted server: the workers' calls waited {min(stalls):.1f}-{max(stalls):.1f} s")
    assert max(stalls) < 30  # well inside the retry budget and the grace period

    trials = trials_of(pg_database)
    assert sorted(t.number for t in trials) == [0, 1, 2, 3]  # the budget: none made twice, none lost
    assert {t.state for t in trials} == {TrialState.COMPLETE}  # the cut trials finished where they were
    assert {t.number for t in during} <= {t.number for t in trials}
    assert len({t.user_attrs["worker"] for t in trials}) == 2  # both processes took trials
    assert len({tuple(t.params.values()) for t in trials}) == 4  # each worker's sampler draws its own
    client = MlflowClient(f"sqlite:///{tmp_path}/runs/mlflow.db")
    assert {client.get_run(t.user_attrs["mlflow_run_id"]).info.status for t in trials} == {"FINISHED"}

    again = clfnet(*sweep)
    assert again.returncode == 0 and len(trials_of(pg_database)) == 4  # done: nothing new runs
    more = clfnet(*sweep, "--trials", "5")
    assert more.returncode == 0, more.stderr[-3000:]
    trials = trials_of(pg_database)
    assert len(trials) == 5 and trials[4].state == TrialState.COMPLETE


def test_a_killed_worker_s_trial_is_failed_after_the_grace_period_and_run_again(
    pg_database, tiny_store, tmp_path
):
    path = write_sweep(
        tmp_path, tiny_store, trials=4, max_epochs=3, pruner="none", heartbeat_interval=1, grace_period=4
    )

    def worker():  # forked (tests/cli.py)
        return start("sweep", "--config", path, "--storage", pg_database)

    def running(pid):
        try:
            trials = trials_of(pg_database)
        except KeyError:  # the first worker has not made the study yet
            return []
        return [
            t
            for t in trials
            if t.state == TrialState.RUNNING and t.user_attrs.get("worker") == f"{HOST}:{pid}"
        ]

    def wait_for(condition, seconds, what):
        deadline = time.time() + seconds
        while time.time() < deadline:
            found = condition()
            if found:
                return found
            time.sleep(0.1)
        raise AssertionError(f"no {what} within {seconds} s")

    storage_of(pg_database)  # Optuna's tables, made once here: no one races to make them
    survivor = worker()
    wait_for(lambda: running(survivor.pid), 180, "trial of the first worker")  # the study exists
    victim = worker()
    lost = wait_for(lambda: running(victim.pid), 180, "trial of the second worker")[0]
    victim.send_signal(signal.SIGKILL)
    killed = time.time()
    victim.communicate(timeout=30)

    def failed():
        t = optuna.load_study(study_name="tiny", storage=storage_of(pg_database)).trials[lost.number]
        return t.state == TrialState.FAIL

    wait_for(failed, 120, "FAIL state for the killed worker's trial")
    to_fail = time.time() - killed
    _, stderr = survivor.communicate(timeout=600)
    to_done = time.time() - killed
    assert survivor.returncode == 0, stderr[-3000:]
    print(f"\nkilled worker's trial: FAIL after {to_fail:.1f} s, study complete after {to_done:.1f} s")

    trials = trials_of(pg_database)
    retries = [t for t in trials if t.system_attrs.get("failed_trial") == lost.number]
    assert len(retries) == 1  # run again once
    retry = retries[0]
    assert retry.state == TrialState.COMPLETE and retry.params == lost.params
    assert retry.user_attrs["worker"] == f"{HOST}:{survivor.pid}"
    assert [t.state for t in trials].count(TrialState.COMPLETE) == 4  # the retried failure is not counted
    assert len(trials) == 5 and trials[lost.number].state == TrialState.FAIL
    # Not before the grace period, counted from the last heartbeat, which came up to one interval
    # before the kill (a fresh-clone run saw 3.8 s).
    assert to_fail >= 4 - 1
    client = MlflowClient(f"sqlite:///{tmp_path}/runs/mlflow.db")
    assert client.get_run(lost.user_attrs["mlflow_run_id"]).info.status == "FAILED"


def test_bad_storage_inputs_fail_in_one_line_within_seconds(postgres, pg_database, tiny_store, tmp_path):
    path = write_sweep(tmp_path, tiny_store)
    cases = [
        (f"postgresql://clfnet:x@127.0.0.1:{free_port()}/nowhere", "cannot open the Optuna storage"),
        (postgres.url("postgres", password="wrong"), "password authentication failed"),
    ]
    for url, message in cases:
        start = time.time()
        result = clfnet("sweep", "--config", str(path), "--storage", url, timeout=120)
        seconds = time.time() - start
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1 and message in lines[0], result.stderr[-2000:]
        assert (
            lines[0].startswith("clfnet sweep: error:") and ":x@" not in lines[0] and "wrong" not in lines[0]
        )
        assert seconds < 30, f"{url}: {seconds:.0f} s"

    # The study name is taken by a search over another space.
    other = load_sweep(
        write_sweep(tmp_path, tiny_store, name="other.yaml", space={"optim.lr": {"low": 1e-5, "high": 1e-4}})
    )
    check_space(make_study(other, open_storage(pg_database), "tiny"), other)
    result = clfnet("sweep", "--config", str(path), "--storage", pg_database, timeout=120)
    assert result.returncode == 2 and "study tiny exists with another search space" in result.stderr
    assert "optim.lr 1e-05..0.0001 log" in result.stderr and "loss.alpha 0.5..2 log" in result.stderr
    assert trials_of(pg_database) == []  # nothing ran

    # No driver: what a user without the extra sees.
    code = (
        "import sys; sys.modules['psycopg'] = None; from clfnet.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code, "sweep", "--config", str(path), "--storage", pg_database],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "MLFLOW_TRACKING_URI": ""},
    )
    assert result.returncode == 2, result.stderr[-2000:]
    assert "needs the driver psycopg (pip install 'clfnet[postgres]')" in result.stderr


def test_a_tracking_server_down_at_the_start_of_a_sweep_is_one_line(pg_database, tiny_store, tmp_path):
    path = write_sweep(tmp_path, tiny_store)
    start = time.time()
    result = clfnet(
        "sweep",
        "--config",
        str(path),
        "--storage",
        pg_database,
        "--tracking-uri",
        f"http://127.0.0.1:{free_port()}",
    )
    assert result.returncode == 2 and "does not answer" in result.stderr and "Traceback" not in result.stderr
    assert time.time() - start < 30
    assert optuna.get_all_study_names(open_storage(pg_database)) == []  # nothing was made
