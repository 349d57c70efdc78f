"""``clfnet ARGS`` as a process of its own, without paying the imports every time.

A fresh ``python -m clfnet`` spends 2 to 6 seconds importing torch, Lightning, MLflow, pybullet
and Optuna before it reads its first argument; the tests of bad input run it some 40 times. Here
a forkserver imports them once and forks a child per command: the child changes to ``cwd``, takes
``env`` as its whole environment, writes its stdout and stderr to files (at the descriptor level,
so a library's warning lands there too) and exits with what ``clfnet.cli.main`` returned, as
``python -m clfnet`` does. A traceback is printed on its stderr with exit code 1, as in a real
process. The tests that stop a command with a signal, or time a real start, keep their own
``subprocess`` calls.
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
    "clfnet.control.evaluate",
    "clfnet.data.generate",
    "clfnet.sweep",
    "clfnet.report",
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


def clfnet(*args: str, cwd=None, env=None, timeout: float = 300) -> subprocess.CompletedProcess:
    """Runs ``clfnet *args`` in a forked child; its exit code, stdout and stderr (text)."""
    argv = [str(a) for a in args]
    env = dict(os.environ if env is None else env)
    with tempfile.TemporaryDirectory(prefix="clfnet-cli-") as folder:
        out, err = os.path.join(folder, "stdout"), os.path.join(folder, "stderr")
        child = _forkserver().Process(target=_main, args=(argv, str(cwd or os.getcwd()), env, out, err))
        child.start()
        child.join(timeout)
        if child.exitcode is None:
            child.kill()
            child.join()
            raise subprocess.TimeoutExpired(["clfnet", *argv], timeout)
        with open(out) as stdout, open(err) as stderr:
            return subprocess.CompletedProcess(
                ["clfnet", *argv], child.exitcode, stdout.read(), stderr.read()
            )
