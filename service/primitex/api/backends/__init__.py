"""Where a solve's segments run: `make_backend` makes the local process pool (local.py) or the Ray actors (ray.py).

Both implement base.py's interface and run task.py's task body; base.py imports neither of them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ...egl_device import egl_device_setting
from .base import Backend

if TYPE_CHECKING:
    from ..config import ServiceConfig


def make_backend(name: str, workers: int | None, **opts: Any) -> Backend:
    """The backend called `name` ("local" or "ray") with `workers` workers (None: its default); ValueError for
    an unknown name."""
    if name == "local":
        from .local import LocalBackend

        return LocalBackend(workers, **opts)
    if name == "ray":
        try:
            from . import ray as ray_backend  # type: ignore[attr-defined]
        except ImportError as exc:
            raise ValueError(f"the ray backend is not available ({exc}); use --backend local") from None
        return ray_backend.RayBackend(workers, **opts)
    raise ValueError(f"unknown backend {name!r} (use local or ray)")


def backend_for(config: ServiceConfig) -> Backend:
    """The backend `primitex serve` runs with: the configured one and its options, local workers spread over the
    GPUs unless PRIMITEX_EGL_DEVICE pins one."""
    opts = dict(config.backend_opts)
    if config.backend == "ray":  # no --workers: as many actors as the cluster has GPUs (or CPU shares)
        return make_backend("ray", config.workers, **opts)
    from .local import default_workers, nvidia_gpus

    n = config.workers or default_workers()
    gpus = nvidia_gpus()
    pinned = bool(egl_device_setting())  # the user chose one device
    if gpus and not pinned and "gpu_devices" not in opts:  # worker i renders on GPU i mod the GPU count
        opts["gpu_devices"] = [i % gpus for i in range(n)]
    return make_backend("local", n, **opts)


__all__ = ["Backend", "backend_for", "make_backend"]
