"""`primitex serve --demo`: a synthetic shot made in the data folder, a session "demo" for it, solving at once."""

from __future__ import annotations

import json
import logging
import threading
from typing import Any

log = logging.getLogger("primitex.api.demo")
DEMO_NAME = "demo"
DEMO_FRAMES = 24
DEMO_RESOLUTION = (640, 360)
DEMO_LEVELS = [256, 512]


def setup_demo(service: Any, n_frames: int = DEMO_FRAMES, resolution: tuple[int, int] = DEMO_RESOLUTION,
               levels: list[int] | None = None, albedo_size: int = 1024) -> str:
    """Make (or reuse) the demo shot, create its session and start a solve unless one ran; returns the id."""
    from ..synth.shot import make_shot

    root = service.config.data_dir / "demo-shot"
    service.roots.add(root)
    manifest = root / "shot.json"
    if not manifest.exists():
        log.info("making the demo shot in %s", root)
        make_shot(root, n_frames=n_frames, resolution=resolution, albedo_size=albedo_size, progress=False)
    info = json.loads(manifest.read_text())
    rig_path = root / "rig.json" if (root / "rig.json").exists() else root / "head.glb"
    row, _ = service.sessions.create_reference(DEMO_NAME, str(rig_path), str(root / "camera.json"), {})
    sid = row["id"]
    first, last = (info.get("frames") or [1001, 1000 + n_frames])[:2]
    frames = list(range(int(first), int(last) + 1))
    from ..plates import format_frames

    with service.sessions.locked(sid):
        row = service.sessions.get_row(sid)
        if not (row["doc"].get("plates") or {}).get("frames"):
            service.sessions.reference_plates(row, str(root / "plates" / "plate.####.exr"), format_frames(frames),
                                              None)
    row = service.sessions.get_row(sid)
    if not service.store.keys(sid):
        # the key an artist sets through the session's camera (key_camera.json), else the true one
        key = root / "key_camera.json" if (root / "key_camera.json").exists() else root / "key.json"
        service.sessions.put_key(row, int(frames[0]), json.loads(key.read_text()))
    if not service.store.solves(sid):
        service.scheduler.start(service.sessions.get_row(sid), None, levels or DEMO_LEVELS, False, [], {})
    return sid


def start_demo(service: Any) -> threading.Thread:
    """Set the demo up in a background thread (the shot takes a few seconds to render)."""

    def run() -> None:
        try:
            sid = setup_demo(service)
            log.info("demo session %s is solving: watch it at / or /v1/sessions/demo/events", sid)
            print(f"primitex serve: demo session {sid!r} (name 'demo') is solving", flush=True)
        except Exception:  # noqa: BLE001 - the demo is optional; the server keeps running
            log.exception("the demo session could not be set up")

    t = threading.Thread(target=run, name="primitex-demo", daemon=True)
    t.start()
    return t
