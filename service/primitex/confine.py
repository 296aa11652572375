"""Confined file reads: every open of an input re-checks that it lies under one of a set of allowed roots.

A path checked once (when a session references it) can be swapped for a symlink afterwards. Here each open
resolves the path, confines the resolved path under a root, then walks from that root with `openat`-style
opens (`O_NOFOLLOW` on every part), so a symlink put in between is refused rather than followed. Readers that
need a path (OpenImageIO) get `/proc/self/fd/N` of the checked descriptor, which names that very file.

Roots are passed explicitly, or set for a block with `confined(roots)` (what the rig, camera and mask loaders
use); with no roots anywhere, files are read as they are (the command line tools).
"""

from __future__ import annotations

import contextvars
import errno
import os
import stat
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

Roots = tuple[Path, ...]

_ACTIVE: contextvars.ContextVar[Roots | None] = contextvars.ContextVar("primitex_confine_roots", default=None)


class OutsideRoots(PermissionError):
    """A file that resolves outside the allowed roots, or that changed into a symlink while being opened."""

    def __init__(self, message: str) -> None:
        super().__init__(message)


def as_roots(roots: Sequence[str | os.PathLike] | None) -> Roots | None:
    """Roots as resolved absolute paths (None or empty: no confinement)."""
    if not roots:
        return None
    return tuple(Path(os.path.realpath(r)) for r in roots)


def active_roots() -> Roots | None:
    """The roots set by the innermost `confined` block of this context (None when reads are not confined)."""
    return _ACTIVE.get()


@contextmanager
def confined(roots: Sequence[str | os.PathLike] | None) -> Iterator[Roots | None]:
    """Confine the reads of this block (loaders calling `read_bytes` / `read_text` / `opened`) under `roots`."""
    token = _ACTIVE.set(as_roots(roots))
    try:
        yield _ACTIVE.get()
    finally:
        _ACTIVE.reset(token)


def _pick(roots: Sequence[str | os.PathLike] | None) -> Roots | None:
    return as_roots(roots) if roots is not None else _ACTIVE.get()


def _root_of(resolved: Path, roots: Roots, raw: str) -> Path:
    for r in roots:
        if resolved == r or resolved.is_relative_to(r):
            return r
    raise OutsideRoots(f"{raw} resolves to {resolved}, outside the allowed roots "
                       f"({', '.join(map(str, roots))})")


def open_fd(path: str | os.PathLike, roots: Sequence[str | os.PathLike] | None = None) -> int:
    """A read-only descriptor of `path`, confined under `roots` (or the active ones); the caller closes it.

    Raises OutsideRoots when the path resolves outside the roots or a part of it turns into a symlink
    between the check and the open, FileNotFoundError / IsADirectoryError / OSError as `open` would.
    """
    rs = _pick(roots)
    raw = os.fspath(path)
    if rs is None:
        return os.open(raw, os.O_RDONLY | os.O_CLOEXEC)
    resolved = Path(os.path.realpath(raw))
    root = _root_of(resolved, rs, raw)
    parts = resolved.relative_to(root).parts
    fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | (0 if last else os.O_DIRECTORY)
            try:
                nfd = os.open(part, flags, dir_fd=fd)
            except OSError as exc:
                if exc.errno in (errno.ELOOP, errno.ENOTDIR):
                    raise OutsideRoots(f"{raw}: {resolved} changed into a symbolic link while being "
                                       "opened; refused (it could lead outside the allowed roots)") from None
                raise
            os.close(fd)
            fd = nfd
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise IsADirectoryError(errno.EISDIR, f"{raw} is not a regular file")
    except BaseException:
        os.close(fd)
        raise
    return fd


@contextmanager
def opened(path: str | os.PathLike, roots: Sequence[str | os.PathLike] | None = None) -> Iterator[str]:
    """A path to read `path` through: itself when unconfined, else `/proc/self/fd/N` of a confined descriptor."""
    rs = _pick(roots)
    if rs is None:
        yield os.fspath(path)
        return
    fd = open_fd(path, rs)
    try:
        yield f"/proc/self/fd/{fd}"
    finally:
        os.close(fd)


def read_bytes(path: str | os.PathLike, roots: Sequence[str | os.PathLike] | None = None) -> bytes:
    """The bytes of `path`, opened confined under `roots` (or the active ones)."""
    fd = open_fd(path, roots)
    with os.fdopen(fd, "rb") as fh:
        return fh.read()


def read_text(path: str | os.PathLike, roots: Sequence[str | os.PathLike] | None = None, encoding: str = "utf-8",
              errors: str = "strict") -> str:
    """The text of `path`, opened confined under `roots` (or the active ones)."""
    return read_bytes(path, roots).decode(encoding, errors)
