"""The service's settings (what `primitex serve` flags set)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_DATA_DIR = "primitex-data"


@dataclass
class ServiceConfig:
    """Where the service keeps its data, how it solves and what it lets requests touch."""

    data_dir: Path = field(default_factory=lambda: Path(DEFAULT_DATA_DIR))
    workers: int | None = None  # None: one per GPU, else cores // 2
    backend: str = "local"
    backend_opts: dict = field(default_factory=dict)
    token: str | None = None
    allow_roots: list[Path] = field(default_factory=list)
    max_upload_mb: int = 2048
    demo: bool = False
    resume: bool = True  # re-queue interrupted solves at startup

    @classmethod
    def from_env(cls, **overrides: object) -> ServiceConfig:
        """A config with PRIMITEX_TOKEN read from the environment when no token is given."""
        cfg = cls(**overrides)  # type: ignore[arg-type]
        if cfg.token is None and os.environ.get("PRIMITEX_TOKEN"):
            cfg.token = os.environ["PRIMITEX_TOKEN"]
        cfg.data_dir = Path(cfg.data_dir).expanduser().resolve()
        cfg.allow_roots = [Path(r).expanduser().resolve() for r in cfg.allow_roots]
        return cfg

    @property
    def max_upload_bytes(self) -> int:
        """The per-file upload limit in bytes."""
        return int(self.max_upload_mb) * (1 << 20)
