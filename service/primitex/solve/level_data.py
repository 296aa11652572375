"""A pyramid level's constants and a texel's Jacobian factors, for the level solve (solve/level.py).

`LevelData` holds what never changes during a shot: the level's texel list on the GPU (a fixed random subset of
the covered texels), their triangles and barycentrics, the texel weights, dX/dtheta of every blendshape
control at every texel (in the head's rest frame) and the shading basis. `texel_dx` turns one texel pass's
samples into the factors of dB/dtheta = dI/dX_rest . dX_rest/dtheta; `gram_columns` gives gram.comp the same.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse

from ..gl.gram import GramReducer
from ..gl.lm import GpuLevelLM
from ..gl.projector import Projector, TexelSet
from ..rig.model import Rig
from .metric import Reference, orthonormal_basis, shading_basis


def rest_frame_vertex_normals(rig: Rig, theta: np.ndarray) -> np.ndarray:
    """The mesh's unit vertex normals (V, 3) at controls theta with the head's rigid motion left out."""
    return rig.vertex_normals(rig.deform(np.where(rig.is_rigid(), 0.0, np.asarray(theta, dtype=np.float64))))


class LevelData:
    """Per-level constants: the texel list on the GPU and dX/dtheta of blendshape controls at each texel."""

    def __init__(self, rig: Rig, projector: Projector, size: int, max_texels: int, weights: np.ndarray | None,
                 seed: int = 0, relevance_free: np.ndarray | None = None, relevance_min_m: float = 1e-4):
        index, tri, bary = projector.raster(size)
        w_all = np.ones(len(index)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)[index]
        self.relevant: np.ndarray | None = None
        if relevance_free is not None:
            moves = self._motion(rig, tri, bary, relevance_free) > relevance_min_m  # (N_all, P)
            w_all = np.where(moves.any(axis=1), w_all, 0.0)
        keep = np.flatnonzero(w_all > 0)
        if len(keep) > max_texels:
            rng = np.random.default_rng(seed + size)
            keep = np.sort(rng.choice(keep, size=max_texels, replace=False))
        self.size = size
        self.rig = rig
        self._basis: np.ndarray | None = None  # made on first use (shading_basis)
        self._rest_normals: np.ndarray | None = None  # made on first use (rest_normals)
        self._gram: GramReducer | None = None  # the GPU reduction, made on first use
        self._lm: GpuLevelLM | None = None  # the GPU's LM loop, made on first use
        self.gram_layouts: dict[bytes, tuple[np.ndarray, list[str]]] = {}  # gram_columns' layouts per column set
        self.texels: TexelSet = projector.texel_set(size, index[keep])
        self.weights = w_all[keep]
        self.tri = tri[keep]
        self.bary = bary[keep].astype(np.float64)
        self.corners = rig.faces[self.tri]  # (N, 3) vertex ids
        # texel points as one sparse product: (N, V) with each texel's barycentrics at its corners
        self._interp = scipy.sparse.csr_matrix(
            (self.bary.ravel(), self.corners.ravel(), np.arange(0, 3 * len(self.tri) + 1, 3)),
            shape=(len(self.tri), len(rig.vertices)))
        self.blend_idx = np.flatnonzero(~rig.is_rigid())
        # dX/dtheta_k in the head's rest frame for every blendshape control, (K, N, 3)
        theta0 = rig.defaults()
        dv = rig.vertex_jacobian(np.where(rig.is_rigid(), 0.0, theta0))[self.blend_idx]  # (K, V, 3)
        # dX_rest/dtheta at every texel, (N, 3, P): blendshape columns fixed, rigid ones filled per pass
        self.dx_full = np.zeros((self.n, 3, rig.n_params), dtype=np.float32)
        self.dx_full[:, :, self.blend_idx] = np.einsum("nc,kncd->ndk", self.bary, dv[:, self.corners])
        if relevance_free is not None:
            self.relevant = self._motion(rig, self.tri, self.bary.astype(np.float32), relevance_free) > relevance_min_m

    @staticmethod
    def _motion(rig: Rig, tri: np.ndarray, bary: np.ndarray, free: np.ndarray) -> np.ndarray:
        """How far (metres) each control moves each texel over its whole range, (N, P); rigid controls
        that are free move every texel (inf), locked controls none (0)."""
        theta0 = np.where(rig.is_rigid(), 0.0, rig.defaults())
        dv = rig.vertex_jacobian(theta0)  # (P, V, 3)
        span = rig.upper - rig.lower
        corners = rig.faces[tri]
        out = np.zeros((len(tri), rig.n_params))
        is_free = np.zeros(rig.n_params, bool)
        is_free[np.asarray(free, dtype=np.int64)] = True
        for k in range(rig.n_params):
            if not is_free[k]:
                continue
            if rig.params[k].rigid is not None:
                out[:, k] = np.inf
                continue
            d = np.einsum("nc,ncd->nd", bary, dv[k][corners])
            out[:, k] = np.linalg.norm(d, axis=1) * span[k]
        return out

    @property
    def n(self) -> int:
        return self.texels.n

    def shading_basis(self) -> np.ndarray:
        """The shading basis (N, 9) of this level's texels, orthonormal: spherical harmonics of the rest pose's
        normals (metric.shading_basis; the plate filter "log-shading" projects it out of every texture
        difference)."""
        if self._basis is None:
            self._basis = orthonormal_basis(shading_basis(self.rest_normals()))
        return self._basis

    def rest_normals(self) -> np.ndarray:
        """Unit normals (N, 3) of this level's texels at the rig's rest pose."""
        if self._rest_normals is None:
            self._rest_normals = self.model_normals(self.rig.defaults())
        return self._rest_normals

    def model_normals(self, theta: np.ndarray) -> np.ndarray:
        """Unit normals (N, 3) of this level's texels at controls theta, in the head's rest frame (the head's
        rigid motion left out): what an expression does to the shading, which the shading basis alone misses."""
        return self.texel_normals(rest_frame_vertex_normals(self.rig, theta))

    def texel_normals(self, vertex_normals: np.ndarray) -> np.ndarray:
        """Unit normals (N, 3) of this level's texels from the mesh's vertex normals (V, 3)."""
        normals = self._interp @ vertex_normals
        return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)

    def view_cosines(self, vertices: np.ndarray, eye: np.ndarray) -> np.ndarray:
        """Per texel the cosine between its normal on the posed mesh `vertices` (V, 3, world) and its ray to the
        camera centre `eye` (3,): 1 face-on, 0 at grazing (and for texels turned away)."""
        normals = self.texel_normals(self.rig.vertex_normals(vertices))
        to = np.asarray(eye, dtype=np.float64)[None, :] - self._interp @ vertices
        cos = np.einsum("nd,nd->n", normals, to) / np.maximum(np.linalg.norm(to, axis=1), 1e-12)
        return np.clip(cos, 0.0, 1.0)

    def gpu_lm(self, projector: Projector) -> GpuLevelLM:
        """This level's LM loop on the GPU (made on first use)."""
        if self._lm is None:
            self._lm = GpuLevelLM(projector)
        return self._lm

    def gram_reducer(self, projector: Projector) -> GramReducer:
        """This level's GPU reduction (made on first use; the blendshape columns are uploaded once)."""
        if self._gram is None:
            self._gram = GramReducer(projector, self.texels, self.dx_full[:, :, self.blend_idx])
        return self._gram

    def points_rest(self, blended: np.ndarray) -> np.ndarray:
        """Texel surface points (N, 3) of blended (rest-frame) vertices."""
        return self._interp @ blended

    def release(self) -> None:
        if self._gram is not None:
            self._gram.release()
            self._gram = None
        if self._lm is not None:
            self._lm.release()
            self._lm = None
        self.texels.release()


def robust_weights(references: list[Reference], rgb: np.ndarray, valid: np.ndarray, weights: np.ndarray,
                   sigmas: list[np.ndarray], c: float) -> np.ndarray:
    """Cauchy weights 1/sqrt(1 + r^2/c^2) per texel, r^2 its squared residual (centred, normalised, mean over
    channels and references) against candidate samples rgb, valid (N,): 1 where no reference sees it."""
    r2 = np.zeros(len(rgb))
    for ref, sigma in zip(references, sigmas, strict=True):
        both = ref.valid & valid & (weights > 0)
        if not both.any():
            continue
        d = ref.rgb / sigma[0] - rgb / sigma[1]
        d -= d[both].mean(axis=0)
        r2 += np.where(both, (d * d).mean(axis=1), 0.0)
    return 1.0 / np.sqrt(1.0 + r2 / (len(references) * c * c))


def texel_dx(rig: Rig, data: LevelData, samples: np.ndarray, theta: np.ndarray, cols: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """dI_c/dX_rest (N, 3, 3) and dX_rest/dtheta (N, 3, len(cols)) float32 from one pass's samples.

    Everything is expressed in the head's rest frame: dI/dX_rest = dI/dX . R, and dX_rest/dtheta is the
    interpolated blendshape delta (precomputed), R^T dR/dangle (X_rest - pivot) or R^T e_axis; their product
    is dB/dtheta. Relevance regions zero a control's columns where it does not move the texel.
    """
    n = data.n
    g = samples[:, 4:13].reshape(n, 3, 3)  # dI_c/dX (world)
    r, _ = rig.rigid_transform(theta)
    g_rest = (g.reshape(-1, 3) @ r.astype(np.float32)).reshape(n, 3, 3)
    dx = data.dx_full
    local = None
    for kind, j in rig.rigid_index().items():
        axis = "xyz".index(kind[-1])
        if kind.startswith("translate"):
            dx[:, :, j] = r[axis]  # R^T e_axis
        else:
            if local is None:
                local = data.points_rest(rig.blend(theta)) - rig.pivot
            dx[:, :, j] = local @ (r.T @ rig.rotation_derivative(theta, axis)).T
    if len(cols) != dx.shape[2] or np.any(cols != np.arange(dx.shape[2])):
        dx = dx[:, :, cols]
    if data.relevant is not None:
        dx = dx * data.relevant[:, None, cols]
    return g_rest, dx


def texel_jacobian(rig: Rig, data: LevelData, samples: np.ndarray, theta: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """dB/dtheta (N, 3, len(cols)) float32 for the controls `cols` from one pass's samples (see texel_dx)."""
    g_rest, dx = texel_dx(rig, data, samples, theta, cols)
    return np.matmul(g_rest, dx)


def gram_columns(rig: Rig, data: LevelData, theta: np.ndarray, cols: np.ndarray) -> dict[str, np.ndarray]:
    """What gram.comp needs to form dX_rest/dtheta for the controls `cols` (see GramReducer.reduce).

    The column layout (blendshape slots, rigid entries) depends only on `cols` and is kept per level; each
    step fills in the rigid motion's derivatives at theta.
    """
    kinds, entries = gram_layout(rig, data, cols)
    r, t = rig.rigid_transform(theta)
    qs = np.zeros((len(entries), 3, 3))
    vs = np.zeros((len(entries), 3))
    for i, kind in enumerate(entries):
        axis = "xyz".index(kind[-1])
        if kind.startswith("translate"):
            vs[i] = r[axis]  # R^T e_axis
        else:
            qs[i] = r.T @ rig.rotation_derivative(theta, axis)
    return {"col_kind": kinds, "rigid_q": qs.reshape(-1, 3, 3), "rigid_v": vs.reshape(-1, 3), "rot": r,
            "origin": rig.pivot + t}


def gram_layout(rig: Rig, data: LevelData, cols: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """gram.comp's column kinds for the controls `cols` (blendshape slot, or -(r+1) for rigid entry r) and the
    rigid entries' kinds in order; kept per level and column set."""
    key = np.asarray(cols, dtype=np.int64).tobytes()
    layout = data.gram_layouts.get(key)
    if layout is None:
        slot = {int(k): i for i, k in enumerate(data.blend_idx)}
        rigid = {j: kind for kind, j in rig.rigid_index().items()}
        kinds, entries = [], []
        for c in (int(c) for c in cols):
            if c in slot:
                kinds.append(slot[c])
            else:
                entries.append(rigid[c])
                kinds.append(-len(entries))
        layout = (np.array(kinds, dtype=np.int32), entries)
        data.gram_layouts[key] = layout
    return layout
