"""Cameras from other programs -> the camera JSON of DESIGN.md: a USD camera, or an OpenCV calibration file.

* USD (`.usd`, `.usda`, `.usdc`, `.usdz`; usd-core): a UsdGeomCamera's focal length, apertures and aperture
  offsets (tenths of a scene unit, converted with metersPerUnit) and its local-to-world transform. When the
  transform or the lens is animated, the camera at each authored time code becomes a per-frame override
  (`frames`), the time code being the frame number (scaled by framesPerSecond / timeCodesPerSecond when they
  differ); the base camera is the first frame's. The resolution comes from a render-settings (or render
  product) prim pointing at the camera, or is given.
* OpenCV (`cv2.FileStorage` YAML or JSON, as `calibrateCamera` results are saved): the camera matrix, the
  distortion coefficients and the image size; the extrinsic, which the calibration does not hold, is given
  separately as OpenCV's rvec/tvec (world -> camera, the camera looking down +Z with y down). OpenCV's pixel
  centres are integers, ours half-integers: cx, cy move by half a pixel.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .camera import CameraError, CameraFile

USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
OPENCV_SUFFIXES = (".yml", ".yaml", ".json")
# the names calibration tools give the three things an intrinsic calibration holds
MATRIX_KEYS = ("camera_matrix", "cameraMatrix", "K", "intrinsic_matrix", "intrinsics", "M")
DISTORTION_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "distortion", "D")
SIZE_KEYS = ("image_size", "imageSize", "image_resolution", "resolution")
OPENCV_ORDER = ("k1", "k2", "p1", "p2", "k3")  # then k4 k5 k6 (rational), s1..s4 (thin prism), tx ty (tilt)
CV_TO_GL = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes (x right, y down, z forward) -> ours (y up, -z forward)
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


# ---- OpenCV FileStorage ---------------------------------------------------------------------------------
def _matrix(node: dict[str, Any], where: str) -> np.ndarray:
    """An `opencv-matrix` node (rows, cols, dt, data) as a float array (rows, cols)."""
    try:
        rows, cols = int(node["rows"]), int(node["cols"])
        data = [float(x) for x in node["data"]]
    except (KeyError, TypeError, ValueError):
        raise CameraError(f"{where}: an opencv-matrix needs integer rows and cols and a list of numbers as data"
                          ) from None
    if len(data) != rows * cols:
        raise CameraError(f"{where}: the opencv-matrix says {rows}x{cols} but holds {len(data)} numbers")
    return np.array(data, dtype=np.float64).reshape(rows, cols)


def _matrices(doc: Any, where: str) -> Any:
    """`doc` with every opencv-matrix node (JSON form: a dict with type_id) replaced by an array."""
    if isinstance(doc, dict):
        if doc.get("type_id") == "opencv-matrix":
            return _matrix(doc, where)
        return {k: _matrices(v, f"{where}: {k}") for k, v in doc.items()}
    if isinstance(doc, list):
        return [_matrices(v, where) for v in doc]
    return doc


def _yaml(text: str, where: str) -> Any:
    """Parse FileStorage YAML: its `%YAML:1.0` header is not YAML 1.1, and `!!opencv-matrix` is its own tag."""
    import yaml

    class Loader(yaml.SafeLoader):
        """SafeLoader that builds opencv-matrix nodes."""

    def matrix(loader: yaml.SafeLoader, node: yaml.Node) -> dict[str, Any]:
        return {**loader.construct_mapping(node, deep=True), "type_id": "opencv-matrix"}

    Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", matrix)
    body = re.sub(r"\A\s*%YAML[: ]?1\.\d+[^\n]*\n", "", text)
    try:
        return yaml.load(body, Loader=Loader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise CameraError(f"{where}: not a readable OpenCV FileStorage YAML file ({' '.join(str(exc).split())})"
                          ) from None


def read_filestorage(path: str | Path) -> dict[str, Any]:
    """The top-level entries of a cv2.FileStorage YAML or JSON file, matrices as numpy arrays."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise CameraError(f"calibration file not found: {path}") from None
    except IsADirectoryError:
        raise CameraError(f"calibration {path} is a folder, not a file") from None
    except UnicodeDecodeError:
        raise CameraError(f"{path}: not an OpenCV FileStorage YAML/JSON file (not UTF-8 text)") from None
    if text.lstrip().startswith("<"):
        raise CameraError(f"{path}: an XML FileStorage file is not read: save the calibration as YAML or JSON")
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CameraError(f"{path}: not valid JSON ({exc})") from None
    else:
        doc = _yaml(text, str(path))
    if not isinstance(doc, dict):
        raise CameraError(f"{path}: an OpenCV FileStorage file is a mapping of named entries")
    return _matrices(doc, str(path))


def _pick(doc: dict[str, Any], keys: Sequence[str]) -> tuple[str, Any] | None:
    for k in keys:
        if k in doc:
            return k, doc[k]
    return None


def _image_size(doc: dict[str, Any], where: str, required: bool = True) -> tuple[int, int] | None:
    """The calibration's image size (width, height); None when it has none and it is not `required`."""
    if "image_width" in doc and "image_height" in doc:
        raw: Any = [doc["image_width"], doc["image_height"]]
    else:
        got = _pick(doc, SIZE_KEYS)
        if got is None and not required:
            return None
        if got is None:
            raise CameraError(f"{where}: no image size (image_width and image_height, or one of "
                              f"{', '.join(SIZE_KEYS)}); give it with --resolution WxH")
        raw = np.asarray(got[1]).reshape(-1).tolist()
    try:
        w, h = (int(x) for x in raw)
    except (TypeError, ValueError):
        raise CameraError(f"{where}: the image size must be two integers (width, height), got {raw}") from None
    if w <= 0 or h <= 0:
        raise CameraError(f"{where}: the image size {w}x{h} must be positive")
    return w, h


def _distortion(raw: Any, where: str) -> dict[str, Any]:
    """DESIGN.md's distortion dict from OpenCV's coefficient vector (4, 5, 8, 12 or 14 numbers)."""
    try:
        c = np.asarray(raw, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise CameraError(f"{where}: the distortion coefficients must be numbers") from None
    if len(c) not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(c)):
        raise CameraError(f"{where}: OpenCV gives 4, 5, 8, 12 or 14 finite distortion coefficients, got {len(c)}")
    if np.any(c[5:] != 0):
        raise CameraError(f"{where}: distortion coefficients after k3 (rational k4-k6, thin prism s1-s4, tilt) are "
                          "not zero; the camera JSON's model is OpenCV's k1, k2, p1, p2, k3 only")
    full = np.zeros(5)
    full[:min(5, len(c))] = c[:5]
    return {"model": "opencv", **{k: float(v) for k, v in zip(OPENCV_ORDER, full, strict=True)}}


def world_from_opencv(rvec: Sequence[float], tvec: Sequence[float], unit: float = 1.0) -> np.ndarray:
    """world_from_camera (ours) of an OpenCV extrinsic: X_cam = R(rvec) X_world + tvec, tvec in `unit` metres."""
    from scipy.spatial.transform import Rotation

    r = Rotation.from_rotvec(np.asarray(rvec, dtype=np.float64).reshape(3)).as_matrix()
    t = np.asarray(tvec, dtype=np.float64).reshape(3) * unit
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = CV_TO_GL @ r
    cam_from_world[:3, 3] = CV_TO_GL @ t
    return np.linalg.inv(cam_from_world)


def camera_from_opencv(path: str | Path, world_from_camera: np.ndarray, sensor_width_mm: float = 36.0,
                       resolution: tuple[int, int] | None = None) -> dict[str, Any]:
    """The camera JSON of an OpenCV calibration file, placed by `world_from_camera` (ours, metres).

    The filmback is `sensor_width_mm` wide and as high as the pixel aspect needs; the focal length follows
    from fx. Skew must be zero (the camera JSON has none). A `resolution` other than the calibration's scales
    the camera matrix to it (the same sensor area at another resolution).
    """
    where = str(path)
    doc = read_filestorage(path)
    got = _pick(doc, MATRIX_KEYS)
    if got is None:
        raise CameraError(f"{where}: no camera matrix (looked for {', '.join(MATRIX_KEYS)}; the file has "
                          f"{', '.join(map(str, doc)) or 'nothing'})")
    key, k = got
    k = np.asarray(k, dtype=np.float64) if not isinstance(k, np.ndarray) else k
    if k.shape != (3, 3) or not np.all(np.isfinite(k)):
        raise CameraError(f"{where}: {key} must be a finite 3x3 matrix, got shape {k.shape}")
    fx, fy, cx, cy, skew = k[0, 0], k[1, 1], k[0, 2], k[1, 2], k[0, 1]
    if fx <= 0 or fy <= 0 or not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
        raise CameraError(f"{where}: {key} is not a camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
                          "positive fx, fy")
    if abs(skew) > 1e-9 * fx:
        raise CameraError(f"{where}: {key} has skew {skew:g}; the camera JSON has no skew")
    calibrated = _image_size(doc, where, required=resolution is None)
    w, h = resolution if resolution is not None else calibrated
    if calibrated is not None and (w, h) != calibrated:
        # the same sensor area imaged at another resolution (proxies): K scales about the image's corner
        sx, sy = w / calibrated[0], h / calibrated[1]
        fx, fy, cx, cy = fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5
    if not (math.isfinite(sensor_width_mm) and sensor_width_mm > 0):
        raise CameraError(f"--sensor-width-mm must be a positive number, got {sensor_width_mm}")
    focal = fx / w * sensor_width_mm
    out: dict[str, Any] = {
        "resolution": [w, h], "focal_length_mm": float(focal),
        "filmback_mm": [float(sensor_width_mm), float(focal / fy * h)],
        "world_from_camera": np.asarray(world_from_camera, dtype=np.float64).tolist(),
        "principal_point_offset_px": [float(cx + 0.5 - w / 2), float(cy + 0.5 - h / 2)],
    }
    dist = _pick(doc, DISTORTION_KEYS)
    if dist is not None:
        out["distortion"] = _distortion(dist[1], f"{where}: {dist[0]}")
    CameraFile.from_dict(json.loads(json.dumps(out)), where)  # the result must be a camera the loader takes
    return out


def read_extrinsic(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(rvec, tvec) from a FileStorage YAML/JSON file holding `rvec` (or a 3x3 `R`) and `tvec` (or `T`)."""
    where = str(path)
    doc = read_filestorage(path)
    t = _pick(doc, ("tvec", "T", "t"))
    if "rvec" in doc:
        rvec = np.asarray(doc["rvec"], dtype=np.float64).reshape(-1)
    elif "R" in doc:
        from scipy.spatial.transform import Rotation

        r = np.asarray(doc["R"], dtype=np.float64)
        if r.shape != (3, 3) or not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise CameraError(f"{where}: R must be a 3x3 rotation matrix")
        rvec = Rotation.from_matrix(r).as_rotvec()
    else:
        raise CameraError(f"{where}: an extrinsic file holds rvec (or a 3x3 R) and tvec (OpenCV's world -> camera)")
    if t is None:
        raise CameraError(f"{where}: no tvec (or T) in the extrinsic file")
    tvec = np.asarray(t[1], dtype=np.float64).reshape(-1)
    if rvec.size != 3 or tvec.size != 3 or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        raise CameraError(f"{where}: rvec and tvec must be three finite numbers each")
    return rvec, tvec


# ---- USD ------------------------------------------------------------------------------------------------
def _frame_of(time: float, scale: float, where: str) -> int:
    f = time * scale
    if abs(f - round(f)) > 1e-6:
        raise CameraError(f"{where}: time code {time:g} is not on a frame (frame {f:g}); give --frames to sample "
                            "the camera at frame numbers")
    return int(round(f))


def _pxr_message(exc: BaseException) -> str:
    """The message of a pxr error without its C++ function and source location."""
    text = " ".join(str(exc).split())
    m = re.search(r" : '(.+?)'(?= Error in|$)", text)
    return (m.group(1) if m else text)[:300]


def camera_from_usd(path: str | Path, camera_path: str | None = None, resolution: tuple[int, int] | None = None,
                    frames: Sequence[int] | None = None) -> dict[str, Any]:
    """The camera JSON of a UsdGeomCamera: per-frame overrides at its authored time codes (or at `frames`)."""
    from . import usd

    usd.pxr()
    from pxr import Usd

    where = str(path)
    if not Path(path).is_file():
        raise CameraError(f"USD file not found: {path}")
    try:
        stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
    except Exception as exc:  # noqa: BLE001 - pxr raises Tf.ErrorException for any unreadable layer
        raise CameraError(f"{where}: not a readable USD file ({_pxr_message(exc)})") from None
    cam = usd.find_camera(stage, camera_path, where)
    where = f"{where}: {cam.GetPath()}"
    res = resolution or usd.render_resolution(stage, cam)
    if res is None:
        raise CameraError(f"{where}: the stage gives no resolution for the camera (no render settings point at "
                          "it): give --resolution WxH")
    scale = stage.GetFramesPerSecond() / stage.GetTimeCodesPerSecond()
    if frames is not None:
        times = [(int(f), f / scale) for f in frames]
    else:
        times = [(_frame_of(t, scale, where), t) for t in usd.camera_time_codes(cam)]
    if not times:  # nothing animated: one camera
        return usd.camera_dict_at(stage, cam, Usd.TimeCode.Default(), res, where)
    per_frame = {f: usd.camera_dict_at(stage, cam, Usd.TimeCode(t), res, f"{where} at time code {t:g}")
                 for f, t in times}
    first = min(per_frame)
    base = per_frame[first]
    out = dict(base)
    lens = [k for k in usd.LENS_FIELDS if any(d[k] != base[k] for d in per_frame.values())]
    out["frames"] = {str(f): {"world_from_camera": d["world_from_camera"], **{k: d[k] for k in lens}}
                     for f, d in sorted(per_frame.items())}
    return out

