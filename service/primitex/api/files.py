"""Durable file writes for the service: atomic rename with fsync, streamed uploads with a size limit, hashes.

A file the service acknowledges is fsynced and renamed into place (and its folder fsynced), so a kill -9 or
power cut leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
from collections.abc import AsyncIterator, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

CHUNK = 1 << 20


class UploadTooLarge(Exception):
    """An upload went over the size limit (the partial file is removed)."""


class StorageFull(OSError):
    """The data folder's file system is full (or over quota); whatever was being written is removed."""


FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


def storage_full(exc: BaseException) -> bool:
    """Whether an error means the disk (or the quota) is full: ENOSPC/EDQUOT, or SQLite's 'disk is full'."""
    if isinstance(exc, OSError) and exc.errno in FULL_ERRNOS:
        return True
    return exc.__class__.__name__ == "OperationalError" and "full" in str(exc).lower()


def fsync_dir(folder: Path) -> None:
    """fsync a folder so a rename inside it is durable."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _tmp_for(path: Path) -> Path:
    return path.with_name(f".{path.name}.part{os.getpid()}.{os.urandom(4).hex()}")


@contextmanager
def _temp_writer(path: Path) -> Iterator[tuple[Path, BinaryIO]]:
    """A temporary file beside `path` to write in the block: fsynced when it ends, removed when it raises."""
    tmp = _tmp_for(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            yield tmp, fh
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.errno in FULL_ERRNOS:
            raise StorageFull(exc.errno, f"the server's data folder is full: {path.name} was not stored") from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class _LimitedHash:
    """Writes chunks to a file, hashing them, until more than `limit` bytes came (UploadTooLarge)."""

    def __init__(self, fh: BinaryIO, name: str, limit: int) -> None:
        self.fh, self.name, self.limit = fh, name, limit
        self.size = 0
        self.sha = hashlib.sha256()

    def write(self, chunk: bytes) -> None:
        self.size += len(chunk)
        if self.size > self.limit:
            raise UploadTooLarge(f"{self.name} is larger than the upload limit of {self.limit // (1 << 20)} MiB")
        self.sha.update(chunk)
        self.fh.write(chunk)


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    """Write `data` to `path` through a fsynced temporary file and a rename."""
    with _temp_writer(path) as (tmp, fh):
        fh.write(data)
    return commit_temp(tmp, path)


def copy_stream_atomic(src: BinaryIO, path: Path, limit: int) -> str:
    """Copy a file object to `path` atomically, at most `limit` bytes (UploadTooLarge); returns its SHA-256."""
    with _temp_writer(path) as (tmp, fh):
        out = _LimitedHash(fh, path.name, limit)
        while chunk := src.read(CHUNK):
            out.write(chunk)
    commit_temp(tmp, path)
    return out.sha.hexdigest()


async def receive_to_temp(chunks: AsyncIterator[bytes], folder: Path, name: str, limit: int) -> tuple[Path, str]:
    """Stream request body chunks into a fsynced temporary file in `folder`; returns (temp path, SHA-256)."""
    with _temp_writer(folder / name) as (tmp, fh):
        out = _LimitedHash(fh, name, limit)
        async for chunk in chunks:
            out.write(chunk)
    return tmp, out.sha.hexdigest()


def commit_temp(tmp: Path, path: Path) -> Path:
    """Rename a fsynced temporary file over `path` and fsync the folder (the temporary file is gone either way)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def sha256_file(path: Path) -> str:
    """SHA-256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(CHUNK):
            h.update(chunk)
    return h.hexdigest()


def sha256_text(parts: Iterable[str]) -> str:
    """SHA-256 hex digest of strings joined by newlines (for input fingerprints)."""
    return hashlib.sha256("\n".join(parts).encode("utf-8")).hexdigest()


def remove_tree(folder: Path) -> None:
    """Remove a folder the service owns (missing is fine)."""
    shutil.rmtree(folder, ignore_errors=True)
