"""Small helpers for the child processes Primitex starts (solve workers, a tracker's backward run)."""

from __future__ import annotations

# "0": a tracker solves a between-keys segment's backward run itself; "1": always in a second process (even on one
# core); unset: in a second process where this one may use 2+ cores (solve/backward_process.py)
BACKWARD_PROCESS_ENV = "PRIMITEX_BACKWARD_PROCESS"


def die_with_parent() -> None:
    """Ask Linux to kill this process when its parent dies (PR_SET_PDEATHSIG), so no orphan keeps solving."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)
    except Exception:  # noqa: BLE001 - best effort (not Linux): the child also stops when its pipe closes
        pass
