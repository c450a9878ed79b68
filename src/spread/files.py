"""Files that are either whole or absent: atomic writes that name what they could not write.

Every file is written to a temporary name, fsynced and ``os.replace``d, and its folder fsynced,
so a kill at any moment leaves the previous version intact. A write that fails (a full disk, a
read-only folder) removes its temporary file and raises ``RunWriteError`` naming the file and what
was kept; on a full disk (ENOSPC, EDQUOT) that is a ``DiskFullError``, whose line says so.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import sys
import warnings
from pathlib import Path
from typing import Any

KEPT = "what was written before is intact, and the same command resumes once it can write there"
DISK_FULL_KEPT = "what was written before is intact, and the same command resumes once there is room"
# a disk (or a quota) with no room left: the user's to free, and the line says so in words
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


class RunWriteError(OSError):
    """A run file that cannot be written (a full disk, a read-only folder); names the file and, in
    ``kept``, what is left as it was."""

    def __init__(self, path: Path | str, code: int, kept: str | None = None):
        super().__init__(code, os.strerror(code), str(path))
        self.kept = kept or KEPT

    def __str__(self) -> str:
        return f"cannot write {self.filename}: {self.strerror}; {self.kept}"

    def __reduce__(self):  # picklable with its message, so it crosses process boundaries intact
        return (type(self), (self.filename, self.errno, self.kept))


class DiskFullError(RunWriteError):
    """A write refused because the disk (or the user's quota) is full; names the file and what was kept."""

    def __init__(self, path: Path | str, code: int = errno.ENOSPC, kept: str | None = None):
        super().__init__(path, code, kept or DISK_FULL_KEPT)

    def __str__(self) -> str:
        return f"cannot write {self.filename}: the disk is full ({self.strerror}); {self.kept}"


def write_error(path: Path | str, code: int, kept: str | None = None) -> RunWriteError:
    """The error for a write of ``path`` that failed with errno ``code``: a full disk is a DiskFullError."""
    return (DiskFullError if code in DISK_FULL_ERRNOS else RunWriteError)(path, code, kept)


@contextlib.contextmanager
def naming_write_errors(path: Path | str, kept: str | None = None):
    """An OSError inside the block (a write, a mkdir, a lock file) is re-raised by ``write_error``,
    naming ``path``: the bare errno of ``os.pwrite`` or h5py names no file."""
    try:
        yield
    except RunWriteError:
        raise
    except OSError as exc:
        if exc.errno is None:
            raise
        raise write_error(path, exc.errno, kept) from exc


class NotAFolderError(ValueError):
    """A folder to write into (``--out``) that is a file, or lies under one, or that no file system
    takes (a name too long); names the file."""


def check_folder(folder: Path | str) -> None:
    """Refuse ``folder`` before anything is written when it, or a folder above it, is a file (mkdir
    would say only FileExistsError or NotADirectoryError, naming neither which nor why), or when
    its name cannot be looked up at all (too long, a symlink loop)."""
    folder = Path(folder)
    for path in (folder, *folder.parents):
        try:
            if path.is_dir():
                return
            exists = path.exists()
        except OSError as exc:  # ENAMETOOLONG, ELOOP: is_dir() passes only "no such file" as False
            raise NotAFolderError(f"{folder} cannot be a folder: {exc.strerror or exc}") from None
        if exists:
            where = "" if path == folder else f" lies under {path}, which"
            raise NotAFolderError(f"{folder}{where} is a file, not a folder")


def _os_error_code(exc: BaseException) -> int | None:
    """The errno of a failed write: an OSError's, or the one safetensors puts in its message."""
    if isinstance(exc, OSError):
        return exc.errno
    found = re.search(r"os error (\d+)", str(exc)) if type(exc).__name__ == "SafetensorError" else None
    return int(found.group(1)) if found else None


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (the new name survives a power cut, not only a kill)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms that cannot open a directory
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - file systems that refuse fsync on a directory
        pass
    finally:
        os.close(fd)


def write_atomic(path: Path, write, kept: str | None = None) -> None:
    """``write(tmp)``, fsync, rename onto ``path``; on any failure the temporary file is removed and
    the error names ``path`` and ``kept`` (what the caller still has; the default says the
    previous version is intact)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):  # on a full disk it would hold the space the next try needs
            tmp.unlink()
        code = _os_error_code(exc)
        if code is None or isinstance(exc, RunWriteError):
            raise
        raise write_error(path, code, kept) from exc
    _fsync_dir(path.parent)


def make_dir(folder: Path, kept: str | None = None) -> None:
    with naming_write_errors(folder, kept):
        Path(folder).mkdir(parents=True, exist_ok=True)


def atomic_write_bytes(path: Path, data: bytes, kept: str | None = None) -> str:
    """Write ``data`` atomically to ``path``; return its sha256 (no second read of the file)."""
    write_atomic(path, lambda tmp: Path(tmp).write_bytes(data), kept)
    return hashlib.sha256(data).hexdigest()


def atomic_write_json(path: Path, obj: Any, kept: str | None = None) -> str:
    """``obj`` as indented JSON (NaN refused), written atomically; return its sha256."""
    return atomic_write_bytes(path, (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode(), kept)


def sha256_file(path: Path) -> str:
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


@contextlib.contextmanager
def waiting_lock(lock_file: Path, waiting_message: str):
    """Hold an exclusive ``flock`` on ``lock_file``; while another process holds it, say
    ``waiting_message`` once (on stderr) and wait. The kernel drops the lock when its holder's
    descriptor closes, so a holder that dies frees it; the file stays (deleting it would let two
    processes lock two different files)."""
    lock_file = Path(lock_file)
    with naming_write_errors(lock_file):  # a full or read-only disk: one line naming the lock file
        lock_file.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(waiting_message, file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as exc:  # a file system without flock (some network mounts): go on unguarded
            warnings.warn(f"cannot lock {lock_file} ({exc}); going on without a lock", stacklevel=3)
        yield
    finally:
        os.close(fd)
