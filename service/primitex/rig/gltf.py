"""glTF 2.0 rigs: a reader (.glb / .gltf with external or data-URI buffers) and a .glb writer.

The reader is self-contained (json + numpy): accessors with bufferView byteStride, every component
type (normalized integers included), sparse accessors, non-indexed and u8/u16/u32-indexed TRIANGLES
primitives, `TEXCOORD_0` kept in the glTF convention (v grows downwards, not flipped), and POSITION
morph targets named by `mesh.extras.targetNames`.
"""

from __future__ import annotations

import base64
import json
import os
import struct
import tempfile
import urllib.parse
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .. import confine
from .model import Param, Rig, RigError
from .validate import check_target_count, validate_rig

COMPONENT_TYPES = {
    5120: np.dtype("<i1"),
    5121: np.dtype("<u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
N_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
MODES = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP", 4: "TRIANGLES", 5: "TRIANGLE_STRIP",
         6: "TRIANGLE_FAN"}
_GLB_MAGIC = b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963

PathLike = str | os.PathLike


# ================================================================================================
# reading
# ================================================================================================
class _Document:
    """A parsed glTF: the JSON and lazily loaded buffers, with accessor decoding."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.src = str(path)
        try:
            data = confine.read_bytes(path)
        except OSError as exc:
            raise RigError(f"{path}: cannot read the glTF file ({exc.strerror or exc})") from exc
        self.glb_bin: bytes | None = None
        if data[:4] == _GLB_MAGIC:
            self.json = self._parse_glb(data)
        else:
            try:
                self.json = json.loads(data.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise RigError(f"{path}: not a glTF file (neither GLB nor JSON: {exc})") from exc
        if not isinstance(self.json, dict):
            raise RigError(f"{path}: the glTF JSON is not an object")
        version = str(self.json.get("asset", {}).get("version", ""))
        if not version.startswith("2"):
            raise RigError(f"{path}: glTF version {version!r} is not supported (need 2.0)")
        required = self.json.get("extensionsRequired", [])
        if required:
            raise RigError(f"{path}: requires glTF extensions {required}, which this loader does not support")
        self._buffers: dict[int, bytes] = {}

    def _parse_glb(self, data: bytes) -> dict:
        if len(data) < 20:
            raise RigError(f"{self.src}: truncated GLB header")
        _, version, length = struct.unpack_from("<4sII", data, 0)
        if version != 2:
            raise RigError(f"{self.src}: GLB container version {version} is not supported (need 2)")
        if length > len(data):
            raise RigError(f"{self.src}: truncated GLB ({len(data)} bytes, header says {length})")
        pos, doc = 12, None
        while pos + 8 <= length:
            clen, ctype = struct.unpack_from("<II", data, pos)
            chunk = data[pos + 8: pos + 8 + clen]
            if len(chunk) != clen:
                raise RigError(f"{self.src}: truncated GLB chunk at byte {pos}")
            if ctype == _CHUNK_JSON and doc is None:
                try:
                    doc = json.loads(chunk.decode("utf-8"))
                except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                    raise RigError(f"{self.src}: bad JSON chunk in GLB: {exc}") from exc
            elif ctype == _CHUNK_BIN and self.glb_bin is None:
                self.glb_bin = chunk
            pos += 8 + clen
        if doc is None:
            raise RigError(f"{self.src}: GLB without a JSON chunk")
        return doc

    def _list(self, key: str) -> list:
        return self.json.get(key, [])

    def _item(self, key: str, i: int) -> dict:
        items = self._list(key)
        if not isinstance(i, int) or not 0 <= i < len(items):
            raise RigError(f"{self.src}: {key}[{i}] does not exist ({len(items)} {key})")
        return items[i]

    def buffer(self, i: int) -> bytes:
        if i in self._buffers:
            return self._buffers[i]
        b = self._item("buffers", i)
        uri = b.get("uri")
        if uri is None:
            if self.glb_bin is None:
                raise RigError(f"{self.src}: buffer {i} has no uri and the file has no GLB BIN chunk")
            data = self.glb_bin
        elif uri.startswith("data:"):
            head, _, payload = uri.partition(",")
            if not head.endswith(";base64"):
                raise RigError(f"{self.src}: buffer {i}: only base64 data URIs are supported")
            try:
                data = base64.b64decode(payload, validate=False)
            except ValueError as exc:
                raise RigError(f"{self.src}: buffer {i}: bad base64 data URI ({exc})") from exc
        else:
            file = self.path.parent / urllib.parse.unquote(uri)
            try:
                data = confine.read_bytes(file)
            except OSError as exc:
                raise RigError(f"{self.src}: buffer {i}: cannot read external file {file} ({exc.strerror or exc})"
                               ) from exc
        if len(data) < b.get("byteLength", 0):
            raise RigError(f"{self.src}: buffer {i} holds {len(data)} bytes, byteLength says {b['byteLength']}")
        self._buffers[i] = data
        return data

    def _read(self, view_i: int, offset: int, count: int, dtype: np.dtype, ncomp: int, what: str) -> np.ndarray:
        bv = self._item("bufferViews", view_i)
        buf = self.buffer(bv.get("buffer", 0))
        elem = dtype.itemsize * ncomp
        stride = bv.get("byteStride") or elem
        if stride < elem:
            raise RigError(f"{self.src}: {what}: byteStride {stride} is smaller than an element ({elem} bytes)")
        extent = (count - 1) * stride + elem if count else 0
        start = bv.get("byteOffset", 0) + offset
        if offset + extent > bv.get("byteLength", 0) or start + extent > len(buf):
            raise RigError(f"{self.src}: {what} reads past the end of bufferView {view_i}")
        if count == 0:
            return np.zeros((0, ncomp), dtype)
        arr = np.ndarray((count, ncomp), dtype=dtype, buffer=buf, offset=start, strides=(stride, dtype.itemsize))
        return arr.copy()

    def accessor(self, i: int, what: str = "") -> np.ndarray:
        """Decode accessor i into a (count, ncomp) array: float64 for float/normalized data, int64 otherwise."""
        acc = self._item("accessors", i)
        what = f"accessor {i}" + (f" ({what})" if what else "")
        try:
            dtype = COMPONENT_TYPES[acc["componentType"]]
            ncomp = N_COMPONENTS[acc["type"]]
            count = int(acc["count"])
        except KeyError as exc:
            raise RigError(f"{self.src}: {what}: bad or missing componentType/type/count ({exc})") from exc
        if acc["type"].startswith("MAT") and dtype.itemsize < 4:
            raise RigError(f"{self.src}: {what}: padded matrix accessors are not supported")
        if "bufferView" in acc:
            arr = self._read(acc["bufferView"], acc.get("byteOffset", 0), count, dtype, ncomp, what)
        else:
            arr = np.zeros((count, ncomp), dtype)
        sparse = acc.get("sparse")
        if sparse:
            n = int(sparse["count"])
            si, sv = sparse["indices"], sparse["values"]
            idx_t = COMPONENT_TYPES.get(si.get("componentType"))
            if idx_t is None or idx_t.kind != "u":
                raise RigError(f"{self.src}: {what}: sparse indices must be unsigned integers")
            idx = self._read(si["bufferView"], si.get("byteOffset", 0), n, idx_t, 1, what + " sparse indices")[:, 0]
            vals = self._read(sv["bufferView"], sv.get("byteOffset", 0), n, dtype, ncomp, what + " sparse values")
            if n and idx.max() >= count:
                raise RigError(f"{self.src}: {what}: sparse index {int(idx.max())} is out of range ({count})")
            arr[idx.astype(np.int64)] = vals
        if dtype.kind == "f":
            return arr.astype(np.float64)
        if acc.get("normalized", False):
            scale = float(np.iinfo(dtype).max)
            return np.maximum(arr.astype(np.float64) / scale, -1.0)
        return arr.astype(np.int64)


def _node_matrix(node: dict) -> np.ndarray:
    """Local 4x4 transform of a glTF node (matrix is column-major; else T @ R @ S)."""
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    t = np.eye(4)
    t[:3, 3] = node.get("translation", [0, 0, 0])
    x, y, z, w = node.get("rotation", [0, 0, 0, 1])
    r = np.eye(4)
    r[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    s = np.diag([*node.get("scale", [1, 1, 1]), 1.0])
    return t @ r @ s


def _world_matrix(nodes: list[dict], i: int) -> np.ndarray:
    parent = {c: p for p, n in enumerate(nodes) for c in n.get("children", [])}
    m, seen = np.eye(4), set()
    while i is not None and i not in seen:
        seen.add(i)
        m = _node_matrix(nodes[i]) @ m
        i = parent.get(i)
    return m


def _pick_mesh(doc: _Document, mesh: int | str | None) -> int:
    meshes = doc._list("meshes")
    if not meshes:
        raise RigError(f"{doc.src}: the glTF has no meshes")
    names = [m.get("name", f"mesh_{i}") for i, m in enumerate(meshes)]
    if mesh is None:
        if len(meshes) > 1:
            raise RigError(f"{doc.src}: {len(meshes)} meshes ({', '.join(names)}); say which one (mesh=name or index)")
        return 0
    if isinstance(mesh, int):
        if not 0 <= mesh < len(meshes):
            raise RigError(f"{doc.src}: mesh index {mesh} out of range ({len(meshes)} meshes)")
        return mesh
    if mesh not in names:
        raise RigError(f"{doc.src}: no mesh named {mesh!r} (meshes: {', '.join(names)})")
    return names.index(mesh)


def read_gltf(path: PathLike, mesh: int | str | None = None) -> Rig:
    """Parse a .glb/.gltf into a Rig without validating it (see `load_gltf`)."""
    path = Path(path)
    doc = _Document(path)
    mi = _pick_mesh(doc, mesh)
    m = doc._list("meshes")[mi]
    mesh_name = m.get("name") or f"mesh_{mi}"
    prims = m.get("primitives", [])
    if not prims:
        raise RigError(f"{doc.src}: mesh {mesh_name!r} has no primitives")
    n_targets = len(prims[0].get("targets", []))
    materials = doc._list("materials")

    names = (m.get("extras") or {}).get("targetNames") or (prims[0].get("extras") or {}).get("targetNames")
    usable = isinstance(names, list) and len(names) == n_targets and all(isinstance(s, str) for s in names)
    if n_targets and not usable:
        naming = "naming it target_0" if n_targets == 1 else f"naming them target_0..target_{n_targets - 1}"
        warnings.warn(
            f"{doc.src}: mesh {mesh_name!r} has {n_targets} morph target{'s' if n_targets != 1 else ''} but no "
            f"usable mesh.extras.targetNames ({'missing' if names is None else f'{len(names)} names'}); {naming}",
            stacklevel=3,
        )
        names = [f"target_{k}" for k in range(n_targets)]
    names = list(names or [])

    blocks: dict[tuple, tuple[int, int]] = {}  # attribute accessors -> vertex offset (primitives may share them)
    pos_l, uv_l, d_l, face_l = [], [], [], []
    groups: dict[str, list[np.ndarray]] = {}
    nv = nf = 0
    for pi, p in enumerate(prims):
        where = f"mesh {mesh_name!r} primitive {pi}"
        mode = p.get("mode", 4)
        if mode != 4:
            raise RigError(
                f"{doc.src}: {where} has mode {mode} ({MODES.get(mode, 'unknown')}); only TRIANGLES (4) is supported"
            )
        attrs = p.get("attributes", {})
        if "POSITION" not in attrs:
            raise RigError(f"{doc.src}: {where} has no POSITION attribute")
        if "TEXCOORD_0" not in attrs:
            raise RigError(f"{doc.src}: missing UVs: {where} has no TEXCOORD_0 attribute (the rig needs UVs)")
        targets = p.get("targets", [])
        if len(targets) != n_targets:
            raise RigError(
                f"{doc.src}: {where} has {len(targets)} morph targets but primitive 0 has {n_targets}"
            )
        key = (attrs["POSITION"], attrs["TEXCOORD_0"], tuple(t.get("POSITION", -1) for t in targets))
        if key in blocks:
            base, n = blocks[key]
        else:
            pos = doc.accessor(attrs["POSITION"], f"{where} POSITION")
            uv = doc.accessor(attrs["TEXCOORD_0"], f"{where} TEXCOORD_0")
            if pos.shape[1] != 3 or uv.shape[1] != 2 or len(uv) != len(pos):
                raise RigError(
                    f"{doc.src}: {where}: POSITION {pos.shape} / TEXCOORD_0 {uv.shape} must be VEC3 / VEC2 of one count"
                )
            n = len(pos)
            d = np.zeros((n_targets, n, 3), np.float32)
            for k, t in enumerate(targets):
                if "POSITION" in t:
                    dk = doc.accessor(t["POSITION"], f"{where} target {k} POSITION")
                    check_target_count(names[k], len(dk), n, f"{doc.src}: {where}")
                    d[k] = dk
            base = nv
            blocks[key] = (base, n)
            pos_l.append(pos)
            uv_l.append(uv)
            d_l.append(d)
            nv += n
        if "indices" in p:
            idx = doc.accessor(p["indices"], f"{where} indices")
            if idx.shape[1] != 1 or idx.dtype.kind != "i":
                raise RigError(f"{doc.src}: {where}: indices must be a SCALAR unsigned integer accessor")
            idx = idx[:, 0]
        else:
            idx = np.arange(n, dtype=np.int64)
        if idx.size % 3:
            raise RigError(f"{doc.src}: {where}: {idx.size} indices is not a multiple of 3")
        if idx.size and idx.max() >= n:
            raise RigError(f"{doc.src}: {where}: index {int(idx.max())} is out of range ({n} vertices)")
        face_l.append(idx.reshape(-1, 3) + base)
        ids = np.arange(nf, nf + idx.size // 3)
        nf += idx.size // 3
        groups.setdefault(f"primitive:{mesh_name}/{pi}", []).append(ids)
        if "material" in p:
            mat = materials[p["material"]] if 0 <= p["material"] < len(materials) else {}
            groups.setdefault(mat.get("name") or f"material_{p['material']}", []).append(ids)

    vertices = np.concatenate(pos_l)
    uvs = np.concatenate(uv_l)
    deltas = np.concatenate(d_l, axis=1) if n_targets else np.zeros((0, nv, 3), np.float32)
    faces = np.concatenate(face_l) if face_l else np.zeros((0, 3), np.int64)


    nodes = doc._list("nodes")
    users = [i for i, nd in enumerate(nodes) if nd.get("mesh") == mi]
    weights = m.get("weights")
    if len(users) == 1 and "weights" in nodes[users[0]]:
        weights = nodes[users[0]]["weights"]
    if weights is None:
        weights = [0.0] * n_targets
    if len(weights) != n_targets:
        warnings.warn(f"{doc.src}: {len(weights)} default weights for {n_targets} targets; using 0", stacklevel=3)
        weights = [0.0] * n_targets
    weights = np.asarray(weights, dtype=np.float64)
    if ((weights < 0) | (weights > 1)).any():
        warnings.warn(f"{doc.src}: default weights outside [0, 1] clipped", stacklevel=3)
        weights = np.clip(weights, 0.0, 1.0)

    if len(users) == 1:
        mat = _world_matrix(nodes, users[0])
        if not np.array_equal(mat, np.eye(4)):
            lin = mat[:3, :3]
            vertices = vertices @ lin.T + mat[:3, 3]
            if n_targets:
                deltas = (deltas.astype(np.float64) @ lin.T).astype(np.float32)
            if np.linalg.det(lin) < 0:
                faces = faces[:, [0, 2, 1]]

    params = [Param(t, 0.0, 1.0, float(w), {t: 1.0}) for t, w in zip(names, weights, strict=True)]
    dup = sorted({t for t in names if names.count(t) > 1})
    if dup:
        raise RigError(f"{doc.src}: duplicate morph target names in mesh.extras.targetNames: {', '.join(dup)}")
    return Rig(
        vertices=vertices,
        uvs=uvs,
        faces=faces,
        target_names=names,
        deltas=deltas,
        params=params,
        face_groups={g: np.concatenate(v).astype(np.int64) for g, v in groups.items()},
        name=m.get("name") or path.stem,
    )


def load_gltf(path: PathLike, mesh: int | str | None = None) -> Rig:
    """Load and validate a glTF 2.0 rig (.glb, or .gltf with external or data-URI buffers).

    All primitives of the mesh are concatenated (primitives sharing attribute accessors share their
    vertices); each primitive's faces are recorded in `face_groups` under its material name and
    under "primitive:<mesh>/<index>". UVs are `TEXCOORD_0` as stored (glTF: v grows downwards).
    One control per POSITION morph target, range [0, 1], default from the node's or mesh's `weights`.
    Node transforms are ignored unless exactly one node instances the mesh: then that node's world
    transform (parents included) is applied to the positions and the deltas (winding kept outward).
    `mesh` picks a mesh by name or index when the file holds several.
    """
    from .select import fit_uv_tiles

    rig = fit_uv_tiles(read_gltf(path, mesh), str(path))
    validate_rig(rig, str(path))
    return rig


def load_gltf_animation(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The first morph-weights animation channel of a glTF: (times (T,), weights (T, K))."""
    doc = _Document(Path(path))
    for anim in doc._list("animations"):
        for ch in anim.get("channels", []):
            if ch.get("target", {}).get("path") != "weights":
                continue
            s = anim["samplers"][ch["sampler"]]
            times = doc.accessor(s["input"], "animation input")[:, 0]
            vals = doc.accessor(s["output"], "animation output")[:, 0]
            if s.get("interpolation", "LINEAR") == "CUBICSPLINE":
                vals = vals.reshape(len(times), 3, -1)[:, 1]
            return times, vals.reshape(len(times), -1)
    raise RigError(f"{path}: no morph-weights animation channel")


# ================================================================================================
# writing
# ================================================================================================
class _Writer:
    """Accumulates a binary buffer, bufferViews and accessors."""

    def __init__(self) -> None:
        self.bin = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        self.bin.extend(b"\0" * (-len(self.bin) % 4))
        v: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.bin.extend(data)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, kind: str, target: int | None = None, minmax: bool = False) -> int:
        arr = np.ascontiguousarray(arr)
        ctype = {np.dtype("<f4"): 5126, np.dtype("<u4"): 5125, np.dtype("<u2"): 5123}[arr.dtype]
        count = len(arr)
        a: dict[str, Any] = {"bufferView": self.view(arr.tobytes(), target), "componentType": ctype,
                             "count": count, "type": kind}
        if minmax and count:
            flat = arr.reshape(count, -1)
            a["min"] = [float(x) for x in flat.min(axis=0)]
            a["max"] = [float(x) for x in flat.max(axis=0)]
        self.accessors.append(a)
        return len(self.accessors) - 1


def _primitive_faces(rig: Rig) -> list[tuple[str | None, np.ndarray]]:
    """Split faces by material group (groups other than 'primitive:...') in order of first appearance.

    Faces keep their order when each group is one contiguous run (what the loaders produce). Overlapping
    material groups cannot be primitives: then everything is one primitive without a material.
    """
    nf = len(rig.faces)
    label = np.full(nf, -1, dtype=np.int64)
    mats = [g for g in rig.face_groups if not g.startswith("primitive:")]
    for gi, g in enumerate(mats):
        ids = np.asarray(rig.face_groups[g], dtype=np.int64)
        if (label[ids] != -1).any():
            warnings.warn(f"face groups {g!r} and {mats[int(label[ids].max())]!r} overlap; "
                          "writing one primitive", stacklevel=3)
            return [(None, np.arange(nf))]
        label[ids] = gi
    order = []
    _, first = np.unique(label, return_index=True)
    for lab in label[np.sort(first)]:
        order.append((None if lab < 0 else mats[lab], np.flatnonzero(label == lab)))
    return order


def _png_bytes(texture: np.ndarray) -> bytes:
    import OpenImageIO as oiio

    tex = np.asarray(texture, dtype=np.float32)
    if tex.ndim != 3 or tex.shape[2] not in (3, 4):
        raise RigError(f"texture must be an (H, W, 3|4) array, got {tex.shape}")
    tex = np.ascontiguousarray(np.clip(np.nan_to_num(tex), 0.0, 1.0))
    h, w, c = tex.shape
    with tempfile.TemporaryDirectory() as d:
        fn = os.path.join(d, "base_color.png")
        out = oiio.ImageOutput.create(fn)
        if out is None or not out.open(fn, oiio.ImageSpec(w, h, c, "uint8")):
            raise RigError(f"cannot write PNG texture: {oiio.geterror()}")
        ok = out.write_image(tex)
        out.close()
        if not ok:
            raise RigError(f"cannot write PNG texture: {oiio.geterror()}")
        return Path(fn).read_bytes()


def save_gltf(
    rig: Rig,
    path: PathLike,
    texture: np.ndarray | None = None,
    animation: tuple[np.ndarray, np.ndarray] | None = None,
) -> Path:
    """Write the rig's mesh as glTF 2.0 (.glb, or .gltf + .bin beside it) and return the path.

    Stores POSITION, NORMAL, TEXCOORD_0 (float32), u32 indices, one POSITION morph target per target
    (names in mesh.extras.targetNames, mesh.weights = target weights at the rig's defaults), one
    primitive per material face group (sharing the vertex data), optionally a baseColorTexture (an
    (H, W, 3|4) float array written as 8-bit PNG, values clipped to [0, 1], no colour conversion; row 0
    is v = 0), and optionally a morph-weights animation `(times (T,), weights (T, K))`, LINEAR.
    Controls other than one-per-target (rigid, mixes) are not stored: use a rig JSON for those.
    `load_gltf` reads the result back exactly (float32 precision).
    """
    path = Path(path)
    w = _Writer()
    k = len(rig.target_names)
    pos = rig.vertices.astype(np.float32)
    nrm = rig.vertex_normals().astype(np.float32)
    nrm[~(np.linalg.norm(nrm, axis=1) > 0.5)] = (0.0, 0.0, 1.0)
    attrs = {
        "POSITION": w.accessor(pos, "VEC3", _ARRAY_BUFFER, minmax=True),
        "NORMAL": w.accessor(nrm, "VEC3", _ARRAY_BUFFER),
        "TEXCOORD_0": w.accessor(rig.uvs.astype(np.float32), "VEC2", _ARRAY_BUFFER),
    }
    targets = [{"POSITION": w.accessor(rig.deltas[i].astype(np.float32), "VEC3", _ARRAY_BUFFER, minmax=True)}
               for i in range(k)]
    doc: dict[str, Any] = {"asset": {"version": "2.0", "generator": "primitex"}, "scene": 0}

    materials: list[dict] = []
    tex_info = None
    if texture is not None:
        img = w.view(_png_bytes(texture))
        doc["images"] = [{"bufferView": img, "mimeType": "image/png"}]
        doc["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}]
        doc["textures"] = [{"source": 0, "sampler": 0}]
        tex_info = {"index": 0, "texCoord": 0}

    def material(name: str) -> int:
        pbr: dict[str, Any] = {"metallicFactor": 0.0, "roughnessFactor": 1.0}
        if tex_info is not None:
            pbr["baseColorTexture"] = dict(tex_info)
        materials.append({"name": name, "pbrMetallicRoughness": pbr})
        return len(materials) - 1

    prims = []
    for name, ids in _primitive_faces(rig):
        p: dict[str, Any] = {
            "attributes": dict(attrs),
            "indices": w.accessor(rig.faces[ids].astype(np.uint32).ravel(), "SCALAR", _ELEMENT_ARRAY_BUFFER),
            "mode": 4,
        }
        if name is not None or tex_info is not None:
            p["material"] = material(name if name is not None else "default")
        if targets:
            p["targets"] = [dict(t) for t in targets]
        prims.append(p)

    mesh: dict[str, Any] = {"name": rig.name, "primitives": prims}
    if k:
        mesh["weights"] = [float(x) for x in rig.target_weights(rig.defaults())]
        mesh["extras"] = {"targetNames": list(rig.target_names)}
    doc["meshes"] = [mesh]
    doc["nodes"] = [{"mesh": 0, "name": rig.name}]
    doc["scenes"] = [{"nodes": [0]}]
    if materials:
        doc["materials"] = materials

    if animation is not None:
        times = np.asarray(animation[0], dtype=np.float32).ravel()
        weights = np.asarray(animation[1], dtype=np.float32)
        if weights.shape != (len(times), k):
            raise RigError(f"animation weights must be (T, K) = ({len(times)}, {k}), got {weights.shape}")
        if k == 0:
            raise RigError("cannot animate morph weights of a rig without targets")
        if len(times) > 1 and not (np.diff(times) > 0).all():
            raise RigError("animation times must increase strictly")
        t_acc = w.accessor(times, "SCALAR", minmax=True)
        w_acc = w.accessor(weights.ravel(), "SCALAR")
        doc["animations"] = [{
            "name": "weights",
            "samplers": [{"input": t_acc, "output": w_acc, "interpolation": "LINEAR"}],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
        }]

    w.bin.extend(b"\0" * (-len(w.bin) % 4))
    doc["bufferViews"] = w.views
    doc["accessors"] = w.accessors
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gltf":
        bin_path = path.with_suffix(".bin")
        doc["buffers"] = [{"byteLength": len(w.bin), "uri": urllib.parse.quote(bin_path.name)}]
        bin_path.write_bytes(bytes(w.bin))
        path.write_text(json.dumps(doc, indent=1))
        return path
    doc["buffers"] = [{"byteLength": len(w.bin)}]
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(w.bin)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<4sII", _GLB_MAGIC, 2, total))
        fh.write(struct.pack("<II", len(js), _CHUNK_JSON))
        fh.write(js)
        fh.write(struct.pack("<II", len(w.bin), _CHUNK_BIN))
        fh.write(bytes(w.bin))
    return path
