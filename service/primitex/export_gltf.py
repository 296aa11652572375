"""The glTF export onto the studio's own rig: the source glTF copied whole, with the solve's animation added.

Every node (and its hierarchy), mesh, material, texture, sampler, image, skin, camera and earlier animation of
the source file is kept. Buffers are merged into one, and images that were separate files are embedded, so the
copy stands on its own wherever it is written. The animation (first in `animations`, named "primitex") drives
the morph weights of every node that instances the rig's mesh and, for a rig with head controls, that node's
translation and rotation: rig space is the mesh's world space when one node instances it (as `read_gltf` loads
it), so the node's local transform becomes P^-1 A P L (P its parent's world transform, L its own, A the rig's
rigid motion); with several instances rig space is the mesh's own, and each node's becomes L A. glTF time starts
at 0: the animation's `extras.primitex` holds `first_frame` and `fps` (time = (frame - first_frame) / fps).
"""

from __future__ import annotations

import copy
import json
import os
import struct
import urllib.parse
from pathlib import Path
from typing import Any

import numpy as np

from . import confine
from .export import ExportError
from .rig.gltf import _Document, _node_matrix, _world_matrix
from .rig.model import Rig

_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp",
         ".ktx2": "image/ktx2"}
_ARRAY_BUFFER = 34962


def gltf_source(rig_path: str | os.PathLike) -> Path | None:
    """The glTF file a rig was loaded from: the rig file itself, a rig JSON's glTF mesh, else None (OBJ rigs)."""
    path = Path(rig_path)
    ext = path.suffix.lower()
    if ext in (".glb", ".gltf"):
        return path
    if ext == ".json":
        try:
            mesh = json.loads(confine.read_text(path)).get("mesh")
        except (OSError, ValueError, AttributeError):
            return None
        if isinstance(mesh, str) and Path(mesh).suffix.lower() in (".glb", ".gltf"):
            return path.parent / mesh
    return None


class _Blob:
    """The merged binary buffer: appended views, 4-byte aligned."""

    def __init__(self, doc: dict[str, Any]) -> None:
        self.doc = doc
        self.data = bytearray()

    def append(self, data: bytes, target: int | None = None) -> int:
        self.data.extend(b"\0" * (-len(self.data) % 4))
        view: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.data.extend(data)
        self.doc.setdefault("bufferViews", []).append(view)
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, arr: np.ndarray, kind: str, minmax: bool = False) -> int:
        arr = np.ascontiguousarray(arr, dtype="<f4")
        count = len(arr)
        acc: dict[str, Any] = {"bufferView": self.append(arr.tobytes()), "componentType": 5126, "count": count,
                               "type": kind}
        if minmax:
            flat = arr.reshape(count, -1)
            acc["min"] = [float(x) for x in flat.min(axis=0)]
            acc["max"] = [float(x) for x in flat.max(axis=0)]
        self.doc.setdefault("accessors", []).append(acc)
        return len(self.doc["accessors"]) - 1


def _merged(source: Path) -> tuple[dict[str, Any], _Blob]:
    """The source's JSON (a copy) with every buffer merged into buffer 0 and external images embedded."""
    src = _Document(source)
    doc = copy.deepcopy(src.json)
    blob = _Blob(doc)
    bases = []
    for i, buf in enumerate(doc.get("buffers", [])):
        blob.data.extend(b"\0" * (-len(blob.data) % 4))
        bases.append(len(blob.data))
        blob.data.extend(src.buffer(i)[:int(buf.get("byteLength", 0))])
    for view in doc.get("bufferViews", []):
        view["byteOffset"] = int(view.get("byteOffset", 0)) + bases[int(view.get("buffer", 0))]
        view["buffer"] = 0
    for i, img in enumerate(doc.get("images", [])):
        uri = img.get("uri")
        if not isinstance(uri, str) or uri.startswith("data:"):
            continue
        file = source.parent / urllib.parse.unquote(uri)
        try:
            data = confine.read_bytes(file)
        except OSError as exc:
            raise ExportError(f"{source}: image {i} ({uri}) cannot be read: {exc.strerror or exc}") from None
        mime = img.get("mimeType") or _MIME.get(file.suffix.lower())
        if mime is None:
            raise ExportError(f"{source}: image {i} ({uri}): unknown image type (give it a mimeType)")
        del img["uri"]
        img["bufferView"], img["mimeType"] = blob.append(data), mime
    doc["buffers"] = [{"byteLength": 0}]
    return doc, blob


def _trs(m: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(translation, rotation quaternion xyzw, scale) of a 4x4 transform; ExportError when it is not one (shear)."""
    from scipy.spatial.transform import Rotation

    lin = m[:3, :3]
    scale = np.linalg.norm(lin, axis=0)
    if np.linalg.det(lin) < 0:
        scale[0] = -scale[0]
    if not (np.abs(scale) > 1e-12).all():
        raise ExportError(f"{where}: a transform with a zero scale cannot be animated")
    rot = lin / scale
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) or not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
        raise ExportError(f"{where}: its transform would not be a translation, rotation and scale (a shear, or "
                          "the head motion under a parent with non-uniform scale), which glTF cannot animate; "
                          "export with --bare")
    return m[:3, 3].copy(), Rotation.from_matrix(rot).as_quat(), scale


def _rigid_matrices(rig: Rig, thetas: np.ndarray) -> list[np.ndarray]:
    """The rig's rigid motion of each frame as a 4x4 transform of rig space: X -> R (X - pivot) + pivot + t."""
    out = []
    for th in thetas:
        r, t = rig.rigid_transform(th)
        a = np.eye(4)
        a[:3, :3] = r
        a[:3, 3] = rig.pivot + t - r @ rig.pivot
        out.append(a)
    return out


def write_onto_source(source: Path, out: Path, rig: Rig, times: np.ndarray, weights: np.ndarray,
                      thetas: np.ndarray, first_frame: int, fps: float) -> Path:
    """Write `out` (.glb, or .gltf + .bin) as the source glTF with the solve's animation added (module doc)."""
    doc, blob = _merged(source)
    meshes = doc.get("meshes", [])
    if len(meshes) != 1:
        raise ExportError(f"{source}: {len(meshes)} meshes; the rig is one of them, so export with a copy of the "
                          "rig's own mesh instead")
    k = len((meshes[0].get("primitives") or [{}])[0].get("targets", []))
    if k != weights.shape[1]:
        raise ExportError(f"{source}: its mesh has {k} morph targets but the rig has {weights.shape[1]}: "
                          "was the result solved with another rig?")
    nodes = doc.setdefault("nodes", [])
    users = [i for i, n in enumerate(nodes) if n.get("mesh") == 0]
    if not users:  # the mesh is in no scene: put it in one, where rig space is the mesh's own
        nodes.append({"mesh": 0, "name": meshes[0].get("name") or "rig"})
        users = [len(nodes) - 1]
        scenes = doc.setdefault("scenes", [{"nodes": []}])
        scenes[int(doc.get("scene", 0))].setdefault("nodes", []).append(users[0])
    t_acc = blob.accessor(np.asarray(times, dtype=np.float64), "SCALAR", minmax=True)
    samplers: list[dict[str, Any]] = []
    channels: list[dict[str, Any]] = []

    def channel(data: np.ndarray, kind: str, node: int, path: str) -> None:
        samplers.append({"input": t_acc, "output": blob.accessor(data, kind), "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

    for node in users:  # an animated node must use TRS, not matrix (glTF 2.0, 3.7.3.1)
        if "matrix" in nodes[node]:
            t0, q0, s0 = _trs(_node_matrix(nodes[node]), f"{source}: node {nodes[node].get('name', node)!r}")
            del nodes[node]["matrix"]
            nodes[node].update(translation=t0.tolist(), rotation=q0.tolist(), scale=s0.tolist())
    w_flat = np.asarray(weights, dtype=np.float64).reshape(-1)
    for node in users:
        channel(w_flat, "SCALAR", node, "weights")
    if rig.rigid_index():
        motion = _rigid_matrices(rig, thetas)
        parent = {c: p for p, n in enumerate(nodes) for c in n.get("children", [])}
        for node in users:
            where = f"{source}: node {nodes[node].get('name', node)!r}"
            local = _node_matrix(nodes[node])
            if len(users) == 1:
                p = _world_matrix(nodes, parent[node]) if node in parent else np.eye(4)
                p_inv = np.linalg.inv(p)
                frames = [p_inv @ a @ p @ local for a in motion]
            else:
                frames = [local @ a for a in motion]
            trs = [_trs(m, where) for m in frames]
            t0, q0, s0 = _trs(local, where)
            quats = np.array([q for _, q, _ in trs])
            for i in range(1, len(quats)):  # one hemisphere: LINEAR (slerp) takes the short way
                if np.dot(quats[i], quats[i - 1]) < 0:
                    quats[i] = -quats[i]
            channel(np.array([t for t, _, _ in trs]), "VEC3", node, "translation")
            channel(quats, "VEC4", node, "rotation")
            scales = np.array([s for _, _, s in trs])
            if not np.allclose(scales, s0, rtol=1e-6, atol=1e-9):
                channel(scales, "VEC3", node, "scale")
    anim = {"name": "primitex", "samplers": samplers, "channels": channels,
            "extras": {"primitex": {"first_frame": int(first_frame), "fps": float(fps),
                                    "time": "(frame - first_frame) / fps"}}}
    doc["animations"] = [anim, *doc.get("animations", [])]
    return _write(out, doc, blob)


def _write(path: Path, doc: dict[str, Any], blob: _Blob) -> Path:
    """Write the document and its one buffer: a .glb, or a .gltf with `<stem>.bin` beside it."""
    blob.data.extend(b"\0" * (-len(blob.data) % 4))
    doc["buffers"][0]["byteLength"] = len(blob.data)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gltf":
        bin_path = path.with_suffix(".bin")
        doc["buffers"][0]["uri"] = urllib.parse.quote(bin_path.name)
        bin_path.write_bytes(bytes(blob.data))
        path.write_text(json.dumps(doc, indent=1))
        return path
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(js) + 8 + len(blob.data)))
        fh.write(struct.pack("<II", len(js), 0x4E4F534A))
        fh.write(js)
        fh.write(struct.pack("<II", len(blob.data), 0x004E4942))
        fh.write(bytes(blob.data))
    return path
