"""Rig JSON (DESIGN.md) and `load_rig`, which opens any rig file by its extension.

```json
{"mesh": "face.glb",
 "params": [{"name": "jawOpen", "min": 0, "max": 1, "default": 0, "targets": {"jawOpen": 1.0}},
            {"name": "head_ry", "min": -30, "max": 30, "rigid": "rotate_y"}],
 "pivot": [0.0, 0.0, 0.0]}
```
`mesh` (relative to the JSON file's folder) is a .glb/.gltf, or an .obj with `targets_dir` (also
relative) holding one OBJ per target. Without `params`, there is one control per target, as for a
glTF alone. A control has `targets` ({target: weight}) or `rigid` (rotate_x/y/z in degrees,
translate_x/y/z in metres); `default` is 0 clipped into [min, max] when absent; blendshape controls
default to min 0, max 1; rigid controls must give min and max.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from .. import confine
from .gltf import read_gltf, save_gltf
from .model import RIGID_KINDS, Param, Rig, RigError
from .obj import load_obj_set, save_obj_set
from .select import prepare_faces
from .validate import validate_rig

PathLike = str | os.PathLike
_PARAM_KEYS = {"name", "min", "max", "default", "targets", "rigid"}
_TOP_KEYS = {"mesh", "targets_dir", "params", "pivot", "name", "track", "untracked"}


def _number(value: Any, what: str, src: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise RigError(f"{src}: {what} must be a finite number, got {value!r}")
    return float(value)


def _param(item: Any, i: int, src: str) -> Param:
    if not isinstance(item, dict):
        raise RigError(f"{src}: params[{i}] must be an object, got {type(item).__name__}")
    name = item.get("name")
    if not isinstance(name, str) or not name:
        raise RigError(f"{src}: params[{i}] needs a non-empty string 'name'")
    where = f"control {name!r}"
    extra = sorted(set(item) - _PARAM_KEYS)
    if extra:
        raise RigError(f"{src}: {where}: unknown key(s) {', '.join(map(repr, extra))} (allowed: {sorted(_PARAM_KEYS)})")
    rigid = item.get("rigid")
    targets = item.get("targets")
    if rigid is not None and targets is not None:
        raise RigError(f"{src}: {where} has both 'targets' and 'rigid'; a control is one or the other")
    if rigid is None and targets is None:
        raise RigError(f"{src}: {where} drives nothing: give 'targets' {{target: weight}} or 'rigid' ({RIGID_KINDS})")
    if rigid is not None:
        if rigid not in RIGID_KINDS:
            raise RigError(f"{src}: {where}: unknown rigid kind {rigid!r} (use one of {', '.join(RIGID_KINDS)})")
        for key in ("min", "max"):
            if key not in item:
                raise RigError(f"{src}: {where}: a rigid control needs '{key}' (degrees or metres)")
        weights: dict[str, float] = {}
    else:
        if not isinstance(targets, dict) or not targets:
            raise RigError(f"{src}: {where}: 'targets' must be a non-empty object {{target: weight}}")
        weights = {str(t): _number(w, f"{where} weight of target {t!r}", src) for t, w in targets.items()}
    lo = _number(item.get("min", 0.0), f"{where} 'min'", src)
    hi = _number(item.get("max", 1.0), f"{where} 'max'", src)
    if not lo < hi:
        raise RigError(f"{src}: {where}: min {lo} must be below max {hi}")
    default = _number(item["default"], f"{where} 'default'", src) if "default" in item else float(np.clip(0.0, lo, hi))
    if not lo <= default <= hi:
        raise RigError(f"{src}: {where}: default {default} is outside [{lo}, {hi}]")
    return Param(name, lo, hi, default, weights, rigid)


def _targets_dir_for(obj: Path) -> Path | None:
    for cand in (obj.with_name(f"{obj.stem}_targets"), obj.with_name("targets")):
        if cand.is_dir():
            return cand
    return None


def _load_obj_auto(obj: Path, targets_dir: Path | None, src: str) -> Rig:
    if targets_dir is None:
        targets_dir = _targets_dir_for(obj)
        if targets_dir is None:
            raise RigError(
                f"{src}: no targets folder for {obj}: looked for {obj.with_name(obj.stem + '_targets')} "
                f"and {obj.with_name('targets')} (a folder of one OBJ per morph target)"
            )
    return load_obj_set(obj, targets_dir, validate=False)


def _track_list(value: Any, src: str) -> list[str]:
    if not isinstance(value, list) or not value or not all(isinstance(n, str) and n.strip() for n in value):
        raise RigError(f"{src}: 'track' must be a list of the primitives or materials to track, e.g. "
                       "[\"skin\", \"primitive:head/0\"]")
    return list(value)


def load_rig_json(path: PathLike, track: list[str] | None = None, untracked: str | None = None) -> Rig:
    """Load and validate a rig JSON: mesh (.glb/.gltf, or .obj + targets_dir), params, pivot, `track` (the face
    groups, primitives or materials, to track) and `untracked` ("occlude": the others are drawn for visibility
    only, the default; "omit": left out). `track` and `untracked` given here override the file's."""
    path = Path(path)
    src = str(path)
    try:
        doc = json.loads(confine.read_text(path))
    except OSError as exc:
        raise RigError(f"{src}: cannot read the rig JSON ({exc.strerror or exc})") from exc
    except UnicodeDecodeError:
        raise RigError(f"{src}: not a rig JSON (not UTF-8 text)") from None
    except json.JSONDecodeError as exc:
        raise RigError(f"{src}: not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from exc
    if not isinstance(doc, dict):
        raise RigError(f"{src}: a rig JSON is an object with 'mesh' and 'params'")
    extra = sorted(set(doc) - _TOP_KEYS)
    if extra:
        raise RigError(f"{src}: unknown key(s) {', '.join(map(repr, extra))} (allowed: {sorted(_TOP_KEYS)})")
    mesh = doc.get("mesh")
    if not isinstance(mesh, str) or not mesh:
        raise RigError(f"{src}: 'mesh' must name the mesh file (.glb, .gltf or .obj), relative to this file")
    mesh_path = path.parent / mesh
    if not mesh_path.is_file():
        raise RigError(f"{src}: mesh file {mesh_path} does not exist")
    ext = mesh_path.suffix.lower()
    if ext in (".glb", ".gltf"):
        if "targets_dir" in doc:
            raise RigError(f"{src}: 'targets_dir' is only for OBJ meshes ({mesh} is glTF)")
        base = read_gltf(mesh_path)
    elif ext == ".obj":
        tdir = doc.get("targets_dir")
        if tdir is not None and not isinstance(tdir, str):
            raise RigError(f"{src}: 'targets_dir' must be a folder path")
        base = _load_obj_auto(mesh_path, path.parent / tdir if tdir else None, src)
    else:
        raise RigError(f"{src}: mesh {mesh!r} has an unsupported extension {ext!r} (use .glb, .gltf or .obj)")

    params = base.params
    if "params" in doc:
        items = doc["params"]
        if not isinstance(items, list):
            raise RigError(f"{src}: 'params' must be a list of controls")
        params = [_param(item, i, src) for i, item in enumerate(items)]
        names = [p.name for p in params]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise RigError(f"{src}: duplicate control names: {', '.join(map(repr, dup))}")
        known = set(base.target_names)
        for p in params:
            unknown = [t for t in p.targets if t not in known]
            if unknown:
                raise RigError(
                    f"{src}: control {p.name!r} names unknown target(s) {', '.join(map(repr, unknown))} "
                    f"({mesh} has {len(known)} targets)"
                )
    pivot = doc.get("pivot", [0.0, 0.0, 0.0])
    if not isinstance(pivot, list) or len(pivot) != 3:
        raise RigError(f"{src}: 'pivot' must be [x, y, z] in metres, got {pivot!r}")
    pivot = [_number(x, "pivot coordinate", src) for x in pivot]
    name = doc.get("name", path.stem)
    if track is None and "track" in doc:
        track = _track_list(doc["track"], src)
    if untracked is None:
        untracked = doc.get("untracked", "occlude")
    try:
        rig = Rig(base.vertices, base.uvs, base.faces, base.target_names, base.deltas, params, np.array(pivot),
                  base.face_groups, str(name))
    except RigError as exc:
        raise RigError(f"{src}: {exc}") from exc
    rig = prepare_faces(rig, track, src, untracked)
    validate_rig(rig, src)
    return rig


def rig_json_dict(rig: Rig, mesh: str, targets_dir: str | None = None) -> dict[str, Any]:
    """The rig JSON document of a rig whose mesh is stored at `mesh` (a path relative to the JSON)."""
    params = []
    for p in rig.params:
        d: dict[str, Any] = {"name": p.name, "min": float(p.min), "max": float(p.max), "default": float(p.default)}
        if p.rigid is not None:
            d["rigid"] = p.rigid
        else:
            d["targets"] = {t: float(w) for t, w in p.targets.items()}
        params.append(d)
    doc: dict[str, Any] = {"mesh": mesh}
    if targets_dir is not None:
        doc["targets_dir"] = targets_dir
    doc["params"] = params
    doc["pivot"] = [float(x) for x in rig.pivot]
    return doc


def _relative(target: Path, start: Path) -> str:
    try:
        return Path(os.path.relpath(target.resolve(), start.resolve())).as_posix()
    except ValueError:  # another drive
        return target.resolve().as_posix()


def save_rig_json(
    rig: Rig,
    path: PathLike,
    mesh_path: PathLike,
    *,
    targets_dir: PathLike | None = None,
    write_mesh: bool = False,
) -> Path:
    """Write a rig JSON for `rig` referring to `mesh_path` (relative paths are relative to the JSON's folder).

    With `write_mesh`, the mesh is written too: glTF via `save_gltf`, OBJ via `save_obj_set`
    (targets into `targets_dir`, default `<stem>_targets/` beside the OBJ). An OBJ mesh is written into
    the JSON with its targets folder (`targets_dir`, or that default). Returns the JSON's path.
    """
    path, mesh_path = Path(path), Path(mesh_path)
    if not mesh_path.is_absolute():
        mesh_path = path.parent / mesh_path
    ext = mesh_path.suffix.lower()
    if ext not in (".glb", ".gltf", ".obj"):
        raise RigError(f"mesh {mesh_path} must be .glb, .gltf or .obj")
    tdir = None
    if ext == ".obj":
        tdir = Path(targets_dir) if targets_dir is not None else mesh_path.with_name(f"{mesh_path.stem}_targets")
        if not tdir.is_absolute():
            tdir = path.parent / tdir
        if write_mesh:
            save_obj_set(rig, mesh_path, tdir)
    elif write_mesh:
        save_gltf(rig, mesh_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = rig_json_dict(rig, _relative(mesh_path, path.parent), _relative(tdir, path.parent) if tdir else None)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def load_rig(path: PathLike, track: list[str] | None = None, untracked: str | None = None) -> Rig:
    """Load and validate a rig by extension: .glb/.gltf (glTF), .json (rig JSON), .obj (+ targets folder).

    An .obj alone takes its targets from a sibling folder `<stem>_targets/`, else `targets/`. `track` names the
    primitives or materials to track, `untracked` what becomes of the rest ("occlude", the default: drawn for
    visibility only; "omit": left out; `primitex.rig.select`); UVs over several tiles are mapped into [0, 1].
    """
    path = Path(path)
    ext = path.suffix.lower()
    if not path.exists():
        raise RigError(f"{path}: rig file does not exist")
    if ext in (".glb", ".gltf"):
        rig = read_gltf(path)
    elif ext == ".json":
        return load_rig_json(path, track, untracked)
    elif ext == ".obj":
        rig = _load_obj_auto(path, None, str(path))
    else:
        raise RigError(f"{path}: unknown rig file type {ext!r} (use .glb, .gltf, .json or .obj)")
    rig = prepare_faces(rig, track, str(path), untracked or "occlude")
    validate_rig(rig, str(path))
    return rig
