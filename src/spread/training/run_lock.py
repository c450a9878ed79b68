"""One process per run folder: an ``fcntl.flock`` on ``OUT/.lock``.

The lock is taken before the file is written, and the file then names the holder (pid, host,
start time) for whoever finds the folder taken. The kernel drops a flock when its holder's file
descriptor closes, so a run that ends, crashes or is SIGKILLed frees its folder without any
cleanup; the file itself stays (deleting it would let two processes lock two different files).
"""

from __future__ import annotations

import datetime
import fcntl
import json
import os
import socket
import time
import warnings
from pathlib import Path

from spread.files import RunWriteError, make_dir, naming_write_errors

LOCK_NAME = ".lock"


class RunLockError(RuntimeError):
    """Another process holds the run folder; the message names it (pid, host, since when)."""


class RunLock:
    """``with RunLock(out): ...`` holds ``out`` or raises ``RunLockError`` at once."""

    def __init__(self, out: str | os.PathLike):
        self.out = Path(out)
        self.path = self.out / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        if self._fd is not None:
            return self
        make_dir(self.out)
        with naming_write_errors(self.path):  # a full disk: one line naming .lock, not a bare errno
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _describe_holder(fd)
            os.close(fd)
            raise RunLockError(
                f"{self.out} is in use by another run ({holder}); wait for it to end or stop it, "
                "or choose another --out"
            ) from None
        except OSError as exc:  # a file system without flock (some network mounts): run unguarded
            warnings.warn(f"cannot lock {self.path} ({exc}); nothing stops a second run here", stacklevel=2)
        holder = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        }
        try:
            with naming_write_errors(self.path):
                os.ftruncate(fd, 0)
                os.pwrite(fd, (json.dumps(holder) + "\n").encode(), 0)
                os.fsync(fd)
        except RunWriteError:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc_info) -> None:
        self.release()


def _describe_holder(fd: int) -> str:
    # the holder writes its name just after taking the lock: give it a moment
    for _ in range(10):
        try:
            holder = json.loads(os.pread(fd, 4096, 0).decode() or "null")
        except (ValueError, UnicodeDecodeError):
            holder = None
        if isinstance(holder, dict):
            return f"pid {holder.get('pid')} on {holder.get('host')} since {holder.get('since')}"
        time.sleep(0.05)
    return "a process that has not written its name into .lock yet"
