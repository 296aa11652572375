"""Texture-space masks: per-texel weights from an image, material/primitive groups or UV rectangles.

A mask file is either an image (its first channel is the weight, resampled to each level) or a JSON:

    {"default": 1.0,
     "regions": [{"rect": [u0, v0, u1, v1], "weight": 0.0},      # UV box (glTF layout, v down)
                 {"group": "M_Eyes", "weight": 0.0},             # a material or "primitive:<mesh>/<i>"
                 {"image": "weights.exr", "weight": 1.0}]}       # multiplies by the image's channel 0

Regions apply in order: a rect or group sets the weight of its texels, an image multiplies.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import confine
from .errors import PrimitexError
from .plates import read_image
from .rig.model import Rig


class MaskError(PrimitexError, ValueError):
    """A mask that cannot be used; the message names the file and region."""


@dataclass
class TextureMask:
    """Weights over a rig's UV space, evaluated at any texture size."""

    default: float = 1.0
    regions: list[dict[str, Any]] = field(default_factory=list)
    source: str = "<mask>"
    _images: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    roots: confine.Roots | None = field(default=None, repr=False)  # mask images are read confined under these

    @classmethod
    def load(cls, path: str | Path, rig: Rig | None = None) -> TextureMask:
        """A mask from a JSON file or an image file."""
        path = Path(path)
        if not path.exists():
            raise MaskError(f"mask file not found: {path}")
        if path.suffix.lower() != ".json":
            return cls(1.0, [{"image": str(path), "weight": 1.0}], str(path), roots=confine.active_roots())
        try:
            data = json.loads(confine.read_text(path))
        except json.JSONDecodeError as e:
            raise MaskError(f"{path}: not valid JSON ({e})") from None
        except confine.OutsideRoots as e:
            raise MaskError(f"mask {path}: {e}") from None
        except UnicodeDecodeError:
            raise MaskError(f"{path}: not a mask JSON (not UTF-8 text)") from None
        mask = cls.from_dict(data, base=path.parent, source=str(path), rig=rig)
        mask.roots = confine.active_roots()
        return mask

    @classmethod
    def from_dict(cls, data: dict[str, Any], base: Path | None = None, source: str = "<mask>",
                  rig: Rig | None = None) -> TextureMask:
        if not isinstance(data, dict):
            raise MaskError(f"{source}: a mask JSON is an object with 'default' and 'regions'")
        unknown = set(data) - {"default", "regions"}
        if unknown:
            raise MaskError(f"{source}: unknown key(s) {sorted(unknown)}")
        regions = []
        for i, r in enumerate(data.get("regions", [])):
            where = f"{source}: regions[{i}]"
            if not isinstance(r, dict):
                raise MaskError(f"{where} must be an object")
            kinds = [k for k in ("rect", "group", "image") if k in r]
            if len(kinds) != 1:
                raise MaskError(f"{where} needs exactly one of 'rect', 'group', 'image'")
            w = r.get("weight", 1.0 if kinds[0] == "image" else 0.0)
            if not isinstance(w, int | float) or not np.isfinite(w) or w < 0:
                raise MaskError(f"{where}: weight must be a number >= 0, got {w!r}")
            entry: dict[str, Any] = {kinds[0]: r[kinds[0]], "weight": float(w)}
            if kinds[0] == "rect":
                box = r["rect"]
                if (not isinstance(box, list) or len(box) != 4 or
                        not all(isinstance(x, int | float) for x in box) or box[0] >= box[2] or box[1] >= box[3]):
                    raise MaskError(f"{where}: rect must be [u0, v0, u1, v1] with u0 < u1 and v0 < v1")
            elif kinds[0] == "group":
                if rig is not None and r["group"] not in rig.face_groups:
                    raise MaskError(f"{where}: the rig has no material or primitive {r['group']!r} "
                                    f"(it has: {', '.join(sorted(rig.face_groups)) or 'none'})")
            else:
                p = Path(r["image"])
                entry["image"] = str(p if p.is_absolute() or base is None else base / p)
                if not Path(entry["image"]).exists():
                    raise MaskError(f"{where}: mask image not found: {entry['image']}")
            regions.append(entry)
        default = data.get("default", 1.0)
        if not isinstance(default, int | float) or default < 0:
            raise MaskError(f"{source}: default must be a number >= 0")
        return cls(float(default), regions, source)

    def weights(self, size: int, rig: Rig, texel_triangles: np.ndarray | None = None) -> np.ndarray:
        """(size, size) float32 weights; `texel_triangles` (size, size) gives each texel's triangle (-1: none)."""
        c = (np.arange(size) + 0.5) / size
        uu, vv = np.meshgrid(c, c)
        out = np.full((size, size), self.default, dtype=np.float32)
        for r in self.regions:
            if "rect" in r:
                u0, v0, u1, v1 = r["rect"]
                out[(uu >= u0) & (uu <= u1) & (vv >= v0) & (vv <= v1)] = r["weight"]
            elif "group" in r:
                if texel_triangles is None:
                    raise MaskError("a group mask needs the level's UV raster")
                faces = rig.face_groups.get(r["group"])
                if faces is None:
                    raise MaskError(f"{self.source}: the rig has no material or primitive {r['group']!r}")
                member = np.zeros(len(rig.faces) + 1, dtype=bool)
                member[np.asarray(faces, dtype=np.int64)] = True
                out[member[texel_triangles]] = r["weight"]  # index -1 hits the spare False slot
            else:
                out *= np.float32(r["weight"]) * self._image(r["image"], size)
        return out

    def _image(self, path: str, size: int) -> np.ndarray:
        key = f"{path}@{size}"
        if key not in self._images:
            img = read_image(path, roots=self.roots)[:, :, 0].astype(np.float64)
            h, w = img.shape
            ys = np.clip(((np.arange(size) + 0.5) / size * h).astype(int), 0, h - 1)
            xs = np.clip(((np.arange(size) + 0.5) / size * w).astype(int), 0, w - 1)
            self._images[key] = np.clip(img[np.ix_(ys, xs)], 0, None).astype(np.float32)
        return self._images[key]
