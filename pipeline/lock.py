"""One writer per run directory: an advisory ``flock`` on ``RUN_DIR/.lock``.

The process that plans a video holds its lock until every unit of it has finished (on whichever worker), so two
``longdpm batch`` processes, or a ``run`` and a ``batch``, never write the same units at once. The kernel drops
the lock when its holder dies, so a crash never leaves a stale lock behind. flock is reliable on local disks and
on NFSv4; on other shared filesystems run one batch process per store.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Callable

LOCK_FILE = ".lock"


class RunLock:
    """``with RunLock(run_dir).hold(): ...`` or :meth:`try_acquire` / :meth:`release`."""

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / LOCK_FILE
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def try_acquire(self) -> bool:
        """Take the lock if nobody holds it; never blocks."""
        if self._fd is not None:
            return True
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        # Who holds it, for the message another process prints while it waits.
        info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since_unix": time.time(),
                           "command": " ".join(Path(a).name if i == 0 else a for i, a in enumerate(sys.argv))})
        os.ftruncate(fd, 0)
        os.pwrite(fd, info.encode(), 0)
        self._fd = fd
        return True

    def holder(self) -> str:
        """The current holder as a phrase, e.g. ``pid 4711 on node-3 (longdpm batch ...)``."""
        try:
            info = json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return "another process"
        if not info:
            return "another process"
        return f"pid {info.get('pid')} on {info.get('host')} ({info.get('command', '?')})"

    def acquire(self, on_wait: Callable[[str], None] | None = None, poll_s: float = 0.2) -> None:
        """Block until the lock is ours; ``on_wait`` is told once who holds it."""
        told = False
        while not self.try_acquire():
            if not told and on_wait is not None:
                on_wait(self.holder())
                told = True
            time.sleep(poll_s)

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "RunLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
