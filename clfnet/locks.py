"""One writer at a time: a lock file that names its holder, refused at once rather than waited for.

``flock`` on a file beside the work; the kernel lets go when the holder exits, however it exits,
so a killed job leaves no stale lock. The file holds ``host:pid`` of the holder for the message
that refuses the second writer. (``flock`` is per machine on some network file systems: jobs of
one store on several machines use ``--shard K/M``, which never writes the same file twice.)
"""

from __future__ import annotations

import fcntl
import os
import socket
from contextlib import contextmanager
from pathlib import Path


class LockedError(RuntimeError):
    """The work is held by another process (one line, naming it)."""


@contextmanager
def exclusive(path: str | os.PathLike, what: str):
    """Hold the lock file ``path`` for the block; ``what`` names the work in the refusal."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            raise LockedError(
                f"{what} is in use by {holder} (lock {path}): wait for it to end, or stop it"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{socket.gethostname()}:{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock
