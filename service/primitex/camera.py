"""Cameras: the camera JSON of DESIGN.md <-> pinhole intrinsics/extrinsics, lens distortion and GL matrices.

The camera looks down -Z with +Y up (OpenGL/glTF/Maya); image pixel (0, 0) is the top-left corner
of the top-left pixel, x right, y down. A point at camera coordinates (X, Y, Z), depth d = -Z, lands
at pixel (cx + fx X / d, cy - fy Y / d); with a lens distortion (OpenCV's Brown-Conrady model, DESIGN.md
"Camera lens distortion") the normalised coordinates (X / d, -Y / d) are distorted first.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from . import confine
from .errors import PrimitexError


class CameraError(PrimitexError, ValueError):
    """A camera file or camera that cannot be used; the message says which field is wrong."""


DISTORTION_MODEL = "opencv"
DISTORTION_COEFFICIENTS = ("k1", "k2", "p1", "p2", "k3")
# the keys a camera JSON may hold (DESIGN.md); "frames" only at the top level
CAMERA_KEYS = ("resolution", "focal_length_mm", "filmback_mm", "world_from_camera", "principal_point_offset_px",
               "distortion")
UNDISTORT_ITERATIONS, UNDISTORT_TOLERANCE = 30, 1e-12


@dataclass(frozen=True)
class Distortion:
    """OpenCV's Brown-Conrady lens distortion on normalised image coordinates (x = X / -Z, y = -Y / -Z, y down).

    Far outside the image the radial polynomial turns back (r (1 + k1 r^2 + ...) stops growing with r), and
    points beyond that radius would land inside the frame again: there the radial factor is held at its
    value at the turning radius (`fold_r2`), so the mapping keeps growing and those points land outside.
    """

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @property
    def coefficients(self) -> tuple[float, float, float, float, float]:
        """(k1, k2, p1, p2, k3), the shaders' order."""
        return self.k1, self.k2, self.p1, self.p2, self.k3

    @property
    def is_identity(self) -> bool:
        return not any(self.coefficients)

    @cached_property
    def fold_r2(self) -> float:
        """The smallest r^2 > 0 where d(r R(r^2))/dr = 1 + 3 k1 r^2 + 5 k2 r^4 + 7 k3 r^6 reaches 0 (inf if none)."""
        roots = np.roots([7.0 * self.k3, 5.0 * self.k2, 3.0 * self.k1, 1.0]) if any((self.k1, self.k2, self.k3)) \
            else np.zeros(0)
        real = roots[np.abs(roots.imag) < 1e-9].real if roots.size else roots
        pos = real[real > 0]
        return float(pos.min()) if pos.size else float("inf")

    def _radial(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The radial factor R and dR/d(r^2), with r^2 held at fold_r2 beyond it."""
        beyond = r2 > self.fold_r2
        s = np.minimum(r2, self.fold_r2)
        radial = 1.0 + s * (self.k1 + s * (self.k2 + s * self.k3))
        d_radial = np.where(beyond, 0.0, self.k1 + s * (2.0 * self.k2 + 3.0 * self.k3 * s))
        return radial, d_radial

    def apply(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted normalised coordinates (xd, yd) of undistorted ones (x, y)."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        r2 = x * x + y * y
        radial, _ = self._radial(r2)
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return xd, yd

    def jacobian(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """d(xd, yd)/d(x, y), (..., 2, 2)."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        radial, dr = self._radial(x * x + y * y)
        j = np.empty(np.shape(x) + (2, 2))
        j[..., 0, 0] = radial + 2.0 * x * x * dr + 2.0 * self.p1 * y + 6.0 * self.p2 * x
        j[..., 0, 1] = 2.0 * x * y * dr + 2.0 * self.p1 * x + 2.0 * self.p2 * y
        j[..., 1, 0] = j[..., 0, 1]
        j[..., 1, 1] = radial + 2.0 * y * y * dr + 6.0 * self.p1 * y + 2.0 * self.p2 * x
        return j

    def undistort(self, xd: np.ndarray, yd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised coordinates of distorted ones: Newton's method on `apply` from (xd, yd)."""
        xd, yd = np.asarray(xd, dtype=np.float64), np.asarray(yd, dtype=np.float64)
        x, y = xd.copy(), yd.copy()
        for _ in range(UNDISTORT_ITERATIONS):
            fx, fy = self.apply(x, y)
            ex, ey = fx - xd, fy - yd
            j = self.jacobian(x, y)
            det = j[..., 0, 0] * j[..., 1, 1] - j[..., 0, 1] * j[..., 1, 0]
            x = x - (j[..., 1, 1] * ex - j[..., 0, 1] * ey) / det
            y = y - (j[..., 0, 0] * ey - j[..., 1, 0] * ex) / det
            if max(float(np.abs(ex).max(initial=0.0)), float(np.abs(ey).max(initial=0.0))) < UNDISTORT_TOLERANCE:
                break
        return x, y

    def to_dict(self) -> dict[str, Any]:
        """The camera JSON's "distortion" object."""
        return {"model": DISTORTION_MODEL, **{k: float(getattr(self, k)) for k in DISTORTION_COEFFICIENTS}}

    @classmethod
    def from_dict(cls, d: Any, where: str = "<camera>") -> Distortion:
        """The "distortion" object of a camera JSON: "model": "opencv" and any of k1, k2, p1, p2, k3 (default 0)."""
        if not isinstance(d, dict):
            raise CameraError(f"{where}: 'distortion' must be an object with \"model\": \"opencv\" and "
                              f"{', '.join(DISTORTION_COEFFICIENTS)}")
        for k in d:
            if k != "model" and k not in DISTORTION_COEFFICIENTS:
                raise CameraError(f"{where}: unknown key {k!r} in 'distortion' (known: model, "
                                  f"{', '.join(DISTORTION_COEFFICIENTS)})")
        model = d.get("model", DISTORTION_MODEL)
        if model != DISTORTION_MODEL:
            raise CameraError(f"{where}: distortion model {model!r} is not supported (only {DISTORTION_MODEL!r}, "
                              "OpenCV's Brown-Conrady k1, k2, p1, p2, k3)")
        values = {}
        for k in DISTORTION_COEFFICIENTS:
            v = d.get(k, 0.0)
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                raise CameraError(f"{where}: distortion {k!r} must be a finite number, got {v!r}")
            values[k] = float(v)
        return cls(**values)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera at one frame, with an optional lens distortion (None: none)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    world_from_camera: np.ndarray  # (4, 4)
    distortion: Distortion | None = None

    @property
    def lens(self) -> Distortion | None:
        """The distortion when it moves any pixel, else None (the pinhole path)."""
        d = self.distortion
        return None if d is None or d.is_identity else d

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
        """World points (N, 3) -> pixel coordinates (N, 2) on the (distorted) plate and depth along the view axis."""
        pc = self.to_camera(points)
        d = -pc[:, 2]
        lens = self.lens
        with np.errstate(divide="ignore", invalid="ignore"):
            if lens is None:
                px = np.stack([self.cx + self.fx * pc[:, 0] / d, self.cy - self.fy * pc[:, 1] / d], axis=1)
            else:
                xd, yd = lens.apply(pc[:, 0] / d, -pc[:, 1] / d)
                px = np.stack([self.cx + self.fx * xd, self.cy + self.fy * yd], axis=1)
        return px, d

    def projection_jacobian(self, points: np.ndarray) -> np.ndarray:
        """d(pixel)/d(world point), (N, 2, 3), through the distortion when there is one."""
        m = self.camera_from_world[:3, :3]
        pc = self.to_camera(points)
        d = -pc[:, 2]
        lens = self.lens
        if lens is None:
            jc = np.zeros((len(pc), 2, 3))
            jc[:, 0, 0] = self.fx / d
            jc[:, 0, 2] = self.fx * pc[:, 0] / d**2
            jc[:, 1, 1] = -self.fy / d
            jc[:, 1, 2] = -self.fy * pc[:, 1] / d**2
            return jc @ m
        x, y = pc[:, 0] / d, -pc[:, 1] / d
        dq = np.zeros((len(pc), 2, 3))  # d(x, y)/d(X, Y, Z)
        dq[:, 0, 0] = 1.0 / d
        dq[:, 0, 2] = x / d
        dq[:, 1, 1] = -1.0 / d
        dq[:, 1, 2] = y / d
        jc = np.array([self.fx, self.fy])[None, :, None] * (lens.jacobian(x, y) @ dq)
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
        """The camera with its focal length scaled (the distortion, on normalised coordinates, kept)."""
        return replace(self, fx=self.fx * focal_scale, fy=self.fy * focal_scale,
                       world_from_camera=np.array(self.world_from_camera))

    def undistort_pixels(self, px: np.ndarray) -> np.ndarray:
        """Plate pixels (N, 2) -> where the same rays land on the undistorted (pinhole) image."""
        px = np.asarray(px, dtype=np.float64)
        xd, yd = (px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy
        lens = self.lens
        x, y = (xd, yd) if lens is None else lens.undistort(xd, yd)
        return np.stack([self.cx + self.fx * x, self.cy + self.fy * y], axis=1)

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
        check_keys(base, source)
        frames: dict[int, dict[str, Any]] = {}
        for k, v in frames_raw.items():
            try:
                fk = int(k)
            except ValueError:
                raise CameraError(f"{source}: frames key {k!r} is not a frame number") from None
            if not isinstance(v, dict):
                raise CameraError(f"{source}: frames[{k}] must be an object")
            check_keys(v, f"{source} frames[{k}]")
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


def check_keys(d: dict[str, Any], where: str = "<camera>") -> None:
    """Raise CameraError naming the first key of a camera JSON object that DESIGN.md does not define."""
    for key in d:
        if key not in CAMERA_KEYS:
            raise CameraError(f"{where}: unknown key {key!r} in the camera JSON (known: {', '.join(CAMERA_KEYS)}, "
                              "and 'frames' at the top level)")


def camera_from_dict(d: dict[str, Any], where: str = "<camera>") -> Camera:
    """Build a Camera from the DESIGN.md fields, with errors naming the field (unknown keys are errors too)."""
    check_keys(d, where)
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
    lens = Distortion.from_dict(d["distortion"], where) if "distortion" in d else None
    cam = Camera(w, h, f / fb[0] * w, f / fb[1] * h, w / 2 + ox, h / 2 + oy, m, lens)
    _check_no_fold(cam, where)
    return cam


def _check_no_fold(cam: Camera, where: str) -> None:
    """A distortion whose radial polynomial turns back inside the frame cannot be the plate's lens."""
    lens = cam.lens
    if lens is None or not np.isfinite(lens.fold_r2):
        return
    corners = np.array([[0.0, 0.0], [cam.width, 0.0], [0.0, cam.height], [cam.width, cam.height]])
    xd, yd = (corners[:, 0] - cam.cx) / cam.fx, (corners[:, 1] - cam.cy) / cam.fy
    reach = float(np.sqrt(lens.fold_r2)) * float(lens._radial(np.array(lens.fold_r2))[0])
    if reach <= float(np.hypot(xd, yd).max()):
        raise CameraError(f"{where}: the distortion's radial term (k1, k2, k3) turns back inside the frame "
                          f"(at {reach:.3f} focal lengths from the centre, the frame's corner is "
                          f"{float(np.hypot(xd, yd).max()):.3f}): check the coefficients' signs and units")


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
        **({"distortion": cam.distortion.to_dict()} if cam.distortion is not None else {}),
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
