"""Plate sequences through OpenImageIO: frame ranges, sequence patterns, colourspaces, image I/O.

Frames are ints (negative allowed). A pattern names one file per frame with a single frame token in
its file name: ``####`` (padding = number of ``#``), ``%04d`` / ``%d`` (printf), ``@@@@`` (one padding
character per ``@``, as in Nuke and fileseq). A name without a token is a single literal file.

Pixels come back as float32 ``(H, W, C)`` arrays with row 0 at the top of the image, the EXR display
window filled in (zeros outside the data window) and any file orientation applied. Values are as
stored in the file (8/16-bit scaled to 0..1, alpha left unassociated), unless a colourspace is named,
in which case they are converted to linear Rec.709 with OCIO (``ImageBufAlgo.colorconvert``).
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import operator
import os
import re
import uuid
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from . import confine
from .errors import PrimitexError

__all__ = [
    "PlateError",
    "PlateLayerError",
    "PlateSequence",
    "check_plate",
    "convert_colorspace",
    "colour_channels",
    "format_frames",
    "layer_names",
    "linear_colorspace",
    "parse_frames",
    "read_image",
    "resolve_colorspace",
    "write_image",
    "write_preview",
]

#: Upper bound on the number of frames one range expression may expand to (guards against typos).
MAX_FRAMES = 1_000_000

# Output formats: extension -> (default pixel type, allowed pixel types), as OIIO's writers store them.
_WRITE_FORMATS: dict[str, tuple[str, frozenset[str]]] = {
    ".exr": ("float", frozenset({"half", "float"})),
    ".dpx": ("uint16", frozenset({"uint8", "uint16", "float"})),
    ".tif": ("uint16", frozenset({"uint8", "uint16", "float"})),
    ".tiff": ("uint16", frozenset({"uint8", "uint16", "float"})),
    ".png": ("uint8", frozenset({"uint8", "uint16"})),
    ".jpg": ("uint8", frozenset({"uint8"})),
    ".jpeg": ("uint8", frozenset({"uint8"})),
}
_DTYPE_NAMES = {
    "uint8": "uint8",
    "uint16": "uint16",
    "float16": "half",
    "half": "half",
    "float32": "float",
    "float": "float",
}
_CHANNEL_NAMES = {1: ("Y",), 2: ("Y", "A"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}

_CHANNEL_ALIASES = {"RED": "R", "GREEN": "G", "BLUE": "B", "ALPHA": "A"}

_FRAME_TOKEN = re.compile(r"^(-?\d+)(?:-(-?\d+)(?:x(-?\d+))?)?$")
_PATTERN_TOKEN = re.compile(r"#+|@+|%\d*d")


def all_finite(a: np.ndarray) -> bool:
    """No NaN or infinity in `a` (its min and max are finite: NaN propagates through both; twice as fast as
    np.isfinite over a plate)."""
    return a.size == 0 or bool(np.isfinite(a.min()) and np.isfinite(a.max()))


class PlateError(PrimitexError, ValueError):
    """A plate, sequence, frame range or colourspace problem, with a message meant for the user.

    ``missing``, ``unreadable`` and ``mismatched`` carry the details of a failed ``PlateSequence.check``.
    """

    def __init__(
        self,
        message: str,
        *,
        missing: Sequence[Path] = (),
        unreadable: dict[Path, str] | None = None,
        mismatched: dict[Path, tuple[int, int]] | None = None,
    ) -> None:
        super().__init__(message)
        self.missing = list(missing)
        self.unreadable = dict(unreadable or {})
        self.mismatched = dict(mismatched or {})


class PlateLayerError(PlateError):
    """A plate without the colour channels asked for: no such layer, or only layers and no layer named."""


# ----------------------------------------------------------------------------------------------------------------
# Frame ranges


def parse_frames(spec: str) -> list[int]:
    """Parse a frame range such as ``1001-1100``, ``1001-1100x2`` or ``1001,1005,1010-1020`` into sorted unique ints."""
    if not isinstance(spec, str):
        raise PlateError(f"frame range must be a string, got {type(spec).__name__}")
    if not spec.strip():
        raise PlateError("empty frame range (expected e.g. 1001-1100, 1001-1100x2 or 1001,1005,1010-1020)")
    frames: set[int] = set()
    for raw in spec.split(","):
        token = raw.strip()
        if not token:
            raise PlateError(f"empty item in frame range {spec!r} (stray comma?)")
        m = _FRAME_TOKEN.match(token)
        if m is None:
            raise PlateError(
                f"bad frame range item {token!r} in {spec!r} (expected N, A-B or A-BxSTEP, e.g. 1001-1100x2)"
            )
        start = int(m.group(1))
        end = int(m.group(2)) if m.group(2) is not None else start
        step = int(m.group(3)) if m.group(3) is not None else 1
        if end < start:
            raise PlateError(f"reversed frame range {token!r} in {spec!r}: {end} comes before {start}")
        if step <= 0:
            raise PlateError(f"frame step must be a positive integer, got {step} in {token!r}")
        count = (end - start) // step + 1
        if len(frames) + count > MAX_FRAMES:
            raise PlateError(f"frame range {token!r} is too long (more than {MAX_FRAMES} frames)")
        frames.update(range(start, end + 1, step))
    return sorted(frames)


def format_frames(frames: Iterable[int]) -> str:
    """Write frames back as the shortest range expression ``parse_frames`` reads (e.g. [1,2,3,5] -> ``1-3,5``)."""
    values = sorted({operator.index(f) for f in frames})
    parts: list[str] = []
    i = 0
    while i < len(values):
        j = i
        if i + 1 < len(values):
            step = values[i + 1] - values[i]
            while j + 1 < len(values) and values[j + 1] - values[j] == step:
                j += 1
            run = j - i + 1
            if step == 1 and run >= 2:
                parts.append(f"{values[i]}-{values[j]}")
                i = j + 1
                continue
            if run >= 3:
                parts.append(f"{values[i]}-{values[j]}x{step}")
                i = j + 1
                continue
        parts.append(str(values[i]))
        i += 1
    return ",".join(parts)


def _frame_list(frames: Iterable[int] | str) -> list[int]:
    """Normalise a frame range string or an iterable of ints to sorted unique ints."""
    if isinstance(frames, str):
        return parse_frames(frames)
    try:
        values = sorted({operator.index(f) for f in frames})
    except TypeError as exc:
        raise PlateError(f"frames must be integers or a range string like 1001-1100: {exc}") from None
    if not values:
        raise PlateError("empty frame list")
    return values


# ----------------------------------------------------------------------------------------------------------------
# Colourspaces


@functools.lru_cache(maxsize=1)
def _color_config() -> oiio.ColorConfig:
    """The OCIO config OIIO uses ($OCIO if set, else OCIO's built-in default), built once per process."""
    return oiio.ColorConfig()


def _norm(name: str) -> str:
    return re.sub(r"[^a-z0-9]", "", name.lower())


def resolve_colorspace(name: str) -> str:
    """Canonical OCIO colourspace name for a name, alias or role (``sRGB``, ``linear``, ...); PlateError if unknown."""
    config = _color_config()
    names = list(config.getColorSpaceNames())
    if isinstance(name, str) and name.strip():
        resolved = config.resolve(name.strip())
        if resolved in names:
            return resolved
    # Suggest the names that contain what was typed, then the closest spellings, then a few common ones.
    wanted = _norm(str(name))
    close: list[str] = []
    if wanted:
        close += [n for n in names if wanted in _norm(n)]
        close += difflib.get_close_matches(str(name), names, n=5, cutoff=0.4)
    common = [n for n in ("sRGB Encoded Rec.709 (sRGB)", "Linear Rec.709 (sRGB)", "ACEScg", "Raw") if n in names]
    suggestions = list(dict.fromkeys(close[:5] + common))
    shown = ", ".join(repr(s) for s in suggestions)
    raise PlateError(
        f"unknown plate colourspace {name!r}; try one of {shown} "
        f"({len(names)} colourspaces in OCIO config {config.configname()!r}; aliases such as 'sRGB' and 'linear' work)"
    )


def linear_colorspace() -> str:
    """The linear colourspace plates are converted to: linear Rec.709 primaries, else the config's scene_linear."""
    config = _color_config()
    names = set(config.getColorSpaceNames())
    for candidate in ("lin_rec709", "Linear Rec.709 (sRGB)", "scene_linear", "linear"):
        resolved = config.resolve(candidate)
        if resolved in names:
            return resolved
    raise PlateError(f"OCIO config {config.configname()!r} has no linear colourspace (lin_rec709 or scene_linear)")


def _make_buf(array: np.ndarray, names: Sequence[str] | None = None, alpha: int = -1) -> oiio.ImageBuf:
    """An in-memory float ImageBuf holding an (H, W, C) array."""
    h, w, c = array.shape
    spec = oiio.ImageSpec(w, h, c, oiio.FLOAT)
    if names is not None and len(names) == c:
        spec.channelnames = tuple(names)
    spec.alpha_channel = alpha
    buf = oiio.ImageBuf(spec)
    if not buf.set_pixels(oiio.ROI(0, w, 0, h, 0, 1, 0, c), np.ascontiguousarray(array, dtype=np.float32)):
        raise PlateError(f"cannot build an image buffer: {buf.geterror()}")
    return buf


def convert_colorspace(
    array: np.ndarray,
    from_space: str,
    to_space: str | None = None,
    *,
    alpha: int | None = None,
    associated: bool = False,
) -> np.ndarray:
    """Convert an (H, W, C) float array between OCIO colourspaces (default target: linear Rec.709), alpha untouched."""
    src_name = resolve_colorspace(from_space)
    dst_name = resolve_colorspace(to_space) if to_space is not None else linear_colorspace()
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or not 1 <= arr.shape[2] <= 4:
        raise PlateError(f"colour conversion needs an (H, W, 1..4) array, got shape {np.shape(array)}")
    if src_name == dst_name:
        return arr.copy()
    c = arr.shape[2]
    if alpha is None:
        alpha = {2: 1, 4: 3}.get(c, -1)
    colour_idx = [i for i in range(c) if i != alpha][:3]
    colour = arr[:, :, colour_idx]
    if 0 <= alpha < c and associated:
        # Premultiplied pixels: convert the colour itself, then premultiply again (alpha 0 left as it is).
        a = arr[:, :, alpha : alpha + 1]
        colour = np.where(a > 0, colour / np.where(a > 0, a, 1.0), colour)
    # OIIO treats a 2-channel buffer as two colour channels, so the colour goes through on its own.
    buf = _make_buf(colour)
    out = oiio.ImageBufAlgo.colorconvert(buf, src_name, dst_name, False)
    if out.has_error:
        raise PlateError(f"colour conversion {src_name!r} -> {dst_name!r} failed: {out.geterror()}")
    converted = np.asarray(out.get_pixels(oiio.FLOAT), dtype=np.float32).reshape(colour.shape)
    if 0 <= alpha < c and associated:
        a = arr[:, :, alpha : alpha + 1]
        converted = np.where(a > 0, converted * a, converted)
    result = arr.copy()
    result[:, :, colour_idx] = converted
    return result


# ----------------------------------------------------------------------------------------------------------------
# Reading


@contextlib.contextmanager
def _open(path: Path, roots: confine.Roots | None = None) -> Iterator[oiio.ImageInput]:
    """A file opened for reading (alpha as stored, no premultiplication), confined under `roots` when given: OIIO
    reads the descriptor checked by `confine.opened`, not the path again."""
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    try:
        with confine.opened(path, roots) as name:
            inp = oiio.ImageInput.open(name, config)
            if inp is None:
                raise PlateError(oiio.geterror() or f"OpenImageIO cannot open {path}")
            try:
                yield inp
            finally:
                inp.close()
    except confine.OutsideRoots as exc:
        raise PlateError(str(exc)) from None


def _display_size(spec: oiio.ImageSpec) -> tuple[int, int]:
    """(width, height) of the displayed image: the display window, swapped for 90-degree orientations."""
    w = spec.full_width or spec.width
    h = spec.full_height or spec.height
    if spec.get_int_attribute("Orientation", 1) in (5, 6, 7, 8):
        w, h = h, w
    return w, h


#: Part names of a multi-part EXR whose first part is the plate when no layer is named (Nuke's main part: rgba).
DEFAULT_PARTS = ("", "rgba", "rgb", "beauty")


def _choose_part(inp: oiio.ImageInput, layer: str | None, where: str) -> tuple[int, oiio.ImageSpec, tuple[str, ...]]:
    """(subimage, its spec, its channel names) of the part a plate is read from.

    A single-part image: part 0. A multi-part EXR: with `layer`, the part holding ``layer.R``... or the part
    named `layer` (its channels then read as ``layer.R``...); without, part 0 when it is unnamed or the main
    part (DEFAULT_PARTS), else a PlateLayerError listing the parts, never a silent pick of one."""
    specs = []
    while inp.seek_subimage(len(specs), 0):
        specs.append(inp.spec())
    inp.seek_subimage(0, 0)
    if not specs:
        raise PlateError(f"{where} has no image")
    names = [tuple(s.channelnames) for s in specs]
    if len(specs) == 1:
        return 0, specs[0], names[0]
    parts = [str(s.getattribute("name") or "") for s in specs]
    if layer is None:
        if parts[0].lower() in DEFAULT_PARTS:
            return 0, specs[0], names[0]
        raise PlateLayerError(f"{where} has {len(specs)} parts and none is the main one: name the layer to read "
                              f"with --plate-layer (its layers are {_all_layers(parts, names)})")
    prefix = layer.upper() + "."
    for i, ns in enumerate(names):
        if any(n.upper().startswith(prefix) for n in ns):
            return i, specs[i], ns
    for i, part in enumerate(parts):
        if part.lower() == layer.lower():
            return i, specs[i], tuple(f"{layer}.{n}" for n in names[i])
    raise PlateLayerError(f"{where} has no layer {layer!r}: its layers are {_all_layers(parts, names)}")


def _all_layers(parts: Sequence[str], names: Sequence[Sequence[str]]) -> str:
    found = [p for p in parts if p] + [lay for ns in names for lay in layer_names(ns)]
    return ", ".join(repr(x) for x in dict.fromkeys(found)) or "none"


def _probe(path: Path, roots: confine.Roots | None = None, layer: str | None = None) -> tuple[int, int]:
    """Open only the header of a file and return its display (width, height); its channels must hold the colour
    a plate is read from (`colour_channels`, of the part `_choose_part` picks)."""
    with _open(path, roots) as inp:
        _, spec, names = _choose_part(inp, layer, "the image")
        if spec.deep:
            raise PlateError("deep images are not supported as plates")
        colour_channels(names, spec.alpha_channel, spec.nchannels, layer, "the image")
        return _display_size(spec)


def _read(path: Path, roots: confine.Roots | None = None, layer: str | None = None
          ) -> tuple[np.ndarray, tuple[str, ...], int, bool]:
    """Read a part (subimage 0, or the one of `layer` in a multi-part EXR: `_choose_part`) as float32 (H, W, C),
    top row first; also channel names, alpha index, alpha associated."""
    if not path.is_file():
        raise PlateError(f"plate not found: {path}" if not path.exists() else f"not a file: {path}")
    with contextlib.ExitStack() as stack:
        try:
            inp = stack.enter_context(_open(path, roots))
        except PlateError as exc:
            raise PlateError(f"cannot read {path}: {exc}") from None
        part, spec, names = _choose_part(inp, layer, str(path))
        if spec.deep or spec.depth > 1:
            raise PlateError(f"cannot read {path}: deep and volume images are not supported")
        data = inp.read_image(part, 0, 0, spec.nchannels, "float")
        if data is None:
            raise PlateError(f"cannot read {path}: {inp.geterror() or oiio.geterror() or 'read failed'}")
        alpha = spec.alpha_channel
        associated = not spec.get_int_attribute("oiio:UnassociatedAlpha", 0)
        orientation = spec.get_int_attribute("Orientation", 1)
        data = np.asarray(data, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
        full = (spec.full_x, spec.full_y, spec.full_width, spec.full_height)
        if spec.full_width and full != (spec.x, spec.y, spec.width, spec.height):
            # EXR data window smaller/offset from the display window: place it in the full frame, zeros outside.
            float_spec = oiio.ImageSpec(spec)
            float_spec.set_format(oiio.FLOAT)  # hold the float pixels without re-quantising them
            buf = oiio.ImageBuf(float_spec)
            roi = oiio.ROI(spec.x, spec.x + spec.width, spec.y, spec.y + spec.height, 0, 1, 0, spec.nchannels)
            buf.set_pixels(roi, np.ascontiguousarray(data))
            data = np.asarray(buf.get_pixels(oiio.FLOAT, spec.roi_full), dtype=np.float32)
            data = data.reshape(spec.full_height, spec.full_width, spec.nchannels)
        if orientation != 1:
            buf = _make_buf(data, names, alpha)
            buf.specmod().attribute("Orientation", orientation)
            out = oiio.ImageBufAlgo.reorient(buf)
            if out.has_error:
                raise PlateError(f"cannot reorient {path}: {out.geterror()}")
            w, h = out.spec().width, out.spec().height
            data = np.asarray(out.get_pixels(oiio.FLOAT), dtype=np.float32).reshape(h, w, spec.nchannels)
    return np.ascontiguousarray(data, dtype=np.float32), names, alpha, associated


def check_plate(path: str | Path, layer: str | None = None) -> tuple[int, int]:
    """Read a whole plate as the solve will (colour channels of `layer` or the plain ones, gray replicated) and
    return its (width, height); PlateError when it cannot be read, has no such colour channels or holds NaN or
    infinite pixels (an upload is checked so, not the solve)."""
    path = Path(path)
    data, names, alpha, _ = _read(path, None, layer)
    rgb = _rgb(data, names, alpha, layer=layer, where="the image")
    if not all_finite(rgb):
        bad = int((~np.isfinite(rgb)).any(axis=-1).sum())
        raise PlateError(f"{bad} pixel(s) hold NaN or infinite values")
    return int(rgb.shape[1]), int(rgb.shape[0])


def _apply_colorspace(data: np.ndarray, colorspace: str | None, alpha: int, associated: bool) -> np.ndarray:
    if colorspace is None:
        return data
    return convert_colorspace(data, colorspace, alpha=alpha, associated=associated)


def layer_names(names: Sequence[str]) -> list[str]:
    """The layers of a multi-layer image's channels, in file order: ``diffuse.R`` is channel R of layer
    ``diffuse`` (the part before the last dot; ``a.b.R`` is of layer ``a.b``)."""
    return list(dict.fromkeys(n.rsplit(".", 1)[0] for n in names if "." in n.strip(".")))


def _describe_layers(names: Sequence[str]) -> str:
    layers = layer_names(names)
    plain = [n for n in names if "." not in n]
    shown = ", ".join(repr(n) for n in layers) or "none"
    return f"its layers are {shown}" + (f" (and channels {', '.join(plain)})" if plain else "")


def colour_channels(names: Sequence[str], alpha: int, nchannels: int, layer: str | None = None,
                    where: str = "plate") -> tuple[list[int], int]:
    """(indices of R, G, B, alpha index or -1) of the channels a plate is read from.

    With `layer`: that layer's R, G, B (or Y, replicated) and A. Without: the plain R, G, B (or Y) and A; an image
    whose colour is only in layers (``albedo.R``, ``diffuse.R``: no plain R, G, B) is a PlateError listing its
    layers, never a silent pick of one. Images without channel names: the first three non-alpha channels
    (gray replicated)."""
    upper = [n.upper() for n in names] if len(names) == nchannels else []
    if layer is not None:
        prefix = layer.upper() + "."
        sub: dict[str, int] = {}
        for i, n in enumerate(upper):
            rest = n[len(prefix):]
            if n.startswith(prefix) and "." not in rest:  # diffuse.R, or diffuse.red as some writers spell it
                sub.setdefault(_CHANNEL_ALIASES.get(rest, rest), i)
        a = sub.get("A", -1)
        if all(k in sub for k in ("R", "G", "B")):
            return [sub["R"], sub["G"], sub["B"]], a
        if "Y" in sub:
            return [sub["Y"]] * 3, a
        raise PlateLayerError(f"{where} has no layer {layer!r} with R, G, B (or Y) channels: {_describe_layers(names)}")
    if all(k in upper for k in ("R", "G", "B")):
        return [upper.index(k) for k in ("R", "G", "B")], (upper.index("A") if "A" in upper else alpha)
    if "Y" in upper:  # a gray plate (beside layers of its own, a depth.Z say)
        return [upper.index("Y")] * 3, (upper.index("A") if "A" in upper else alpha)
    if upper and layer_names(names):
        raise PlateLayerError(f"{where} has no plain R, G, B channels: name the layer to read with --plate-layer "
                         f"({_describe_layers(names)})")
    colour = [i for i in range(nchannels) if i != alpha and (not upper or upper[i] not in ("A", "ALPHA"))]
    if not colour:
        colour = [0]
    return (colour[:3] if len(colour) >= 3 else [colour[0]] * 3), alpha


def _rgb(data: np.ndarray, names: Sequence[str], alpha: int, associated: bool = False, colorspace: str | None = None,
         layer: str | None = None, where: str = "plate") -> np.ndarray:
    """Three colour channels of an (H, W, C) array (`colour_channels`), converted to linear when a colourspace is
    named (with their alpha, so associated alpha is handled)."""
    idx, a = colour_channels(names, alpha, data.shape[2], layer, where)
    if colorspace is not None:
        picked = list(dict.fromkeys(idx))
        cols = picked + ([a] if a >= 0 else [])
        conv = convert_colorspace(data[:, :, cols], colorspace, alpha=len(picked) if a >= 0 else -1,
                                  associated=associated)
        return np.ascontiguousarray(conv[:, :, [picked.index(i) for i in idx]], dtype=np.float32)
    return np.ascontiguousarray(data[:, :, idx], dtype=np.float32)


def read_image(path: str | Path, colorspace: str | None = None, roots: confine.Roots | None = None) -> np.ndarray:
    """Read any OIIO image as float32 (H, W, C), row 0 at the top, values as stored unless a colourspace is named
    (confined under `roots` when given)."""
    data, _, alpha, associated = _read(Path(path), roots)
    return _apply_colorspace(data, colorspace, alpha, associated)


# ----------------------------------------------------------------------------------------------------------------
# Sequences


class PlateSequence:
    """A plate per frame, named by a pattern (``plate.####.exr``, ``plate.%04d.exr``, ``plate.@@@@.exr``)."""

    def __init__(
        self,
        pattern: str | Path,
        frames: Iterable[int] | str | None = None,
        colorspace: str | None = None,
        roots: Sequence[str | os.PathLike] | None = None,
        layer: str | None = None,
    ) -> None:
        """Bind a pattern to frames (discovered on disk when None), an optional plate colourspace and, for
        multi-layer EXRs, the layer whose R, G, B are the plate (``diffuse`` for ``diffuse.R``...).

        With `roots` (default: those of an enclosing `confine.confined` block), every plate read is confined
        under them (`primitex.confine`): a frame swapped for a symlink that leads outside is refused by name.
        """
        self.pattern = Path(os.path.expanduser(str(pattern)))
        self.roots = confine.as_roots(roots) if roots is not None else confine.active_roots()
        self.colorspace = resolve_colorspace(colorspace) if colorspace is not None else None
        if layer is not None and (not isinstance(layer, str) or not layer.strip() or layer != layer.strip(". ")):
            raise PlateError(f"plate layer must be a layer name such as 'diffuse', got {layer!r}")
        self.layer = layer
        name = self.pattern.name
        tokens = _PATTERN_TOKEN.findall(name)
        if len(tokens) > 1:
            raise PlateError(f"plate pattern {str(pattern)!r} has more than one frame token ({', '.join(tokens)})")
        self._resolution: tuple[int, int] | None = None
        if tokens:
            token = tokens[0]
            if token.startswith("%"):
                digits = token[1:-1]
                if digits and not digits.startswith("0"):
                    raise PlateError(f"plate pattern {str(pattern)!r}: use %0{digits}d for zero padding, not {token}")
                self.padding = int(digits) if digits else 0
            else:
                self.padding = len(token)
            start = name.index(token)
            self._prefix, self._suffix = name[:start], name[start + len(token) :]
            self.literal = False
            self.frames = self._discover() if frames is None else _frame_list(frames)
        else:
            self._prefix, self._suffix, self.padding = name, "", 0
            self.literal = True
            m = re.search(r"(\d+)$", self.pattern.stem)
            if frames is None:
                self.frames = [int(m.group(1))] if m else [0]
            else:
                self.frames = _frame_list(frames)
                if len(self.frames) != 1:
                    hint = ""
                    if m:
                        stem = self.pattern.stem
                        guess = stem[: m.start(1)] + "#" * len(m.group(1)) + self.pattern.suffix
                        hint = f" (did you mean {guess}?)"
                    raise PlateError(
                        f"plate {str(pattern)!r} is a single file with no frame token (####, %04d or @), "
                        f"but {len(self.frames)} frames were asked for{hint}"
                    )

    def _discover(self) -> list[int]:
        """Frames whose files exist on disk, parsed from the names that match the pattern."""
        folder = self.pattern.parent
        if not folder.is_dir():
            raise PlateError(f"plate folder does not exist: {folder} (pattern {self.pattern.name})")
        regex = re.compile(re.escape(self._prefix) + r"(-?\d+)" + re.escape(self._suffix))
        found: set[int] = set()
        with os.scandir(folder) as entries:
            for entry in entries:
                m = regex.fullmatch(entry.name)
                # Only names this pattern would write for that frame (so plate.01001.exr is not frame 1001 of ####).
                if m and self._format(int(m.group(1))) == m.group(1):
                    found.add(int(m.group(1)))
        if not found:
            raise PlateError(f"no plates match {self.pattern}")
        return sorted(found)

    def _format(self, frame: int) -> str:
        return f"{frame:0{self.padding}d}"

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[int]:
        return iter(self.frames)

    def __repr__(self) -> str:
        cs = f", colorspace={self.colorspace!r}" if self.colorspace else ""
        cs += f", layer={self.layer!r}" if self.layer else ""
        return f"PlateSequence({str(self.pattern)!r}, frames={format_frames(self.frames)!r}{cs})"

    def path(self, frame: int) -> Path:
        """File of one frame (the literal file itself for a pattern without a frame token)."""
        frame = operator.index(frame)
        if self.literal:
            if frame not in self.frames:
                raise PlateError(f"plate {self.pattern} holds frame {self.frames[0]} only, not {frame}")
            return self.pattern
        return self.pattern.with_name(f"{self._prefix}{self._format(frame)}{self._suffix}")

    def paths(self) -> list[Path]:
        """Files of every frame, in frame order."""
        return [self.path(f) for f in self.frames]

    def check(self) -> None:
        """Verify every frame exists with a readable header and one resolution; one PlateError lists every fault."""
        paths = self.paths()
        missing = [p for p in paths if not p.exists()]
        present = [p for p in paths if p.exists()]

        def probe(p: Path) -> tuple[int, int] | str:
            try:
                if not p.is_file():
                    return "not a file"
                return _probe(p, self.roots, self.layer)
            except PlateError as exc:
                return str(exc)

        with ThreadPoolExecutor(max_workers=max(1, min(8, len(present)))) as pool:
            results = list(pool.map(probe, present))
        unreadable = {p: r for p, r in zip(present, results, strict=True) if isinstance(r, str)}
        sizes = {p: r for p, r in zip(present, results, strict=True) if not isinstance(r, str)}
        mismatched: dict[Path, tuple[int, int]] = {}
        if sizes:
            ref_path = next(iter(sizes))
            ref = sizes[ref_path]
            mismatched = {p: s for p, s in sizes.items() if s != ref}
        else:
            ref_path, ref = None, None
        if not (missing or unreadable or mismatched):
            if ref is not None and self._resolution is None:
                self._resolution = sizes[paths[0]]
            return
        parts = []
        n = len(paths)
        if missing:
            frames = format_frames(self._frame_of(p) for p in missing) if not self.literal else str(self.frames[0])
            noun = "plate is" if len(missing) == 1 else "plates are"
            parts.append(
                f"{len(missing)} of {n} {noun} missing (frames {frames}): " + ", ".join(p.name for p in missing)
            )
        if unreadable:
            parts.append(
                f"{len(unreadable)} unreadable: " + ", ".join(f"{p.name} ({why})" for p, why in unreadable.items())
            )
        if mismatched and ref_path is not None and ref is not None:
            parts.append(
                f"{len(mismatched)} not at the resolution of {ref_path.name} ({ref[0]}x{ref[1]}): "
                + ", ".join(f"{p.name} ({w}x{h})" for p, (w, h) in mismatched.items())
            )
        raise PlateError(
            f"plates {self.pattern}: " + "; ".join(parts),
            missing=missing,
            unreadable=unreadable,
            mismatched=mismatched,
        )

    def _frame_of(self, path: Path) -> int:
        return int(path.name[len(self._prefix) : len(path.name) - len(self._suffix)])

    @property
    def resolution(self) -> tuple[int, int]:
        """(width, height) of the plates, from the first frame's header."""
        if self._resolution is None:
            first = self.path(self.frames[0])
            if not first.is_file():
                raise PlateError(f"plate not found: {first}")
            try:
                self._resolution = _probe(first, self.roots, self.layer)
            except PlateError as exc:
                raise PlateError(f"cannot read {first}: {exc}") from None
        return self._resolution

    def read(self, frame: int) -> np.ndarray:
        """One frame as float32 (H, W, C), channels as stored, converted to linear if a colourspace was named."""
        data, _, alpha, associated = _read(self.path(frame), self.roots)
        return _apply_colorspace(data, self.colorspace, alpha, associated)

    def read_rgb(self, frame: int) -> np.ndarray:
        """One frame as float32 (H, W, 3): gray replicated, alpha and extra channels dropped. A plate with NaN
        or infinite pixels raises PlateError naming the file (checked here, on the reading thread, so the
        solve need not check again)."""
        path = self.path(frame)
        try:
            data, names, alpha, associated = _read(path, self.roots, self.layer)
        except PlateError as exc:
            raise PlateError(f"plate of frame {frame}: {exc}") from None
        try:
            rgb = _rgb(data, names, alpha, associated, self.colorspace, self.layer, str(path))
        except PlateError as exc:
            raise PlateError(f"plate of frame {frame}: {exc}") from None
        if not all_finite(rgb):
            bad = int((~np.isfinite(rgb)).any(axis=-1).sum())
            raise PlateError(f"{path}: {bad} pixel(s) hold NaN or infinite values")
        return rgb


# ----------------------------------------------------------------------------------------------------------------
# Writing


def _pixel_type(path: Path, dtype: object | None) -> str:
    ext = path.suffix.lower()
    if ext not in _WRITE_FORMATS:
        supported = ", ".join(sorted(_WRITE_FORMATS))
        raise PlateError(f"cannot write {path}: unsupported extension {path.suffix!r} (supported: {supported})")
    default, allowed = _WRITE_FORMATS[ext]
    if dtype is None:
        return default
    try:
        key = dtype if isinstance(dtype, str) and dtype in _DTYPE_NAMES else np.dtype(dtype).name
    except TypeError:
        key = str(dtype)
    ptype = _DTYPE_NAMES.get(key)
    if ptype not in allowed:
        raise PlateError(f"cannot write {path}: {ext} stores {', '.join(sorted(allowed))}, not {dtype!r}")
    return ptype


def write_image(path: str | Path, array: np.ndarray, dtype: object | None = None) -> Path:
    """Write an (H, W) or (H, W, 1..4) array atomically: float32 RGBA EXR, 8-bit PNG/JPEG, 16-bit TIFF/DPX by default.

    ``dtype`` overrides the stored type (e.g. ``"half"`` for EXR, ``np.uint16`` for PNG). Float values are written
    as given (8/16-bit clamp to 0..1; alpha unassociated, never premultiplied); uint8/uint16 arrays are full scale.
    JPEG keeps no alpha, so a 2- or 4-channel array loses its alpha there.
    """
    path = Path(path)
    ptype = _pixel_type(path, dtype)
    arr = np.asarray(array)
    if arr.dtype == np.bool_:
        arr = arr.astype(np.float32)
    if arr.dtype not in (np.uint8, np.uint16) and not np.issubdtype(arr.dtype, np.floating):
        raise PlateError(f"cannot write {path}: pixels must be float, uint8 or uint16, not {arr.dtype}")
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or not 1 <= arr.shape[2] <= 4 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise PlateError(f"cannot write {path}: expected an (H, W) or (H, W, 1..4) array, got shape {np.shape(array)}")
    if np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float32, copy=False)
        if ptype in ("uint8", "uint16"):
            arr = np.nan_to_num(arr, nan=0.0, posinf=1.0, neginf=0.0)
    if path.suffix.lower() in (".jpg", ".jpeg") and arr.shape[2] in (2, 4):
        arr = arr[:, :, : arr.shape[2] - 1]
    h, w, c = arr.shape
    spec = oiio.ImageSpec(w, h, c, ptype)
    spec.channelnames = _CHANNEL_NAMES[c]
    spec.alpha_channel = {2: 1, 4: 3}.get(c, -1)
    spec.attribute("oiio:UnassociatedAlpha", 1)  # store values as given: no un-premultiply on PNG/TIFF write
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PlateError(f"cannot write {path}: cannot create folder {path.parent}: {exc.strerror or exc}") from None
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
        raise PlateError(f"cannot write {path}: {oiio.geterror()}")
    try:
        if not out.open(str(tmp), spec):
            raise PlateError(f"cannot write {path}: {out.geterror() or oiio.geterror()}")
        ok = out.write_image(np.ascontiguousarray(arr))
        closed = out.close()
        if not (ok and closed):
            raise PlateError(f"cannot write {path}: {out.geterror() or oiio.geterror() or 'write failed'}")
        os.replace(tmp, path)
    except OSError as exc:
        raise PlateError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


#: Colour of invalid texels in previews (the paper's Figure 1).
PINK = (1.0, 0.0, 1.0)


def write_preview(path: str | Path, rgba: np.ndarray, srgb: bool = False) -> Path:
    """Write an 8-bit preview of an RGBA texture: valid texels' rgb clipped to 0..1, texels with alpha 0 pink.

    With ``srgb=True`` the (linear) rgb is encoded to sRGB for display first.
    """
    path = Path(path)
    arr = np.asarray(rgba)
    if arr.ndim != 3 or arr.shape[2] != 4 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise PlateError(f"cannot write preview {path}: expected an (H, W, 4) RGBA array, got shape {arr.shape}")
    arr = arr.astype(np.float32)
    valid = arr[:, :, 3] > 0  # NaN alpha counts as invalid
    rgb = np.clip(np.nan_to_num(arr[:, :, :3], nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    if srgb:
        rgb = np.clip(convert_colorspace(rgb, linear_colorspace(), "sRGB"), 0.0, 1.0)
    rgb[~valid] = PINK
    return write_image(path, rgb, dtype="uint8" if path.suffix.lower() in (".png", ".jpg", ".jpeg") else None)
