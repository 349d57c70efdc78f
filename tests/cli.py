"""``clfnet ARGS`` as a process of its own, without paying the imports every time.

A fresh ``python -m clfnet`` spends 2 to 6 seconds importing torch, Lightning, MLflow, pybullet
and Optuna before it reads its first argument; the tests of bad input run it some 40 times. Here
a forkserver imports them once and forks a child per command: the child changes to ``cwd``, takes
``env`` as its whole environment, writes its stdout and stderr to files (at the descriptor level,
so a library's warning lands there too) and exits with what ``clfnet.cli.main`` returned, as
``python -m clfnet`` does. A traceback is printed on its stderr with exit code 1, as in a real
process. ``start`` gives the running child, to stop with a signal: its handlers are Python's
defaults, as in a fresh process. The tests that time a real start, the signal tests of
``generate``, ``fit`` and ``evaluate`` in tests/test_dataset.py and tests/test_concurrency.py, and
Lightning's DDP (it starts its second rank by the command line) keep real ``python -m clfnet``
processes.
"""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
import tempfile

HEAVY = [
    "mlflow_template",  # new MLflow stores copied from the session's migrated one
    "clfnet.cli",
    "clfnet.lit.run",
    "clfnet.control.runner",
    "clfnet.control.plan",
    "clfnet.data.generate",
    "clfnet.sweep",
    "clfnet.report",
    # what the commands import on first use: MLflow's client and SQL stores (1.7 s), fANOVA's
    # importances (a sweep's report), MLflow's model flavour (a fit's registered model)
    "mlflow.tracking",
    "mlflow.store.tracking.sqlalchemy_store",
    "mlflow.store.model_registry.sqlalchemy_store",
    "mlflow.pytorch",
    "optuna.importance",
]
_context = None


def _forkserver():
    global _context
    if _context is None:
        _context = multiprocessing.get_context("forkserver")
        _context.set_forkserver_preload(HEAVY)
    return _context


def warm() -> None:
    """Starts the forkserver and waits for its imports: a test that races a real process against a
    forked command calls this first, so that the race is not lost to the imports."""
    child = _forkserver().Process(target=os.getpid)
    child.start()
    child.join()


def _main(argv: list[str], cwd: str, env: dict[str, str], out: str, err: str) -> None:
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    for fd, path in ((1, out), (2, err)):
        target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(target, fd)
        os.close(target)
    from clfnet.cli import main

    try:
        code = main(argv)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
    sys.exit(code)


class Forked:
    """A forked ``clfnet`` command while it runs, with the part of ``subprocess.Popen`` the tests use:
    ``pid``, ``poll``, ``send_signal``, ``wait``, ``communicate`` (stdout and stderr, text) and
    ``returncode``."""

    def __init__(self, argv: list[str], cwd, env):
        self.args = ["clfnet", *argv]
        self._folder = tempfile.TemporaryDirectory(prefix="clfnet-cli-")
        self._out = os.path.join(self._folder.name, "stdout")
        self._err = os.path.join(self._folder.name, "stderr")
        self._child = _forkserver().Process(
            target=_main, args=(argv, str(cwd or os.getcwd()), env, self._out, self._err)
        )
        self._child.start()
        self.pid = self._child.pid

    @property
    def returncode(self) -> int | None:
        return self._child.exitcode

    def poll(self) -> int | None:
        return self._child.exitcode

    def send_signal(self, sig: int) -> None:
        if self._child.exitcode is None:
            os.kill(self.pid, sig)

    def wait(self, timeout: float | None = None) -> int:
        self._child.join(timeout)
        if self._child.exitcode is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self._child.exitcode

    def kill(self) -> None:
        self._child.kill()
        self._child.join()

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        try:
            self.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise
        with open(self._out) as stdout, open(self._err) as stderr:
            streams = stdout.read(), stderr.read()
        self._folder.cleanup()
        return streams


def start(*args: str, cwd=None, env=None) -> Forked:
    """Starts ``clfnet *args`` in a forked child and returns at once."""
    return Forked([str(a) for a in args], cwd, dict(os.environ if env is None else env))


def clfnet(*args: str, cwd=None, env=None, timeout: float = 300) -> subprocess.CompletedProcess:
    """Runs ``clfnet *args`` in a forked child; its exit code, stdout and stderr (text)."""
    child = start(*args, cwd=cwd, env=env)
    stdout, stderr = child.communicate(timeout)
    return subprocess.CompletedProcess(child.args, child.returncode, stdout, stderr)
