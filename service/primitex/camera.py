"""Cameras: the camera JSON of DESIGN.md <-> pinhole intrinsics/extrinsics and GL matrices.

The camera looks down -Z with +Y up (OpenGL/glTF/Maya); image pixel (0, 0) is the top-left corner
of the top-left pixel, x right, y down. A point at camera coordinates (x, y, z), depth d = -z, lands
at pixel (cx + fx x / d, cy - fy y / d).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from . import confine
from .errors import PrimitexError


class CameraError(PrimitexError, ValueError):
    """A camera file or camera that cannot be used; the message says which field is wrong."""


@dataclass(frozen=True)
class Camera:
    """A pinhole camera at one frame."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    world_from_camera: np.ndarray  # (4, 4)

    @cached_property
    def camera_from_world(self) -> np.ndarray:
        """The inverse of world_from_camera (computed once; read-only, as the solver asks for it every step)."""
        m = np.linalg.inv(self.world_from_camera)
        m.setflags(write=False)
        return m

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.world_from_camera)[:3, 3].copy()

    @property
    def resolution(self) -> tuple[int, int]:
        return self.width, self.height

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> camera coordinates (N, 3)."""
        m = self.camera_from_world
        return np.asarray(points, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixel coordinates (N, 2) and depth along the view axis (N,)."""
        pc = self.to_camera(points)
        d = -pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            px = np.stack([self.cx + self.fx * pc[:, 0] / d, self.cy - self.fy * pc[:, 1] / d], axis=1)
        return px, d

    def projection_jacobian(self, points: np.ndarray) -> np.ndarray:
        """d(pixel)/d(world point), (N, 2, 3)."""
        m = self.camera_from_world[:3, :3]
        pc = self.to_camera(points)
        d = -pc[:, 2]
        jc = np.zeros((len(pc), 2, 3))
        jc[:, 0, 0] = self.fx / d
        jc[:, 0, 2] = self.fx * pc[:, 0] / d**2
        jc[:, 1, 1] = -self.fy / d
        jc[:, 1, 2] = -self.fy * pc[:, 1] / d**2
        return jc @ m

    def gl_projection(self, near: float, far: float, flip_y: bool = True) -> np.ndarray:
        """OpenGL clip-from-camera matrix (row-major) reproducing the pinhole model.

        With flip_y (the default) framebuffer row 0 is the image's top row, so a render reads back
        in image order and plates upload to textures without flipping.
        """
        w, h = self.width, self.height
        sy = 1.0 if flip_y else -1.0
        p = np.zeros((4, 4))
        p[0, 0] = 2 * self.fx / w
        p[0, 2] = 1 - 2 * self.cx / w
        # ndc_y = sy * (2 py / h - 1) with py = cy - fy y / d
        p[1, 1] = -sy * 2 * self.fy / h
        p[1, 2] = -sy * (2 * self.cy / h - 1)
        p[2, 2] = -(far + near) / (far - near)
        p[2, 3] = -2 * far * near / (far - near)
        p[3, 2] = -1.0
        return p

    def scaled(self, focal_scale: float = 1.0) -> Camera:
        return Camera(self.width, self.height, self.fx * focal_scale, self.fy * focal_scale, self.cx, self.cy,
                      np.array(self.world_from_camera))

    def check_sees(self, points: np.ndarray, what: str = "the mesh") -> float:
        """Fraction of points inside the frame and in front; raises CameraError when it is zero."""
        px, d = self.project(points)
        ok = (d > 0) & (px[:, 0] >= 0) & (px[:, 0] <= self.width) & (px[:, 1] >= 0) & (px[:, 1] <= self.height)
        frac = float(ok.mean()) if len(ok) else 0.0
        if frac == 0.0:
            behind = float((d <= 0).mean()) if len(d) else 0.0
            raise CameraError(
                f"the camera sees none of {what}: {behind:.0%} of it is behind the camera and the rest "
                f"projects outside the {self.width}x{self.height} frame; check world_from_camera "
                f"(the camera looks down its -Z axis) and focal_length_mm"
            )
        return frac


@dataclass
class CameraFile:
    """A camera JSON: a base camera plus optional per-frame overrides of any field."""

    base: dict[str, Any]
    frames: dict[int, dict[str, Any]] = field(default_factory=dict)
    source: str = "<camera>"

    @classmethod
    def load(cls, path: str | Path) -> CameraFile:
        path = Path(path)
        try:
            data = json.loads(confine.read_text(path))
        except FileNotFoundError:
            raise CameraError(f"camera file not found: {path}") from None
        except confine.OutsideRoots as e:
            raise CameraError(f"camera file {path}: {e}") from None
        except UnicodeDecodeError:
            raise CameraError(f"{path}: not a camera JSON (not UTF-8 text)") from None
        except json.JSONDecodeError as e:
            raise CameraError(f"{path}: not valid JSON ({e})") from None
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<camera>") -> CameraFile:
        if not isinstance(data, dict):
            raise CameraError(f"{source}: a camera file is a JSON object")
        frames_raw = data.get("frames", {}) or {}
        if not isinstance(frames_raw, dict):
            raise CameraError(f"{source}: 'frames' must map frame numbers to overrides")
        base = {k: v for k, v in data.items() if k != "frames"}
        frames: dict[int, dict[str, Any]] = {}
        for k, v in frames_raw.items():
            try:
                fk = int(k)
            except ValueError:
                raise CameraError(f"{source}: frames key {k!r} is not a frame number") from None
            if not isinstance(v, dict):
                raise CameraError(f"{source}: frames[{k}] must be an object")
            frames[fk] = v
        cf = cls(base, frames, source)
        cf.camera()  # validate the base now
        for f in frames:
            cf.camera(f)
        return cf

    def to_dict(self) -> dict[str, Any]:
        out = dict(self.base)
        if self.frames:
            out["frames"] = {str(k): v for k, v in sorted(self.frames.items())}
        return out

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(_jsonable(self.to_dict()), indent=1))

    def camera(self, frame: int | None = None) -> Camera:
        """The camera at `frame` (base values with that frame's overrides)."""
        d = dict(self.base)
        if frame is not None and frame in self.frames:
            d.update(self.frames[frame])
        where = self.source if frame is None else f"{self.source} (frame {frame})"
        return camera_from_dict(d, where)


def camera_from_dict(d: dict[str, Any], where: str = "<camera>") -> Camera:
    """Build a Camera from the DESIGN.md fields, with errors naming the field."""
    for key in ("resolution", "focal_length_mm", "filmback_mm", "world_from_camera"):
        if key not in d:
            raise CameraError(f"{where}: missing field {key!r}")
    try:
        w, h = (int(x) for x in d["resolution"])
    except (TypeError, ValueError):
        raise CameraError(f"{where}: 'resolution' must be [width, height]") from None
    if w <= 0 or h <= 0:
        raise CameraError(f"{where}: resolution {w}x{h} must be positive")
    f = _positive(d["focal_length_mm"], "focal_length_mm", where)
    try:
        fb = [float(x) for x in d["filmback_mm"]]
    except (TypeError, ValueError):
        raise CameraError(f"{where}: 'filmback_mm' must be [width_mm, height_mm]") from None
    if len(fb) != 2 or min(fb) <= 0 or not all(np.isfinite(fb)):
        raise CameraError(f"{where}: 'filmback_mm' must be two positive numbers, got {d['filmback_mm']}")
    m = np.asarray(d["world_from_camera"], dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise CameraError(f"{where}: 'world_from_camera' must be a finite 4x4 matrix (row-major)")
    if not np.allclose(m[3], [0, 0, 0, 1]):
        raise CameraError(f"{where}: 'world_from_camera' last row must be [0, 0, 0, 1]")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
        raise CameraError(f"{where}: the rotation part of 'world_from_camera' is not a rotation (no scale/shear)")
    off = d.get("principal_point_offset_px", [0.0, 0.0]) or [0.0, 0.0]
    try:
        ox, oy = (float(x) for x in off)
    except (TypeError, ValueError):
        raise CameraError(f"{where}: 'principal_point_offset_px' must be [dx, dy]") from None
    return Camera(w, h, f / fb[0] * w, f / fb[1] * h, w / 2 + ox, h / 2 + oy, m)


def camera_to_dict(cam: Camera, filmback_mm: tuple[float, float] = (36.0, 24.0)) -> dict[str, Any]:
    """The camera JSON for a Camera, with the given horizontal filmback (vertical from fy)."""
    fbw = filmback_mm[0]
    focal = cam.fx / cam.width * fbw
    fbh = focal / cam.fy * cam.height
    return {
        "resolution": [cam.width, cam.height],
        "focal_length_mm": focal,
        "filmback_mm": [fbw, fbh],
        "world_from_camera": np.asarray(cam.world_from_camera).tolist(),
        "principal_point_offset_px": [cam.cx - cam.width / 2, cam.cy - cam.height / 2],
    }


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 1.0, 0.0)) -> np.ndarray:
    """world_from_camera for a camera at `eye` looking at `target` (-Z towards the target)."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = eye - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def _positive(v: Any, name: str, where: str) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise CameraError(f"{where}: {name!r} must be a number") from None
    if not np.isfinite(x) or x <= 0:
        raise CameraError(f"{where}: {name!r} must be positive, got {v}")
    return x


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    return o
