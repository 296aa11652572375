"""Which faces of a loaded rig are tracked, and UV layouts tiled outside [0, 1].

* `select_groups`: track only the faces of the named face groups (materials, or ``primitive:<mesh>/<i>``), from
  the rig JSON's ``track`` list or ``--rig-primitives``. The rest (eyes, teeth, a hair card, glasses) are by
  default drawn for visibility only (``untracked: "occlude"``: they deform with the rig and hide the face where
  they are in front of it, but have no texels and their UVs are not used), or left out (``"omit"``: neither
  tracked nor drawn, for a primitive lying on the skin that would hide it, a second copy of the face say).
* `fit_uv_tiles`: a layout over several UV tiles (UDIM-like: u in [1, 2] for the second tile, or Khronos'
  MorphStressTest, whose one primitive's UVs lie outside [0, 1]) is mapped into [0, 1] by one uniform scale and shift
  (u' = (u - u0) / s, the same for v), which keeps it one-to-one wherever it was; a layout in a single tile
  is only shifted. Texture-space masks are drawn in that mapped space.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import numpy as np

from .model import Rig, RigError
from .validate import UV_TOLERANCE

#: Most UV tiles along u or v that `fit_uv_tiles` maps into [0, 1] (beyond, each tile gets too few texels).
MAX_UV_TILES = 10
#: What becomes of the primitives not tracked: drawn for visibility only, or left out.
UNTRACKED = ("occlude", "omit")


def select_groups(rig: Rig, names: Sequence[str], source: str, untracked: str = "occlude") -> Rig:
    """The rig tracking only the faces of the face groups `names`; the other faces become occluders
    (`untracked="occlude"`) or are left out with the vertices only they use (`"omit"`).

    An unknown name is a RigError listing the rig's groups."""
    if untracked not in UNTRACKED:
        raise RigError(f"{source}: untracked primitives must be {' or '.join(map(repr, UNTRACKED))}, "
                       f"got {untracked!r}")
    wanted = [str(n).strip() for n in names if str(n).strip()]
    if not wanted:
        raise RigError(f"{source}: no primitives or materials named to track")
    unknown = [n for n in wanted if n not in rig.face_groups]
    if unknown:
        known = ", ".join(repr(g) for g in rig.face_groups) or "none"
        raise RigError(f"{source}: no primitive or material {', '.join(map(repr, unknown))} to track "
                       f"(the rig's are {known})")
    keep = np.unique(np.concatenate([np.asarray(rig.face_groups[n], dtype=np.int64) for n in wanted]))
    if keep.size == len(rig.faces):
        return rig
    if untracked == "occlude":
        others = np.setdiff1d(np.arange(len(rig.faces)), keep)
        new_face = np.full(len(rig.faces), -1, dtype=np.int64)
        new_face[keep] = np.arange(keep.size)
        groups = {g: m[m >= 0] for g, ids in rig.face_groups.items()
                  if (m := new_face[np.asarray(ids, dtype=np.int64)]).size and (m >= 0).any()}
        return Rig(rig.vertices, rig.uvs, rig.faces[keep], list(rig.target_names), rig.deltas, list(rig.params),
                   rig.pivot, groups, rig.name, np.concatenate([rig.occluders, rig.faces[others]]))
    faces = rig.faces[keep]
    used, inverse = np.unique(faces, return_inverse=True)
    new_face = np.full(len(rig.faces), -1, dtype=np.int64)
    new_face[keep] = np.arange(keep.size)
    groups = {}
    for g, ids in rig.face_groups.items():
        mapped = new_face[np.asarray(ids, dtype=np.int64)]
        mapped = mapped[mapped >= 0]
        if mapped.size:
            groups[g] = mapped
    return Rig(rig.vertices[used], rig.uvs[used], inverse.reshape(-1, 3).astype(np.int32), list(rig.target_names),
               rig.deltas[:, used], list(rig.params), rig.pivot, groups, rig.name)  # occluders: none kept


def uv_tiles(uvs: np.ndarray) -> tuple[int, int, int, int]:
    """(u0, v0, tiles along u, tiles along v) of the integer UV tiles a layout spans (float noise tolerated)."""
    lo = np.floor(uvs.min(axis=0) + UV_TOLERANCE)
    hi = np.ceil(uvs.max(axis=0) - UV_TOLERANCE)
    n = np.maximum(hi - lo, 1)
    return int(lo[0]), int(lo[1]), int(n[0]), int(n[1])


def fit_uv_tiles(rig: Rig, source: str) -> Rig:
    """The rig with UVs spread over several tiles (or one tile other than [0, 1]) mapped into [0, 1]; a one-line
    warning says how. UVs already in [0, 1], non-finite ones and more than MAX_UV_TILES tiles are left as they are
    (for `validate_rig` to report)."""
    used = np.unique(rig.faces) if len(rig.faces) else np.zeros(0, np.int64)
    if not used.size or not (used < len(rig.uvs)).all():
        return rig
    uv = rig.uvs[used]  # the tracked triangles' UVs (an occluder's own vertices have no texels)
    if not np.isfinite(uv).all():
        return rig
    if uv.min() >= -UV_TOLERANCE and uv.max() <= 1.0 + UV_TOLERANCE:
        return rig
    u0, v0, nu, nv = uv_tiles(uv)
    scale = max(nu, nv)
    if scale > MAX_UV_TILES:
        return rig
    mapped = (rig.uvs - np.array([u0, v0], dtype=np.float64)) / scale
    mapped = np.clip(np.nan_to_num(mapped), 0.0, 1.0)  # float noise at the tiles' edges
    how = "shifted into [0, 1]" if scale == 1 else f"mapped into [0, 1] at 1/{scale} scale"
    warnings.warn(f"{source}: UVs span {nu}x{nv} tile(s) from u {u0}, v {v0} ({_span(uv)}): {how} "
                  "(texture-space masks are drawn in that space)", stacklevel=2)
    return Rig(rig.vertices, mapped, rig.faces, list(rig.target_names), rig.deltas, list(rig.params), rig.pivot,
               dict(rig.face_groups), rig.name, rig.occluders)


def _span(uv: np.ndarray) -> str:
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return f"u {_g(lo[0])}..{_g(hi[0])}, v {_g(lo[1])}..{_g(hi[1])}"


def _g(x: float) -> str:
    return f"{x:.4g}" if math.isfinite(x) else str(x)


def prepare_faces(rig: Rig, track: Sequence[str] | None, source: str, untracked: str = "occlude") -> Rig:
    """The rig as it is tracked: only the groups in `track` (when given; the others as `untracked` says),
    UV tiles mapped into [0, 1]."""
    if track is not None:
        rig = select_groups(rig, track, source, untracked)
    return fit_uv_tiles(rig, source)
