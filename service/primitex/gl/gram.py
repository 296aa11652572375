"""The solver's normal-equation sums on the GPU: Z^T Z per reference from one compute pass (gram.comp).

texels.comp leaves every texel's colour, validity and plate gradient in the texel set's sample buffer;
gram.comp turns them into the rows of Z (see `primitex.solve.metric.gram_rows` for the same rows in
numpy) and reduces Z^T Z in workgroup partial sums, and gram_sum.comp adds those. A solver step reads
back (P+6)^2 floats per reference instead of the texels x controls Jacobian.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from functools import cache, partial

import moderngl
import numpy as np

from . import pose
from .context import activate
from .programs import compute, mark_uniforms, uniforms_hold
from .projector import Projector, ProjectorError, TexelSet

MAX_COLS = 72  # P + 6
MAX_PARAMS = MAX_COLS - 6
MAX_REFS = 2
MAX_RIGID = pose.MAX_RIGID
CHUNK = 16  # texels per workgroup step
EXTRA_COLS = 6  # e_r, e_g, e_b, d, hidden, count
N_STATS = 13  # texstats.comp: w^2, then (a, a^2, b, b^2) per channel
# the constants compiled into the shaders (programs.compute writes them in: the .comp files do not declare them)
GRAM_DEFINES = {"MAX_COLS": MAX_COLS, "MAX_REFS": MAX_REFS, "CHUNK": CHUNK}  # gram.comp
STATS_DEFINES = {"MAX_REFS": MAX_REFS, "N_STATS": N_STATS}  # texstats.comp, sigmas.comp


_owners = itertools.count(1)


def n_entries(n_cols: int) -> int:
    """Entries of the upper triangle of a Gram matrix of `n_cols` columns."""
    return n_cols * (n_cols + 1) // 2


class GramReducer:
    """Z^T Z of one texel list on the GPU for up to two references (a level's solve)."""

    def __init__(self, projector: Projector, texels: TexelSet, blend_dx: np.ndarray, max_groups: int = 512):
        dx = np.asarray(blend_dx, dtype=np.float32)
        if dx.ndim != 3 or dx.shape[0] != texels.n or dx.shape[1] != 3:
            raise ProjectorError(f"blend_dx must be (texels, 3, controls) = ({texels.n}, 3, K), got {dx.shape}")
        self.projector, self.texels = projector, texels
        self.ctx: moderngl.Context = projector.ctx
        activate(self.ctx)
        self._gram = compute(self.ctx, "gram.comp", GRAM_DEFINES)
        self._sum = compute(self.ctx, "gram_sum.comp")
        self._texstats = compute(self.ctx, "texstats.comp", STATS_DEFINES)
        self._stats: tuple[moderngl.Buffer, moderngl.Buffer] | None = None
        n = texels.n
        # [slot][texel][xyz]: consecutive texels of one control are adjacent
        self._dx = self.ctx.buffer(np.ascontiguousarray(dx.transpose(2, 0, 1)).tobytes() if dx.size else b"\0" * 16)
        self._refs = self.ctx.buffer(reserve=max(MAX_REFS * n * 16, 16))
        self._scales = self.ctx.buffer(reserve=MAX_REFS * 9 * 4)  # gram.comp's binding 16
        self._scales_written: bytes | None = None
        self._sigmas: moderngl.ComputeShader | None = None
        self.n_refs = 0
        self._token = next(_owners)  # names this reducer's uniforms in the shared gram.comp
        self._refs_version = 0
        self._sources: list[tuple[object, ...] | None] = [None] * MAX_REFS  # what each reference slot holds
        self.groups = max(1, min(-(-n // CHUNK), max_groups))
        self._partials: moderngl.Buffer | None = None
        self._total: moderngl.Buffer | None = None
        self._cols = 0

    def set_references(self, rgb: Sequence[np.ndarray], weight: Sequence[np.ndarray],
                       sources: Sequence[tuple[object, ...]] | None = None) -> None:
        """The references' colours (N, 3) and per-texel weights (N,) (0 where a reference does not see it).

        `sources` names, per reference, the objects its colours and weights are made from (the key frame's
        texture stays the same over a segment): a slot whose sources are the very objects it was last
        written from is not packed and uploaded again. The reducer keeps them, so they stay those objects.
        """
        if not 1 <= len(rgb) <= MAX_REFS or len(rgb) != len(weight):
            raise ProjectorError(f"1 to {MAX_REFS} references, each with colours and weights, got {len(rgb)}")
        n = self.texels.n
        activate(self.ctx)
        for q, (c, w) in enumerate(zip(rgb, weight, strict=True)):
            src = None if sources is None else tuple(sources[q])
            last = self._sources[q]
            if src is not None and last is not None and len(src) == len(last) and all(
                    a is b for a, b in zip(src, last, strict=True)):
                continue
            packed = np.empty((n, 4), dtype=np.float32)
            packed[:, :3] = c
            packed[:, 3] = w
            self._refs.write(packed, offset=q * n * 16)
            self._sources[q] = src
        for q in range(len(rgb), MAX_REFS):
            if self._sources[q] != ():
                self._refs.write(np.zeros((n, 4), np.float32), offset=q * n * 16)
                self._sources[q] = ()
        self.n_refs = len(rgb)
        self._refs_version += 1

    def _buffers(self, n_cols: int) -> None:
        if self._cols == n_cols:
            return
        for b in (self._partials, self._total):
            if b is not None:
                b.release()
        values = MAX_REFS * n_entries(n_cols)
        self._partials = self.ctx.buffer(reserve=self.groups * values * 4)
        self._total = self.ctx.buffer(reserve=values * 4)
        self._cols = n_cols

    def reduce(self, col_kind: np.ndarray, rigid_q: np.ndarray, rigid_v: np.ndarray, rot: np.ndarray,
               origin: np.ndarray, inv_sa: np.ndarray, inv_sb: np.ndarray, shift: np.ndarray,
               hidden_cost: float) -> np.ndarray:
        """Z^T Z (n_refs, P+6, P+6) float64 from the texel set's current samples (texels.comp ran last).

        col_kind (P,): the blend_dx slot of each column, or -(r+1) for rigid column r whose dX_rest/dtheta
        is rigid_q[r] @ (X_rest - pivot) + rigid_v[r]; rot/origin: X = rot @ (X_rest - pivot) + origin;
        inv_sa, inv_sb, shift (n_refs, 3): the metric's per-channel scales and the offset subtracted from d.
        """
        c = self.configure(col_kind, len(rigid_v), hidden_cost)
        self.write_scales(inv_sa, inv_sb, shift)
        self.write_pose(rigid_q, rigid_v, rot, origin)
        self.run()
        flat = np.frombuffer(self.total.read(), dtype=np.float32).astype(np.float64)
        return self.unpack(flat, c)

    def configure(self, col_kind: np.ndarray, n_rigid: int, hidden_cost: float) -> int:
        """gram.comp's constants for a solve over columns `col_kind` (see reduce); returns the column count."""
        kinds = np.asarray(col_kind, dtype=np.int32)
        p = len(kinds)
        if not 1 <= p <= MAX_PARAMS:
            raise ProjectorError(f"the GPU reduction takes 1 to {MAX_PARAMS} controls, got {p}")
        if self.n_refs == 0:
            raise ProjectorError("set_references() must come before reduce()")
        if n_rigid > MAX_RIGID:
            raise ProjectorError(f"at most {MAX_RIGID} rigid controls, got {n_rigid}")
        c = p + EXTRA_COLS
        activate(self.ctx)
        self._buffers(c)
        g = self._gram
        key = (self._token, self._refs_version, kinds.tobytes(), float(hidden_cost))
        if not uniforms_hold(g, "solve", key):  # constant over a level's solve: written once
            g["n_texels"].value = self.texels.n
            g["n_params"].value = p
            g["n_refs"].value = self.n_refs
            _write_array(g, "col_kind", np.pad(kinds, (0, MAX_COLS - p)), np.int32)
            if "hidden_cost" in g:
                g["hidden_cost"].value = float(hidden_cost)
            mark_uniforms(g, "solve", key)
        return c

    def write_scales(self, inv_sa: np.ndarray, inv_sb: np.ndarray, shift: np.ndarray) -> None:
        """The metric's per-channel scales and residual offsets (n_refs, 3) each, for gram.comp (uploaded only
        when they change)."""
        block = np.zeros((MAX_REFS, 3, 3), np.float32)
        for k, arr in enumerate((inv_sa, inv_sb, shift)):
            a = np.asarray(arr, np.float32).reshape(-1, 3)
            block[: len(a), k] = a
        data = block.tobytes()
        if data != self._scales_written:
            self._scales.write(data)
            self._scales_written = data

    def write_pose(self, rigid_q: np.ndarray, rigid_v: np.ndarray, rot: np.ndarray, origin: np.ndarray) -> None:
        """The rigid motion and the rigid columns' derivatives into the projector's pose buffer."""
        pr = self.projector
        pivot = pr.rig.pivot
        pr.pose.write(pose.motion(rot, np.asarray(origin) - pivot, pivot), offset=4 * pose.ROT)
        pr.pose.write(pose.rigid_columns(rigid_q, rigid_v), offset=4 * pose.RIGID_Q)

    def bind(self) -> None:
        """Bind this reducer's buffers (gram.comp's and gram_sum.comp's bindings, 3 to 8 and 16) and the mesh."""
        assert self._partials is not None and self._total is not None
        self.projector._bind_mesh()
        self._scales.bind_to_storage_buffer(16)
        self.texels.buffer.bind_to_storage_buffer(3)
        self.texels.out.bind_to_storage_buffer(4)
        self._dx.bind_to_storage_buffer(5)
        self._refs.bind_to_storage_buffer(6)
        self._partials.bind_to_storage_buffer(7)
        self._total.bind_to_storage_buffer(8)

    def run(self, indirect: moderngl.Buffer | None = None, gram_offset: int = 0, sum_offset: int = 0) -> None:
        """gram.comp then gram_sum.comp with the uniforms reduce() set (lm.comp's loop runs them `indirect`)."""
        self.bind()
        self.ctx.memory_barrier()
        g, s = self._gram, self._sum
        if indirect is None:
            g.run(group_x=self.groups)
        else:
            g.run_indirect(indirect, gram_offset)
        self.ctx.memory_barrier()
        values = MAX_REFS * n_entries(self._cols)
        s["n_values"].value = values
        s["n_groups"].value = self.groups
        if indirect is None:
            s.run(group_x=self.sum_groups)
        else:
            s.run_indirect(indirect, sum_offset)

    def loop_calls(self, indirect: moderngl.Buffer, gram_offset: int, sum_offset: int) -> list[Callable[[], None]]:
        """The bare dispatches of run(indirect, ...) for a loop that has just run it in full (bindings and
        uniforms left as run() made them)."""
        barrier = self.ctx.memory_barrier
        return [partial(self._gram.run_indirect, indirect, gram_offset), barrier,
                partial(self._sum.run_indirect, indirect, sum_offset), barrier]

    @property
    def sum_groups(self) -> int:
        """gram_sum.comp's workgroups for the current column count."""
        return -(-MAX_REFS * n_entries(self._cols) // 64)

    @property
    def total(self) -> moderngl.Buffer:
        """The reduced Gram matrices, packed upper triangles, MAX_REFS of them (float32)."""
        assert self._total is not None
        return self._total

    def unpack(self, flat: np.ndarray, c: int) -> np.ndarray:
        """(n_refs, c, c) symmetric Gram matrices from the packed upper triangles."""
        iu, il = _triangle(c)
        upper = flat.reshape(MAX_REFS, -1)[: self.n_refs]
        out = np.empty((self.n_refs, c, c))
        out[:, iu[0], iu[1]] = upper
        out[:, il[0], il[1]] = upper[:, _mirror(c)]
        return out

    def texture_stats(self) -> np.ndarray:
        """(n_refs, 13) float64 sums over the texels both frames see, weights squared: w^2, then per channel
        w^2 a, w^2 a^2, w^2 b, w^2 b^2 (texstats.comp) from the texel set's current samples."""
        total = self._texture_stats_pass()
        flat = np.frombuffer(total.read(), dtype=np.float32).astype(np.float64)
        return flat.reshape(MAX_REFS, N_STATS)[: self.n_refs]

    def sigmas_on_gpu(self) -> None:
        """texture_stats() and solve.metric.sigmas_from_stats on the GPU (sigmas.comp), into the scales that
        gram.comp reads: the first evaluation of a level queued whole needs no read-back for them."""
        total = self._texture_stats_pass()
        prog = self._sigmas
        if prog is None:
            prog = self._sigmas = compute(self.ctx, "sigmas.comp", STATS_DEFINES)
        prog["n_refs"].value = self.n_refs
        total.bind_to_storage_buffer(8)
        self._scales.bind_to_storage_buffer(16)
        self.ctx.memory_barrier()
        prog.run(group_x=1)
        self.ctx.memory_barrier()
        self._scales_written = None  # what the host wrote last is no longer there

    def _texture_stats_pass(self) -> moderngl.Buffer:
        if self.n_refs == 0:
            raise ProjectorError("set_references() must come before texture_stats()")
        activate(self.ctx)
        groups = max(1, min(-(-self.texels.n // 256), 64))
        values = MAX_REFS * N_STATS
        if self._stats is None:
            self._stats = (self.ctx.buffer(reserve=64 * values * 4), self.ctx.buffer(reserve=values * 4))
        partials, total = self._stats
        p = self._texstats
        p["n_texels"].value = self.texels.n
        p["n_refs"].value = self.n_refs
        self.texels.out.bind_to_storage_buffer(4)
        self._refs.bind_to_storage_buffer(6)
        partials.bind_to_storage_buffer(7)
        self.ctx.memory_barrier()
        p.run(group_x=groups)
        self.ctx.memory_barrier()
        s = self._sum
        s["n_values"].value = values
        s["n_groups"].value = groups
        total.bind_to_storage_buffer(8)
        s.run(group_x=-(-values // 64))
        self.ctx.memory_barrier()
        return total

    def release(self) -> None:
        """Free the GPU buffers."""
        activate(self.ctx)
        for b in (self._dx, self._refs, self._scales, self._partials, self._total, *(self._stats or ())):
            if b is not None:
                b.release()


@cache
def _triangle(n_cols: int) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Row/column indices of a Gram matrix's upper triangle (the order gram.comp writes) and strict lower one."""
    return np.triu_indices(n_cols), np.tril_indices(n_cols, -1)


@cache
def _mirror(n_cols: int) -> np.ndarray:
    """For each strict-lower entry (i > j), the position of (j, i) in the packed upper triangle."""
    iu = np.triu_indices(n_cols)
    pos = np.full((n_cols, n_cols), -1, dtype=np.int64)
    pos[iu] = np.arange(len(iu[0]))
    il = np.tril_indices(n_cols, -1)
    return pos[il[1], il[0]]


def _write_array(prog: moderngl.ComputeShader, name: str, values: np.ndarray, dtype: type) -> None:
    """Write a uniform array whole (compilers may keep fewer elements than declared: write those)."""
    if name not in prog:
        return
    u = prog[name]
    flat = np.ascontiguousarray(values, dtype=dtype).reshape(len(values), -1)
    prog[name].write(flat[: max(u.array_length, 1)].tobytes())
