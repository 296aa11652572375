"""The data dir's lock: one `primitex serve` per data dir (a second one would re-queue the first one's solves).

`DATA/primitex.lock` is held with an exclusive `flock` for the life of the server process and holds its pid,
so a second server names the holder. The kernel drops the lock when the process dies (kill -9 included), so a
stale file never blocks a restart. Worker processes never inherit the descriptor (it is close-on-exec).
"""

from __future__ import annotations

import errno
import fcntl
import os
import threading
from pathlib import Path

LOCK_NAME = "primitex.lock"

_held: dict[Path, int] = {}  # data dir -> descriptor of its lock file, held by this process
_guard = threading.Lock()


class DataDirLocked(RuntimeError):
    """Another process holds the data dir's lock; the message names its pid."""


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
    except OSError:
        text = ""
    return f"pid {text}" if text.isdigit() else "a process whose pid the lock file does not say"


def acquire(data_dir: Path) -> None:
    """Take the exclusive lock of `data_dir` for this process (again: a no-op); DataDirLocked when held."""
    folder = Path(data_dir).resolve()
    with _guard:
        if folder in _held:
            return
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / LOCK_NAME
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            who = _holder(fd)
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise DataDirLocked(f"data dir {folder} is in use by another primitex serve ({who}); stop it or "
                                    "use another --data-dir") from None
            raise
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
            os.fsync(fd)
        except OSError:
            os.close(fd)
            raise
        _held[folder] = fd


def release(data_dir: Path) -> None:
    """Drop this process's lock of `data_dir` (the file stays; the next server overwrites the pid)."""
    folder = Path(data_dir).resolve()
    with _guard:
        fd = _held.pop(folder, None)
    if fd is not None:
        os.close(fd)  # closing the only descriptor releases the flock
