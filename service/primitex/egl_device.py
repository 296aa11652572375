"""Which EGL device renders: PRIMITEX_EGL_DEVICE is read here, and nowhere else, and named here for workers.

No GL here: the service reads the setting (to spread its workers over the GPUs) without loading moderngl.
"""

from __future__ import annotations

import os

EGL_DEVICE_ENV = "PRIMITEX_EGL_DEVICE"


def egl_device_setting() -> str:
    """The variable's value, stripped ("" when unset or blank: no device chosen)."""
    return os.environ.get(EGL_DEVICE_ENV, "").strip()


def egl_device_index() -> int | None:
    """The EGL device index the variable names, None when it names none; ValueError when it is no integer."""
    raw = egl_device_setting()
    if not raw:
        return None
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"{EGL_DEVICE_ENV} must be an integer device index, got {raw!r}") from None


def egl_device_env(device: int) -> dict[str, str]:
    """The environment entry that makes a worker process render on EGL device `device`."""
    return {EGL_DEVICE_ENV: str(int(device))}
