"""OBJ rigs: a neutral OBJ with UVs plus a folder of per-target OBJs (same vertex count and order).

OBJ's `vt` has v growing upwards; the rig uses the glTF convention (v grows downwards), so UVs are
converted on read, v' = 1 - v, and back on write. Faces may be quads or n-gons (fan-triangulated from
their first corner). A position used with several UVs (a seam) becomes one rig vertex per distinct
(position index, UV index) pair, exactly like glTF; targets are split the same way. Rig vertices are
ordered by OBJ position index (a seam's copies adjacent, by UV index), so an OBJ whose positions each
have one UV keeps its vertex order. Positions not used by any face are dropped. `usemtl` names become
face groups (faces before any `usemtl` belong to none).
"""

from __future__ import annotations

import itertools
import os
import re
import warnings
from pathlib import Path

import numpy as np

from .. import confine
from .model import Param, Rig, RigError
from .validate import check_target_count, validate_rig

PathLike = str | os.PathLike


def _read_text(path: Path, what: str) -> str:
    try:
        return confine.read_text(path, errors="replace")
    except OSError as exc:
        raise RigError(f"{path}: cannot read {what} ({exc.strerror or exc})") from exc


def _floats(rows: list[list[str]], ncol: int, path: Path, what: str) -> np.ndarray:
    if not rows:
        return np.zeros((0, ncol))
    try:
        return np.array([r[:ncol] for r in rows], dtype=np.float64).reshape(len(rows), ncol)
    except ValueError as exc:
        raise RigError(f"{path}: bad {what} line ({exc})") from exc


_V_LINE = re.compile(r"^v[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)", re.MULTILINE)


def read_obj_positions(path: PathLike) -> np.ndarray:
    """The `v` positions of an OBJ file in file order, (N, 3) float64."""
    path = Path(path)
    text = _read_text(path, "OBJ")
    rows = _V_LINE.findall(text)
    flat = " ".join(itertools.chain.from_iterable(rows))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        arr = np.fromstring(flat, dtype=np.float64, sep=" ") if rows else np.zeros(0)
    if arr.size != 3 * len(rows):  # something did not parse: find it the slow way
        return _floats([list(r) for r in rows], 3, path, "'v'")
    n_v = sum(text.startswith(p) + text.count("\n" + p) for p in ("v ", "v\t"))
    if n_v != len(rows):
        raise RigError(f"{path}: a 'v' line has fewer than 3 coordinates")
    return arr.reshape(-1, 3)


def _parse_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, list[int]]]:
    """Positions (N,3), OBJ uvs (M,2, v up), corner pairs (F,3,2) [pos, uv] 0-based, groups (name -> faces)."""
    v_rows: list[list[str]] = []
    vt_rows: list[list[str]] = []
    tris: list[tuple[int, int, int, int, int, int]] = []
    groups: dict[str, list[int]] = {}
    current: str | None = None
    no_uv_faces = 0
    for lineno, raw in enumerate(_read_text(path, "OBJ").splitlines(), start=1):
        parts = raw.split()
        if not parts or parts[0].startswith("#"):
            continue
        tag = parts[0]
        if tag == "v":
            if len(parts) < 4:
                raise RigError(f"{path}:{lineno}: 'v' needs 3 coordinates")
            v_rows.append(parts[1:4])
        elif tag == "vt":
            if len(parts) < 3:
                raise RigError(f"{path}:{lineno}: 'vt' needs 2 coordinates")
            vt_rows.append(parts[1:3])
        elif tag == "usemtl":
            current = " ".join(parts[1:]) or None
        elif tag == "f":
            if len(parts) < 4:
                raise RigError(f"{path}:{lineno}: a face needs at least 3 corners")
            corners = []
            for tok in parts[1:]:
                fields = tok.split("/")
                try:
                    vi = int(fields[0])
                    ti = int(fields[1]) if len(fields) > 1 and fields[1] else 0
                except ValueError as exc:
                    raise RigError(f"{path}:{lineno}: bad face corner {tok!r}") from exc
                vi = vi - 1 if vi > 0 else len(v_rows) + vi
                if ti == 0:
                    ti = None
                else:
                    ti = ti - 1 if ti > 0 else len(vt_rows) + ti
                corners.append((vi, ti))
            if any(t is None for _, t in corners):
                no_uv_faces += 1
                continue
            for k in range(1, len(corners) - 1):  # fan
                a, b, c = corners[0], corners[k], corners[k + 1]
                if current is not None:
                    groups.setdefault(current, []).append(len(tris))
                tris.append((a[0], a[1], b[0], b[1], c[0], c[1]))
    if no_uv_faces:
        raise RigError(f"{path}: missing UVs: {no_uv_faces} faces have no 'vt' index (the rig needs UVs)")
    if not tris:
        raise RigError(f"{path}: the OBJ has no faces")
    pos = _floats(v_rows, 3, path, "'v'")
    uv = _floats(vt_rows, 2, path, "'vt'")
    corners = np.array(tris, dtype=np.int64).reshape(-1, 3, 2)
    for col, n, what in ((0, len(pos), "vertex"), (1, len(uv), "texture coordinate")):
        idx = corners[..., col]
        bad = np.flatnonzero(((idx < 0) | (idx >= n)).any(axis=1))
        if bad.size:
            raise RigError(f"{path}: {bad.size} faces reference a {what} index out of range (there are {n})")
    return pos, uv, corners, groups


def load_obj_set(neutral_obj: PathLike, targets_dir: PathLike | None = None, *, validate: bool = True) -> Rig:
    """Load a neutral OBJ and a folder of per-target OBJs (name = file stem) as a rig, and validate it.

    Deltas are target - neutral per OBJ vertex (same count and order required), split at UV seams
    like the neutral. One control per target, range [0, 1], default 0. UVs: v' = 1 - v (glTF convention).
    """
    neutral_obj = Path(neutral_obj)
    pos, uv, corners, groups = _parse_obj(neutral_obj)
    pairs = corners.reshape(-1, 2)
    # one rig vertex per distinct (position, uv) pair, ordered by position index then uv index
    uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3)
    pv, pt = uniq[:, 0], uniq[:, 1]
    vertices = pos[pv]
    uvs = np.column_stack([uv[pt, 0], 1.0 - uv[pt, 1]])

    names: list[str] = []
    deltas = np.zeros((0, len(vertices), 3), np.float32)
    if targets_dir is not None:
        targets_dir = Path(targets_dir)
        if not targets_dir.is_dir():
            raise RigError(f"{neutral_obj}: targets folder {targets_dir} does not exist")
        files = sorted(p for p in targets_dir.iterdir() if p.suffix.lower() == ".obj" and p.is_file())
        if not files:
            raise RigError(f"{neutral_obj}: no target OBJ files in {targets_dir}")
        names = [p.stem for p in files]
        deltas = np.empty((len(files), len(vertices), 3), np.float32)
        for k, p in enumerate(files):
            tp = read_obj_positions(p)
            check_target_count(p.stem, len(tp), len(pos), f"{neutral_obj} (target file {p})")
            deltas[k] = tp[pv] - vertices
    rig = Rig(
        vertices=vertices,
        uvs=uvs,
        faces=faces,
        target_names=names,
        deltas=deltas,
        params=[Param(t, 0.0, 1.0, 0.0, {t: 1.0}) for t in names],
        face_groups={g: np.asarray(ids, dtype=np.int64) for g, ids in groups.items()},
        name=neutral_obj.stem,
    )
    if validate:
        validate_rig(rig, str(neutral_obj))
    return rig


def _face_labels(rig: Rig) -> list[str | None]:
    label: list[str | None] = [None] * len(rig.faces)
    for g, ids in rig.face_groups.items():
        if g.startswith("primitive:"):
            continue
        for i in np.asarray(ids).tolist():
            if label[i] is None:
                label[i] = g
    return label


def save_obj(rig: Rig, path: PathLike, vertices: np.ndarray | None = None, *, uvs: bool = True) -> Path:
    """Write the rig's mesh (or `vertices` in its vertex order) as OBJ: v, vt (v' = 1 - v), f, usemtl."""
    path = Path(path)
    v = rig.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
    if v.shape != rig.vertices.shape:
        raise RigError(f"vertices must be {rig.vertices.shape}, got {v.shape}")
    lines = [f"# primitex rig {rig.name}"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in v.tolist()]
    if uvs:
        lines += [f"vt {u!r} {1.0 - w!r}" for u, w in rig.uvs.tolist()]
    labels = _face_labels(rig)
    current = None
    for (a, b, c), lab in zip((rig.faces + 1).tolist(), labels, strict=True):
        if lab != current and lab is not None:
            lines.append(f"usemtl {lab}")
        current = lab if lab is not None else current
        lines.append(f"f {a}/{a} {b}/{b} {c}/{c}" if uvs else f"f {a} {b} {c}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def save_obj_set(rig: Rig, neutral_path: PathLike, targets_dir: PathLike) -> tuple[Path, Path]:
    """Write the neutral OBJ and one OBJ per target (neutral + delta) into `targets_dir`."""
    neutral_path, targets_dir = Path(neutral_path), Path(targets_dir)
    save_obj(rig, neutral_path)
    targets_dir.mkdir(parents=True, exist_ok=True)
    for k, t in enumerate(rig.target_names):
        save_obj(rig, targets_dir / f"{t}.obj", rig.vertices + rig.deltas[k].astype(np.float64))
    return neutral_path, targets_dir
