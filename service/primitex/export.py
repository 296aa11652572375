"""Exports of a result JSON (DESIGN.md): CSV, Maya ASCII `.anim` curves, and a glTF copy of the rig animated.

* CSV: header ``frame,<param>...`` in the result's control order, one row per frame, frames ascending.
* Maya `.anim` (animImport/animExport ASCII, version 1.1): one curve per control, keys at the result's frame
  numbers, linear tangents, the time unit Maya's own name for the fps. Blendshape controls are ``unitless``
  attributes of one node; rigid head controls drive that (or another) node's ``rotate.rotateX``... (degrees)
  and ``translate.translateX``... (in the file's linearUnit, centimetres by default).
* glTF: the rig's own glTF file (nodes, materials, textures and images kept: `export_gltf`), or for an OBJ rig
  (or `bare`) a copy of its mesh and morph targets (`save_gltf`), with a LINEAR morph-weights animation whose
  weights are ``rig.target_weights(theta)`` (so controls that mix targets are converted), time = (frame - first)
  / fps, the first frame and fps in the animation's ``extras.primitex``. Rigid head controls become a
  translation + rotation animation of the mesh's node (about the rig's pivot).
* USD (`.usda`/`.usdc`, export_usd.py; usd-core, the `usd` extra): the rig as a UsdSkel SkelRoot with one
  BlendShape per target and a SkelAnimation sampled at time codes equal to the frame numbers; the camera too.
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
# Maya's time units. The animImport/animExport format documents `timeUnit [game|film|pal|ntsc|show|palf|ntscf|
# hour|min|sec|millisec]` ("ANIM file format", Maya help, e.g. help.autodesk.com/cloudhelp/2016/ENU/Maya/files/
# GUID-87541258-2463-497A-A3D7-3DEA4C852644.htm); the other frame rates are Maya's MTime units (OpenMaya.MTime:
# k2FPS ... k6000FPS, and from Maya 2017 k23_976FPS, k29_97FPS, k47_952FPS, k59_94FPS, k90FPS, k119_88FPS;
# help.autodesk.com/cloudhelp/2026/CHS/MAYA-API-REF/py_ref/class_open_maya_1_1_m_time.html), which
# `currentUnit -time` names "<rate>fps". A rate with no Maya unit is an error, never a made-up name.
MAYA_NAMED_TIME_UNITS = {"game": 15.0, "film": 24.0, "pal": 25.0, "ntsc": 30.0, "show": 48.0, "palf": 50.0,
                         "ntscf": 60.0}
_MAYA_INTEGER_FPS = (2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 40, 75, 80, 90, 100, 120, 125, 150, 200, 240, 250, 300, 375,
                     400, 500, 600, 750, 1200, 1500, 2000, 3000, 6000)
# NTSC rates: Maya's names, and the exact rate (n * 1000 / 1001) each stands for
_MAYA_NTSC_FPS = {"23.976fps": 24000 / 1001, "29.97fps": 30000 / 1001, "47.952fps": 48000 / 1001,
                  "59.94fps": 60000 / 1001, "119.88fps": 120000 / 1001}
MAYA_TIME_UNITS: dict[str, float] = {**MAYA_NAMED_TIME_UNITS, **{f"{n}fps": float(n) for n in _MAYA_INTEGER_FPS},
                                     **_MAYA_NTSC_FPS}
# the animImport format's linear units, and how many of each a metre is
MAYA_LINEAR_UNITS = {"mm": 1000.0, "cm": 100.0, "m": 1.0, "km": 0.001, "in": 1 / 0.0254, "ft": 1 / 0.3048,
                     "yd": 1 / 0.9144, "mi": 1 / 1609.344}
# rigid head controls -> the transform's channels (Maya's long attribute names)
_MAYA_CHANNELS = {"rotate_x": ("rotate.rotateX", "rotateX"), "rotate_y": ("rotate.rotateY", "rotateY"),
                  "rotate_z": ("rotate.rotateZ", "rotateZ"), "translate_x": ("translate.translateX", "translateX"),
                  "translate_y": ("translate.translateY", "translateY"),
                  "translate_z": ("translate.translateZ", "translateZ")}


def maya_time_unit(fps: float) -> str:
    """Maya's timeUnit name for a frame rate (film = 24, pal = 25, ntsc = 30, 23.976fps, 120fps, ...).

    An NTSC rate may be given rounded (23.976 or 23.98, 29.97, 59.94) or exactly (24000/1001); a rate Maya has no
    unit for is an ExportError listing the ones it has."""
    fps = float(fps)
    for name, rate in MAYA_TIME_UNITS.items():
        tol = 1e-6 * rate if name not in _MAYA_NTSC_FPS else 0.005  # 23.976 or 23.98 for 24000/1001
        if abs(fps - rate) <= tol:
            return name
    named = ", ".join(f"{r:g} ({n})" for n, r in MAYA_NAMED_TIME_UNITS.items())
    raise ExportError(f"--fps {fps:g} has no Maya time unit: use {named}, "
                      f"{', '.join(_MAYA_NTSC_FPS).replace('fps', '')} or "
                      f"{', '.join(map(str, _MAYA_INTEGER_FPS))}")


def maya_name(name: str) -> str:
    """A valid Maya node/attribute name (letters, digits, underscores; not starting with a digit)."""
    s = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return s if s and not s[0].isdigit() else f"_{s}"


def maya_node_name(node: str) -> str:
    """A Maya node name or DAG path kept as given: namespaces (`ns:face`) and parents (`rig|ns:face`) stay.

    Each name between the `|` and `:` separators is made valid as `maya_name` does (spaces become `_`);
    an empty name (`rig||face`, `face:`) is an error."""
    if not node.strip():
        raise ExportError("--node must name a Maya node, got an empty name")
    parts = re.split(r"([|:])", node.strip())
    out = []
    for i, part in enumerate(parts):
        if part in ("|", ":"):
            out.append(part)
        elif part:
            out.append(maya_name(part))
        elif i != 0:  # only a leading '|' (absolute path) or ':' (root namespace) may have nothing before it
            raise ExportError(f"--node {node!r}: empty name between separators")
    return "".join(out)


def _fmt(x: float) -> str:
    s = f"{x:.9g}"
    return "0" if s == "-0" else s


@dataclass(frozen=True)
class AnimCurve:
    """One .anim curve: the attribute's full and leaf names, its node, its output unit and scale from rig units."""

    attr: str
    leaf: str
    node: str
    output: str
    scale: float
    control: str


def anim_curves(names: list[str], rig: Rig | None, node: str, head_node: str | None = None,
                linear_unit: str = "cm") -> list[AnimCurve]:
    """The .anim curve of each control: blendshape controls as unitless attributes on `node`, head controls
    (rigid, rig/model.py) as the transform channels rotate.rotateX... (degrees) and translate.translateX...
    (in `linear_unit`, from the rig's metres) of `head_node` (default `node`).

    Two controls whose Maya names collide ("Key 1" and "Key_1") are an error, not two curves for one attribute."""
    if linear_unit not in MAYA_LINEAR_UNITS:
        raise ExportError(f"--linear-unit {linear_unit!r} is not a Maya linear unit "
                          f"(use {', '.join(MAYA_LINEAR_UNITS)})")
    node_name = maya_node_name(node)
    head_name = maya_node_name(head_node) if head_node else node_name
    rigid = {p.name: p.rigid for p in rig.params if p.rigid} if rig is not None else {}
    curves: list[AnimCurve] = []
    seen: dict[tuple[str, str], str] = {}
    for name in names:
        kind = rigid.get(name)
        if kind is not None:
            attr, leaf = _MAYA_CHANNELS[kind]
            scale = 1.0 if kind.startswith("rotate") else MAYA_LINEAR_UNITS[linear_unit]
            curve = AnimCurve(attr, leaf, head_name, "angular" if kind.startswith("rotate") else "linear", scale, name)
        else:
            attr = maya_name(name)
            curve = AnimCurve(attr, attr, node_name, "unitless", 1.0, name)
        key = (curve.node, curve.leaf)
        if key in seen:
            raise ExportError(f"controls {seen[key]!r} and {name!r} both become Maya attribute "
                              f"{curve.node}.{curve.leaf}: rename one in the rig")
        seen[key] = name
        curves.append(curve)
    return curves


def anim_text(result: Result, rig: Rig | None = None, fps: float = 24.0, node: str = "primitex_rig",
              head_node: str | None = None, linear_unit: str = "cm") -> str:
    """The Maya ASCII animation (.anim, animImport format 1.1): one curve per control (see `anim_curves`)."""
    _check_nonempty(result)
    time_unit = maya_time_unit(fps)
    names, values = result.matrix(rig)
    curves = anim_curves(names, rig, node, head_node, linear_unit)
    frames = result.frame_numbers
    lines = [
        "animVersion 1.1;",
        "mayaVersion 2024;",
        f"timeUnit {time_unit};",
        f"linearUnit {linear_unit};",
        "angularUnit deg;",
        f"startTime {frames[0]};",
        f"endTime {frames[-1]};",
    ]
    for j, c in enumerate(curves):
        lines += [
            f"anim {c.attr} {c.leaf} {c.node} 0 1 {j};",
            "animData {",
            "  input time;",
            f"  output {c.output};",
            "  weighted 0;",
            "  preInfinity constant;",
            "  postInfinity constant;",
            "  keys {",
        ]
        lines += [f"    {f} {_fmt(v * c.scale)} linear linear 1 1 0;"
                  for f, v in zip(frames, values[:, j], strict=True)]
        lines += ["  }", "}"]
    return "\n".join(lines) + "\n"


def write_anim(result: Result, path: str | os.PathLike, rig: Rig | None = None, fps: float = 24.0,
               node: str = "primitex_rig", head_node: str | None = None, linear_unit: str = "cm") -> Path:
    """Write the Maya .anim export."""
    return write_text_atomic(Path(path), anim_text(result, rig, fps, node, head_node, linear_unit))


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


def _add_frame_extras(path: Path, first_frame: int, fps: float) -> None:
    """Record the first frame and fps in the first animation's extras (glTF time starts at 0)."""
    doc, blob, bin_path = _read_gltf_doc(path)
    doc["animations"][0]["extras"] = {"primitex": {"first_frame": int(first_frame), "fps": float(fps),
                                                   "time": "(frame - first_frame) / fps"}}
    _write_gltf_doc(path, doc, blob, bin_path)


def gltf_animation(result: Result, rig: Rig, fps: float = 24.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (T,), morph-target weights (T, K) and control values (T, P) of the glTF export."""
    _check_nonempty(result)
    _, thetas = result.matrix(rig)
    frames = np.array(result.frame_numbers, dtype=np.float64)
    times = (frames - frames[0]) / float(fps)
    weights = np.array([rig.target_weights(th) for th in thetas]).reshape(len(frames), len(rig.target_names))
    return times, weights, thetas


def write_gltf(result: Result, rig: Rig, path: str | os.PathLike, fps: float = 24.0,
               source: str | os.PathLike | None = None) -> Path:
    """Write the rig animated by the result (.glb, or .gltf + .bin): a copy of `source`, the rig's own glTF file,
    with every node, material, texture and image kept (`export_gltf`), or without one a copy of its mesh."""
    path = Path(path)
    if not rig.target_names:
        raise ExportError("the rig has no morph targets: a glTF export animates morph-target weights")
    times, weights, thetas = gltf_animation(result, rig, fps)
    from .rig.gltf import save_gltf

    path.parent.mkdir(parents=True, exist_ok=True)
    glb = path.suffix.lower() != ".gltf"
    target = path.with_name(f".{path.stem}.tmp{os.getpid()}.glb") if glb else path
    try:
        if source is not None:
            from .export_gltf import write_onto_source

            write_onto_source(Path(source), target, rig, times, weights, thetas, result.frame_numbers[0], fps)
        else:
            save_gltf(rig, target, animation=(times, weights))
            _add_frame_extras(target, result.frame_numbers[0], fps)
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
           fps: float = 24.0, node: str = "primitex_rig", head_node: str | None = None,
           linear_unit: str = "cm", camera: Any | None = None, source: str | os.PathLike | None = None) -> Path:
    """Export a result (object or file) as csv, anim, gltf or usd to `out`; returns the path written.

    `camera` (a CameraFile) goes into a USD export; without it a USD export carries the result's own camera
    (a refined one) when it has one. `source` is the rig's own glTF file, which a glTF export is made onto."""
    res = result if isinstance(result, Result) else load_result(result)
    fmt = format_for(out, fmt)
    if not (math.isfinite(fps) and fps > 0):
        raise ExportError(f"--fps must be a positive number, got {fps}")
    if camera is not None and fmt != "usd":
        raise ExportError(f"only a USD export carries a camera, not --format {fmt}")
    if fmt == "csv":
        return write_csv(res, out, rig)
    if fmt == "anim":
        return write_anim(res, out, rig, fps, node, head_node, linear_unit)
    if rig is None:
        raise ExportError(f"--format {fmt} needs --rig RIG (the .glb/.gltf or rig JSON the result was solved with)")
    if fmt == "usd":
        from .export_usd import write_usd

        if camera is None and res.camera is not None:
            from .camera import CameraFile

            camera = CameraFile.from_dict(res.camera, f"{res.source}: camera")
        return write_usd(res, rig, out, fps, camera)
    return write_gltf(res, rig, out, fps, source)
