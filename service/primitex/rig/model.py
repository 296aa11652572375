"""The rig model: scalar controls -> deformed vertices, and the exact derivative dV/dparam.

A rig is a neutral mesh with one-to-one UVs, a set of morph targets (per-vertex deltas) and a list
of controls. A blendshape control drives weighted targets linearly; a rigid control rotates (degrees)
or translates (metres) the whole head about the pivot. Vertices are

    V(theta) = R(theta_rot) @ (V0 + sum_k w_k(theta) D_k - pivot) + pivot + t(theta_trans)

with R = Rz @ Ry @ Rx (x applied first, Maya's default "xyz" order).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from ..errors import PrimitexError

RIGID_KINDS = ("rotate_x", "rotate_y", "rotate_z", "translate_x", "translate_y", "translate_z")


class RigError(PrimitexError, ValueError):
    """A rig that cannot be used: the message names the file, control or region at fault."""


@dataclass(frozen=True)
class Param:
    """One scalar control of a rig."""

    name: str
    min: float = 0.0
    max: float = 1.0
    default: float = 0.0
    targets: Mapping[str, float] = field(default_factory=dict)
    rigid: str | None = None

    @property
    def span(self) -> float:
        return float(self.max - self.min)


@dataclass
class Rig:
    """A face rig: mesh, UVs, morph targets and controls (see the module docstring for the model)."""

    vertices: np.ndarray  # (V, 3) float64, neutral
    uvs: np.ndarray  # (V, 2) float64, glTF convention (v grows downwards)
    faces: np.ndarray  # (F, 3) int32, counter-clockwise seen from outside
    target_names: list[str]
    deltas: np.ndarray  # (K, V, 3) float32
    params: list[Param]
    pivot: np.ndarray = field(default_factory=lambda: np.zeros(3))
    face_groups: dict[str, np.ndarray] = field(default_factory=dict)  # material/primitive -> face ids
    name: str = "rig"
    # (O, 3) int32: triangles of primitives that are not tracked but hide the face (drawn for visibility only:
    # they deform with the rig, have no texels, and their UVs mean nothing)
    occluders: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int32))

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.uvs = np.ascontiguousarray(self.uvs, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32)
        self.occluders = np.ascontiguousarray(self.occluders, dtype=np.int32).reshape(-1, 3)
        self.deltas = np.ascontiguousarray(self.deltas, dtype=np.float32).reshape(
            len(self.target_names), len(self.vertices), 3
        )
        self.pivot = np.asarray(self.pivot, dtype=np.float64).reshape(3)
        index = {t: i for i, t in enumerate(self.target_names)}
        names = [p.name for p in self.params]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise RigError(f"duplicate control names: {', '.join(dup)}")
        # target-weight matrix: w = M @ theta (blendshape controls only)
        self._mix = np.zeros((len(self.target_names), len(self.params)))
        self._rigid: dict[str, int] = {}
        for j, p in enumerate(self.params):
            if p.rigid is not None:
                if p.rigid not in RIGID_KINDS:
                    raise RigError(f"control {p.name!r}: unknown rigid kind {p.rigid!r} (use one of {RIGID_KINDS})")
                if p.rigid in self._rigid:
                    raise RigError(f"control {p.name!r}: a second control drives {p.rigid}")
                self._rigid[p.rigid] = j
                continue
            for t, w in p.targets.items():
                if t not in index:
                    raise RigError(f"control {p.name!r} names unknown target {t!r}")
                self._mix[index[t], j] += float(w)
            if not (p.min < p.max):
                raise RigError(f"control {p.name!r}: min {p.min} must be below max {p.max}")
        self._flat_deltas = self.deltas.reshape(len(self.target_names), 3 * len(self.vertices))

    # ---- controls -------------------------------------------------------------------------------
    @property
    def param_names(self) -> list[str]:
        return [p.name for p in self.params]

    @property
    def n_params(self) -> int:
        return len(self.params)

    @property
    def lower(self) -> np.ndarray:
        return np.array([p.min for p in self.params], dtype=np.float64)

    @property
    def upper(self) -> np.ndarray:
        return np.array([p.max for p in self.params], dtype=np.float64)

    def defaults(self) -> np.ndarray:
        return np.array([p.default for p in self.params], dtype=np.float64)

    def rigid_index(self) -> dict[str, int]:
        """Map rigid kind (e.g. 'rotate_y') to the index of the control that drives it."""
        return dict(self._rigid)

    def is_rigid(self) -> np.ndarray:
        return np.array([p.rigid is not None for p in self.params])

    def params_from_dict(self, values: Mapping[str, float], base: np.ndarray | None = None) -> np.ndarray:
        """Control vector from a params JSON dict; unnamed controls keep `base` (or their defaults)."""
        theta = self.defaults() if base is None else np.array(base, dtype=np.float64)
        index = {n: i for i, n in enumerate(self.param_names)}
        unknown = [k for k in values if k not in index]
        if unknown:
            raise RigError(f"unknown control(s) {', '.join(map(repr, unknown))}; the rig has {len(index)} controls")
        for k, v in values.items():
            v = float(v)
            if not np.isfinite(v):
                raise RigError(f"control {k!r} has a non-finite value {v}")
            theta[index[k]] = v
        return theta

    def params_to_dict(self, theta: np.ndarray) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.param_names, theta, strict=True)}

    # ---- deformation ----------------------------------------------------------------------------
    @property
    def target_mix(self) -> np.ndarray:
        """(targets, controls): target weights = target_mix @ theta (read-only)."""
        m = self._mix.view()
        m.flags.writeable = False
        return m

    def target_weights(self, theta: np.ndarray) -> np.ndarray:
        return self._mix @ np.asarray(theta, dtype=np.float64)

    def blend(self, theta: np.ndarray) -> np.ndarray:
        """Vertices with the blendshapes applied and no rigid motion, (V, 3)."""
        w = self.target_weights(theta)
        nz = np.flatnonzero(w)
        if nz.size == 0:
            return self.vertices.copy()
        return self.vertices + (w[nz].astype(np.float32) @ self._flat_deltas[nz]).reshape(-1, 3)

    def rigid_transform(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation matrix and translation of the head (R, t): X = R (B - pivot) + pivot + t.

        The last result is kept (read-only): a solver step asks for it several times at one theta."""
        key = tuple(float(theta[j]) for j in self._rigid.values())
        last = self.__dict__.get("_last_rigid")
        if last is not None and last[0] == key:
            return last[1], last[2]
        r, t = self._rigid_transform(theta)
        r.flags.writeable = t.flags.writeable = False
        self.__dict__["_last_rigid"] = (key, r, t)
        return r, t

    def _rigid_transform(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ang = [0.0, 0.0, 0.0]
        t = np.zeros(3)
        for kind, j in self._rigid.items():
            axis = "xyz".index(kind[-1])
            if kind.startswith("rotate"):
                ang[axis] = np.radians(theta[j])
            else:
                t[axis] = theta[j]
        return _rot_zyx(*ang), t

    def deform(self, theta: np.ndarray) -> np.ndarray:
        """Deformed vertices V(theta), (V, 3) float64."""
        b = self.blend(theta)
        if not self._rigid:
            return b
        r, t = self.rigid_transform(theta)
        return (b - self.pivot) @ r.T + self.pivot + t

    def vertex_jacobian(self, theta: np.ndarray) -> np.ndarray:
        """dV/dtheta, (P, V, 3): exact for blendshape and rigid controls (rotations per degree)."""
        theta = np.asarray(theta, dtype=np.float64)
        r, _ = self.rigid_transform(theta)
        out = np.zeros((self.n_params, len(self.vertices), 3))
        blend_cols = [j for j, p in enumerate(self.params) if p.rigid is None]
        for j in blend_cols:
            col = self._mix[:, j]
            nz = np.flatnonzero(col)
            if nz.size:
                out[j] = (col[nz].astype(np.float32) @ self._flat_deltas[nz]).reshape(-1, 3) @ r.T
        if self._rigid:
            local = self.blend(theta) - self.pivot
            for kind, j in self._rigid.items():
                axis = "xyz".index(kind[-1])
                if kind.startswith("translate"):
                    out[j, :, axis] = 1.0
                else:
                    out[j] = local @ self.rotation_derivative(theta, axis).T
        return out

    def rotation_derivative(self, theta: np.ndarray, axis: int) -> np.ndarray:
        """dR/d(angle about `axis`, in degrees) at theta."""
        ang = [0.0, 0.0, 0.0]
        for kind, j in self._rigid.items():
            if kind.startswith("rotate"):
                ang[("xyz").index(kind[-1])] = np.radians(theta[j])
        rx, ry, rz = _rx(ang[0]), _ry(ang[1]), _rz(ang[2])
        d = [_drx(ang[0]), _dry(ang[1]), _drz(ang[2])][axis]
        mats = [rz, ry, rx]
        mats[2 - axis] = d
        return mats[0] @ mats[1] @ mats[2] * (np.pi / 180.0)

    def vertex_normals(self, vertices: np.ndarray | None = None) -> np.ndarray:
        """Area-weighted unit vertex normals of the given (or neutral) vertices."""
        v = self.vertices if vertices is None else vertices
        f = self.faces
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        # each face's normal added to its three corners (bincount: many times faster than np.add.at)
        n = np.stack([sum(np.bincount(f[:, c], weights=fn[:, d], minlength=len(v)) for c in range(3))
                      for d in range(3)], axis=1)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)

    def with_params(self, params: list[Param]) -> Rig:
        """A copy of this rig with a different control list (targets and mesh shared)."""
        return Rig(self.vertices, self.uvs, self.faces, list(self.target_names), self.deltas, params,
                   self.pivot, dict(self.face_groups), self.name, self.occluders)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _drx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[0, 0, 0], [0, -s, -c], [0, c, -s]])


def _dry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[-s, 0, c], [0, 0, 0], [-c, 0, -s]])


def _drz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[-s, -c, 0], [c, -s, 0], [0, 0, 0]])


def _rot_zyx(ax: float, ay: float, az: float) -> np.ndarray:
    return _rz(az) @ _ry(ay) @ _rx(ax)
