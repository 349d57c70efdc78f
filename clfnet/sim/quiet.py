"""Silence what pybullet's C library prints (``argv[0]=`` on standard output for every world it
makes, its build time on standard error when it loads): written straight to the file descriptors,
it cuts into the progress bars and into the output of commands whose stdout is parsed."""

from __future__ import annotations

import ctypes
import os
import sys
from contextlib import ExitStack, contextmanager

_libc = ctypes.CDLL(None)


@contextmanager
def _silenced(fd: int):
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        _libc.fflush(None)  # what C buffered in the block goes to /dev/null, not to the restored fd
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


@contextmanager
def c_output_silenced():
    """File descriptors 1 and 2 go to ``/dev/null`` for the block (Python's own streams are flushed
    first; exceptions still propagate and are reported after it)."""
    sys.stdout.flush()
    sys.stderr.flush()
    with ExitStack() as stack:
        for fd in (1, 2):
            stack.enter_context(_silenced(fd))
        yield
