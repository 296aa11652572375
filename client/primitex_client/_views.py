"""A session's named views (several cameras of one performance): add or update one, by upload or reference.

The view `main` is the session's own camera and plates; only its weight is set through the views routes.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ._errors import InputError, NotFoundError
from ._frames import frames_str, parse_frames
from ._models import ViewInfo
from ._session import mask_bytes

if TYPE_CHECKING:
    from ._session import Session, UploadCallback

MAIN = "main"
VIEW_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_view(name: str, weight: float | None) -> float | None:
    """The name and weight of a view checked here first (InputError naming the problem)."""
    if not isinstance(name, str) or not VIEW_NAME.fullmatch(name):
        raise InputError(f"view name {name!r} is not allowed: use 1 to 64 of A-Z a-z 0-9 _ -")
    if weight is None:
        return None
    if isinstance(weight, bool) or not isinstance(weight, int | float) or not math.isfinite(weight) or weight < 0:
        raise InputError(f"view {name!r}: weight must be a finite number >= 0, got {weight!r}")
    if name == MAIN and weight == 0:
        raise InputError("view 'main': its weight must be above 0")
    return float(weight)


def get_view(s: Session, name: str) -> ViewInfo | None:
    """The view `name`, or None when the session has none of that name."""
    try:
        return ViewInfo.from_dict(s.client.json("GET", s._path("views", name)))
    except NotFoundError:
        return None


def _real_pattern(pattern: str | os.PathLike[str]) -> str:
    """A plate pattern as the server keeps a referenced one: absolute, its folder's links resolved."""
    pat = os.path.abspath(os.path.expanduser(str(pattern)))
    return os.path.join(os.path.realpath(os.path.dirname(pat)), os.path.basename(pat))


def _same_reference(view: ViewInfo | None, camera: str, pattern: str, frames: list[int], layer: str | None,
                    colorspace: str | None) -> bool:
    """Whether the view already references exactly this camera and these plates (nothing to send)."""
    if view is None or not view.camera or view.camera.get("source") != "reference":
        return False
    plates = view.plates
    have = set(parse_frames(plates["frames"])) if plates.get("frames") else set()
    return (view.camera.get("path") == os.path.realpath(camera) and plates.get("source") == "reference"
            and plates.get("pattern") == pattern and plates.get("layer") == layer and have == set(frames)
            and plates.get("colorspace") == colorspace)


def add_view(s: Session, name: str, camera: str | os.PathLike[str] | None, plates: str | os.PathLike[str] | None,
             frames: str | Sequence[int] | int | None, weight: float | None,
             mask: str | os.PathLike[str] | Mapping[str, Any] | None, reference: bool, colorspace: str | None,
             layer: str | None, on_upload: UploadCallback | None, wait_if_busy: bool) -> ViewInfo:
    """Session.add_view's work: check locally, then send only what the server does not hold already."""
    weight = check_view(name, weight)
    if name == MAIN:
        if camera is not None or plates is not None or mask is not None:
            raise InputError("view 'main' is the session's own camera and plates (add_plates, set_mask): add_view "
                             "sets only its weight")
        if weight is not None:
            s._when_idle(wait_if_busy, lambda: s.client.json("PUT", s._path("views", MAIN), json={"weight": weight},
                                                              context="view main"))
        return ViewInfo.from_dict(s.client.json("GET", s._path("views", MAIN)))
    if plates is not None and frames is None:
        raise InputError(f"view {name!r}: give frames= with plates= (e.g. '1001-1100')")
    cam_p = Path(camera).expanduser() if camera is not None else None
    if cam_p is not None and not cam_p.is_file():
        raise InputError(f"view {name!r}: camera file not found: {cam_p}")
    current = get_view(s, name)
    if current is None and cam_p is None:
        raise InputError(f"view {name!r} is new: give its camera=")
    if reference:
        if colorspace is not None and plates is None:
            raise InputError("colorspace applies to referenced plates")
        body: dict[str, Any] = {}
        wanted = sorted(set(parse_frames(frames_str(frames)))) if frames is not None else []
        pattern = _real_pattern(plates) if plates is not None else ""
        if cam_p is not None and plates is not None and _same_reference(current, str(cam_p), pattern, wanted, layer,
                                                                          colorspace):
            pass  # the server holds these already: nothing to send (no 409 wait while another solve runs)
        else:
            if cam_p is not None:
                body["camera_path"] = os.path.abspath(cam_p)
            if plates is not None:
                body["plates"] = {"pattern": pattern, "frames": frames_str(wanted), "colorspace": colorspace,
                                  "layer": layer}
        if weight is not None and (current is None or current.weight != weight or body):
            body["weight"] = weight
        if body:
            s._when_idle(wait_if_busy, lambda: s.client.json("PUT", s._path("views", name), json=body,
                                                              context=f"view {name}"))
    else:
        if colorspace is not None:
            raise InputError("colorspace applies to referenced plates only (reference=True)")
        if cam_p is not None:
            data = cam_p.read_bytes()
            s._when_idle(wait_if_busy, lambda: s.client.json(
                "PUT", s._path("views", name, "camera"), content=data,
                headers={"Content-Type": "application/octet-stream"}, context=f"view {name}: camera {cam_p.name}"))
        if plates is not None:
            assert frames is not None
            s._upload_plates(plates, frames, layer, on_upload, wait_if_busy, view=name)
        if weight is not None and (current is None or current.weight != weight):
            s._when_idle(wait_if_busy, lambda: s.client.json("PUT", s._path("views", name), json={"weight": weight},
                                                              context=f"view {name}"))
    if mask is not None:
        data, ext = mask_bytes(mask)
        s._when_idle(wait_if_busy, lambda: s.client.request(
            "PUT", s._path("views", name, "mask"), params={"ext": ext}, content=data,
            headers={"Content-Type": "application/octet-stream"}, context=f"view {name}: mask"))
    return ViewInfo.from_dict(s.client.json("GET", s._path("views", name)))

