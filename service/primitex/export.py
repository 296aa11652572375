"""Exports of a result JSON (DESIGN.md): CSV, Maya ASCII `.anim` curves, and a glTF copy of the rig animated.

* CSV: header ``frame,<param>...`` in the result's control order, one row per frame, frames ascending.
* Maya `.anim` (animImport/animExport ASCII, version 1.1): one curve per control on one node, keys at the
  result's frame numbers, linear tangents. Blendshape controls are ``unitless``; rigid rotate controls are
  ``angular`` (degrees) and rigid translate controls ``linear`` (centimetres, as the header says).
* USD (`.usda`/`.usdc`, export_usd.py; usd-core, the `usd` extra): the rig as a UsdSkel SkelRoot with one
  BlendShape per target and a SkelAnimation sampled at time codes equal to the frame numbers; the camera too.
* glTF: the rig's mesh and morph targets (`save_gltf`) with a LINEAR morph-weights animation whose weights are
  ``rig.target_weights(theta)`` (so controls that mix targets are converted), time = (frame - first) / fps.
  Rigid head controls become a translation + rotation animation of the mesh's node (about the rig's pivot).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import PrimitexError
from .rig.model import Rig, RigError

FORMATS = ("csv", "anim", "gltf", "usd")
_EXT_FORMAT = {".csv": "csv", ".anim": "anim", ".glb": "gltf", ".gltf": "gltf", ".usda": "usd", ".usdc": "usd",
               ".usd": "usd"}
# Maya timeUnit names for the common frame rates
_MAYA_TIME_UNITS = {15.0: "game", 24.0: "film", 25.0: "pal", 30.0: "ntsc", 48.0: "show", 50.0: "palf",
                    60.0: "ntscf"}


class ExportError(PrimitexError, ValueError):
    """A result file or export request that cannot be used; the message names the file, frame or control."""


@dataclass
class Result:
    """A result JSON in memory: control names, per-frame control values, per-frame stats."""

    params: list[str]
    frames: dict[int, dict[str, float]]
    stats: dict[int, Any] = field(default_factory=dict)
    source: str = "<result>"
    camera: dict[str, Any] | None = None  # the result's refined camera (camera JSON), when it has one

    @property
    def frame_numbers(self) -> list[int]:
        """The frames, ascending."""
        return sorted(self.frames)

    def matrix(self, rig: Rig | None = None) -> tuple[list[str], np.ndarray]:
        """Control names and a (frames, controls) value array in frame order.

        With a rig the columns are the rig's controls (unnamed ones at their defaults, unknown names an
        error); without one they are the result's `params`, each of which every frame must hold.
        """
        frames = self.frame_numbers
        if rig is not None:
            unknown = [n for n in self.params if n not in rig.param_names]
            if unknown:
                raise ExportError(f"{self.source}: control(s) {', '.join(map(repr, unknown))} are not in the rig "
                                  f"({len(rig.param_names)} controls): was it solved with another rig?")
            rows = []
            for f in frames:
                try:
                    rows.append(rig.params_from_dict(self.frames[f]))
                except RigError as exc:
                    raise ExportError(f"{self.source}: frame {f}: {exc}") from None
            return rig.param_names, np.array(rows, dtype=np.float64).reshape(len(frames), rig.n_params)
        out = np.zeros((len(frames), len(self.params)))
        for i, f in enumerate(frames):
            values = self.frames[f]
            for j, n in enumerate(self.params):
                if n not in values:
                    raise ExportError(f"{self.source}: frame {f} has no value for control {n!r}")
                out[i, j] = values[n]
        return list(self.params), out


def _number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ExportError(f"{where} must be a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ExportError(f"{where} is not finite ({v!r})")
    return x


def result_from_dict(doc: Any, source: str = "<result>") -> Result:
    """Validate a parsed result JSON (DESIGN.md) and return it as a Result."""
    if not isinstance(doc, dict):
        raise ExportError(f"{source}: a result JSON is an object with 'params', 'frames' and 'stats'")
    params = doc.get("params")
    if not isinstance(params, list) or not all(isinstance(p, str) for p in params):
        raise ExportError(f"{source}: 'params' must be a list of control names")
    if len(set(params)) != len(params):
        dup = sorted({p for p in params if params.count(p) > 1})
        raise ExportError(f"{source}: 'params' names {', '.join(map(repr, dup))} more than once")
    raw = doc.get("frames")
    if not isinstance(raw, dict):
        raise ExportError(f"{source}: 'frames' must map frame numbers to params objects")
    frames: dict[int, dict[str, float]] = {}
    for k, v in raw.items():
        try:
            f = int(k)
        except (TypeError, ValueError):
            raise ExportError(f"{source}: frames key {k!r} is not a frame number") from None
        if not isinstance(v, dict):
            raise ExportError(f"{source}: frame {k} must be an object of control values")
        frames[f] = {str(n): _number(x, f"{source}: frame {k}: control {n!r}") for n, x in v.items()}
        extra = [n for n in frames[f] if n not in params]
        if extra:
            raise ExportError(f"{source}: frame {k} names control(s) {', '.join(map(repr, extra))} "
                              "missing from 'params'")
    stats_raw = doc.get("stats", {}) or {}
    stats: dict[int, Any] = {}
    if isinstance(stats_raw, dict):
        for k, v in stats_raw.items():
            try:
                stats[int(k)] = v
            except (TypeError, ValueError):
                continue
    camera = doc.get("camera")
    return Result(list(params), frames, stats, source, camera if isinstance(camera, dict) else None)


def load_result(path: str | os.PathLike) -> Result:
    """Read and validate a result JSON file."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8-sig")  # a byte-order mark (some Windows editors) is fine
    except FileNotFoundError:
        raise ExportError(f"result file not found: {path}") from None
    except IsADirectoryError:
        raise ExportError(f"result {path} is a folder, not a result JSON file") from None
    except OSError as exc:
        raise ExportError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ExportError(f"{path} is not a result JSON file (not UTF-8 text; a .glb or other binary file?)") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ExportError(f"{path}: not valid JSON ({exc})") from None
    return result_from_dict(doc, str(path))


def write_text_atomic(path: Path, text: str) -> Path:
    """Write `text` to a temporary file beside `path`, then rename it over `path` (readers never see half)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _check_nonempty(result: Result) -> None:
    if not result.frames:
        raise ExportError(f"{result.source}: the result holds no frames")


# ---- CSV ------------------------------------------------------------------------------------------------
def csv_text(result: Result, rig: Rig | None = None) -> str:
    """The CSV export as a string: ``frame,<param>...`` then one row per frame, ascending."""
    _check_nonempty(result)
    names, values = result.matrix(rig)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", *names])
    for f, row in zip(result.frame_numbers, values, strict=True):
        w.writerow([f, *(repr(float(x)) for x in row)])
    return buf.getvalue()


def write_csv(result: Result, path: str | os.PathLike, rig: Rig | None = None) -> Path:
    """Write the CSV export."""
    return write_text_atomic(Path(path), csv_text(result, rig))


# ---- Maya .anim -----------------------------------------------------------------------------------------
def maya_time_unit(fps: float) -> str:
    """Maya's timeUnit name for a frame rate (film = 24, pal = 25, ntsc = 30, ..., else '<fps>fps')."""
    fps = float(fps)
    for rate, name in _MAYA_TIME_UNITS.items():
        if abs(fps - rate) < 1e-6:
            return name
    return f"{fps:g}fps"


def maya_name(name: str) -> str:
    """A valid Maya node/attribute name (letters, digits, underscores; not starting with a digit)."""
    s = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return s if s and not s[0].isdigit() else f"_{s}"


def _fmt(x: float) -> str:
    s = f"{x:.9g}"
    return "0" if s == "-0" else s


def anim_text(result: Result, rig: Rig | None = None, fps: float = 24.0, node: str = "primitex_rig") -> str:
    """The Maya ASCII animation (.anim, animImport format 1.1): one curve per control on `node`."""
    _check_nonempty(result)
    names, values = result.matrix(rig)
    frames = result.frame_numbers
    rigid = {p.name: p.rigid for p in rig.params if p.rigid} if rig is not None else {}
    node_name = maya_name(node)
    lines = [
        "animVersion 1.1;",
        "mayaVersion 2024;",
        f"timeUnit {maya_time_unit(fps)};",
        "linearUnit cm;",
        "angularUnit deg;",
        f"startTime {frames[0]};",
        f"endTime {frames[-1]};",
    ]
    for j, name in enumerate(names):
        kind = rigid.get(name)
        if kind is not None and kind.startswith("rotate"):
            output, scale = "angular", 1.0  # degrees, as rig JSON stores them
        elif kind is not None:
            output, scale = "linear", 100.0  # metres -> centimetres
        else:
            output, scale = "unitless", 1.0
        attr = maya_name(name)
        lines += [
            f"anim {attr} {attr} {node_name} 0 1 {j};",
            "animData {",
            "  input time;",
            f"  output {output};",
            "  weighted 0;",
            "  preInfinity constant;",
            "  postInfinity constant;",
            "  keys {",
        ]
        lines += [f"    {f} {_fmt(v * scale)} linear linear 1 1 0;" for f, v in zip(frames, values[:, j], strict=True)]
        lines += ["  }", "}"]
    return "\n".join(lines) + "\n"


def write_anim(result: Result, path: str | os.PathLike, rig: Rig | None = None, fps: float = 24.0,
               node: str = "primitex_rig") -> Path:
    """Write the Maya .anim export."""
    return write_text_atomic(Path(path), anim_text(result, rig, fps, node))


# ---- glTF -----------------------------------------------------------------------------------------------
def _quat_xyzw(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_quat()  # (x, y, z, w): glTF's order


def rigid_tracks(rig: Rig, thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Node translation (T, 3) and rotation quaternions (T, 4, xyzw) reproducing the rig's rigid motion.

    The rig moves vertices as X = R (B - pivot) + pivot + t, i.e. a node transform with rotation R and
    translation pivot + t - R pivot. Successive quaternions keep one sign so LINEAR (slerp) takes the short way.
    """
    trans = np.zeros((len(thetas), 3))
    quats = np.zeros((len(thetas), 4))
    for i, th in enumerate(thetas):
        r, t = rig.rigid_transform(th)
        trans[i] = rig.pivot + t - r @ rig.pivot
        q = _quat_xyzw(r)
        if i and np.dot(q, quats[i - 1]) < 0:
            q = -q
        quats[i] = q
    return trans, quats


def _read_gltf_doc(path: Path) -> tuple[dict[str, Any], bytearray, Path | None]:
    """(json, binary buffer 0, path of the external .bin or None for a .glb) of a file save_gltf wrote."""
    data = path.read_bytes()
    if data[:4] == b"glTF":
        n_json = struct.unpack_from("<I", data, 12)[0]
        doc = json.loads(data[20:20 + n_json].decode("utf-8"))
        off = 20 + n_json
        n_bin = struct.unpack_from("<I", data, off)[0]
        return doc, bytearray(data[off + 8:off + 8 + n_bin]), None
    doc = json.loads(data.decode("utf-8"))
    bin_path = path.parent / doc["buffers"][0]["uri"]
    return doc, bytearray(bin_path.read_bytes()), bin_path


def _write_gltf_doc(path: Path, doc: dict[str, Any], blob: bytearray, bin_path: Path | None) -> None:
    blob.extend(b"\0" * (-len(blob) % 4))
    doc["buffers"][0]["byteLength"] = len(blob)
    if bin_path is not None:
        bin_path.write_bytes(bytes(blob))
        path.write_text(json.dumps(doc, indent=1))
        return
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(js) + 8 + len(blob)))
        fh.write(struct.pack("<II", len(js), 0x4E4F534A))
        fh.write(js)
        fh.write(struct.pack("<II", len(blob), 0x004E4942))
        fh.write(bytes(blob))


def _add_node_animation(path: Path, translations: np.ndarray, rotations: np.ndarray) -> None:
    """Add translation + rotation channels of node 0 to the first animation of a glTF save_gltf wrote."""
    doc, blob, bin_path = _read_gltf_doc(path)
    anim = doc["animations"][0]
    t_input = anim["samplers"][0]["input"]
    for arr, kind, target in ((translations, "VEC3", "translation"), (rotations, "VEC4", "rotation")):
        data = np.ascontiguousarray(arr, dtype="<f4")
        blob.extend(b"\0" * (-len(blob) % 4))
        doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": data.nbytes})
        blob.extend(data.tobytes())
        doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126,
                                 "count": len(data), "type": kind})
        anim["samplers"].append({"input": t_input, "output": len(doc["accessors"]) - 1, "interpolation": "LINEAR"})
        anim["channels"].append({"sampler": len(anim["samplers"]) - 1, "target": {"node": 0, "path": target}})
    _write_gltf_doc(path, doc, blob, bin_path)


def gltf_animation(result: Result, rig: Rig, fps: float = 24.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (T,), morph-target weights (T, K) and control values (T, P) of the glTF export."""
    _check_nonempty(result)
    _, thetas = result.matrix(rig)
    frames = np.array(result.frame_numbers, dtype=np.float64)
    times = (frames - frames[0]) / float(fps)
    weights = np.array([rig.target_weights(th) for th in thetas]).reshape(len(frames), len(rig.target_names))
    return times, weights, thetas


def write_gltf(result: Result, rig: Rig, path: str | os.PathLike, fps: float = 24.0) -> Path:
    """Write a glTF copy of the rig (.glb, or .gltf + .bin) animated by the result."""
    path = Path(path)
    if not rig.target_names:
        raise ExportError("the rig has no morph targets: a glTF export animates morph-target weights")
    times, weights, thetas = gltf_animation(result, rig, fps)
    from .rig.gltf import save_gltf

    path.parent.mkdir(parents=True, exist_ok=True)
    glb = path.suffix.lower() != ".gltf"
    target = path.with_name(f".{path.stem}.tmp{os.getpid()}.glb") if glb else path
    try:
        save_gltf(rig, target, animation=(times, weights))
        if rig.rigid_index():
            trans, quats = rigid_tracks(rig, thetas)
            _add_node_animation(target, trans, quats)
        if glb:
            os.replace(target, path)
    finally:
        if glb and target.exists():
            target.unlink()
    return path


# ---- entry point ----------------------------------------------------------------------------------------
def format_for(path: str | os.PathLike, fmt: str | None) -> str:
    """The export format: `fmt` if given, else guessed from the output's extension."""
    if fmt is not None:
        if fmt not in FORMATS:
            raise ExportError(f"unknown export format {fmt!r} (use {', '.join(FORMATS)})")
        return fmt
    ext = Path(path).suffix.lower()
    if ext not in _EXT_FORMAT:
        raise ExportError(f"cannot tell the format from {Path(path).name!r}: give --format {'|'.join(FORMATS)}")
    return _EXT_FORMAT[ext]


def export(result: Result | str | os.PathLike, fmt: str | None, out: str | os.PathLike, rig: Rig | None = None,
           fps: float = 24.0, node: str = "primitex_rig", camera: Any | None = None) -> Path:
    """Export a result (object or file) as csv, anim, gltf or usd to `out`; returns the path written.

    `camera` (a CameraFile) goes into a USD export; without it a USD export carries the result's own camera
    (a refined one) when it has one."""
    res = result if isinstance(result, Result) else load_result(result)
    fmt = format_for(out, fmt)
    if not (math.isfinite(fps) and fps > 0):
        raise ExportError(f"--fps must be a positive number, got {fps}")
    if camera is not None and fmt != "usd":
        raise ExportError(f"only a USD export carries a camera, not --format {fmt}")
    if fmt == "csv":
        return write_csv(res, out, rig)
    if fmt == "anim":
        return write_anim(res, out, rig, fps, node)
    if rig is None:
        raise ExportError(f"--format {fmt} needs --rig RIG (the .glb/.gltf or rig JSON the result was solved with)")
    if fmt == "usd":
        from .export_usd import write_usd

        if camera is None and res.camera is not None:
            from .camera import CameraFile

            camera = CameraFile.from_dict(res.camera, f"{res.source}: camera")
        return write_usd(res, rig, out, fps, camera)
    return write_gltf(res, rig, out, fps)
