"""Several views of one performance in one solve: the texture metric summed over cameras.

Each view (a camera file and a plate sequence with the same frame numbers) gives its own texture of
the face, with its own visibility, on its own texel set. A level's cost and normal equations at the
controls theta are the sum of the views' (each view's references weighted by the view's weight) plus
the regularisation once: a texel one camera does not see can still be seen by another, and directions
one camera sees poorly (depth, jawForward, mouthPucker) are seen by the other.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from ..camera import CameraFile
from ..gl.projector import Projector
from ..plates import PlateSequence
from ..rig.model import Rig
from .errors import TrackError
from .level import Evaluation, LevelSolver
from .level_data import LevelData
from .light import KeyLight
from .metric import NormalEquations, Reference
from .settings import SolveSettings

MAIN = "main"  # the name of the first view (a single-view solve's only one)


@dataclass
class View:
    """One camera's view of the shot: its camera file, its plates, its weight in the cost and its mask."""

    name: str
    cameras: CameraFile
    plates: PlateSequence
    weight: float = 1.0
    mask: np.ndarray | Callable[[int], np.ndarray] | None = None


@dataclass
class ViewsReference:
    """One level's reference textures, one per solved view (in the views' order), with the reference's
    weight in the cost (the anchor's weight, as a single view's Reference has)."""

    views: tuple[Reference, ...]
    weight: float = 1.0


def check_views(views: Sequence[View]) -> None:
    """Clear errors for views that cannot be solved together: no views, repeated names, weights that are
    negative or not finite, a first view of weight 0, or plates whose frame numbers differ from the first's."""
    if not views:
        raise TrackError("no views to track (give at least one camera and plate sequence)")
    names = [v.name for v in views]
    for name in names:
        if not isinstance(name, str) or not name.strip():
            raise TrackError(f"view names must be non-empty strings, got {name!r}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise TrackError(f"view name(s) used more than once: {', '.join(repeated)}")
    for v in views:
        if not np.isfinite(v.weight) or v.weight < 0:
            raise TrackError(f"view {v.name!r}: the weight must be a finite number >= 0, got {v.weight!r}")
    if views[0].weight <= 0:
        raise TrackError(f"view {views[0].name!r}: the first view's weight must be above 0, got {views[0].weight!r}")
    frames = list(views[0].plates.frames)
    for v in views[1:]:
        other = list(v.plates.frames)
        if other != frames:
            missing = sorted(set(frames) - set(other))
            extra = sorted(set(other) - set(frames))
            detail = "; ".join(part for part in (
                f"missing {_some(missing)}" if missing else "", f"extra {_some(extra)}" if extra else "") if part)
            raise TrackError(f"view {v.name!r}: its plates' frame numbers differ from view {views[0].name!r}'s "
                             f"({detail or 'in another order'}); every view needs a plate for each frame")


def _some(frames: list[int], n: int = 5) -> str:
    """A few frame numbers, for an error message."""
    head = ", ".join(map(str, frames[:n]))
    return head + (f" and {len(frames) - n} more" if len(frames) > n else "")


class _ViewPart(LevelSolver):
    """One view's data term of a several-view level: a LevelSolver without its regularisation (the
    several-view solver adds that once), whose mesh at the evaluated controls is deformed once for all views."""

    shared: tuple[bytes, np.ndarray] | None = None  # (theta's bytes, the mesh there), set by ViewsLevelSolver

    def _regularise(self, ne: NormalEquations, theta: np.ndarray, cols: np.ndarray) -> None:
        return None

    def sample(self, theta: np.ndarray, gradient: bool) -> np.ndarray:
        """LevelSolver.sample, with the shared mesh when it is theta's."""
        theta = np.asarray(theta)
        if self.shared is not None and self.shared[0] == theta.tobytes():
            self.projector.update(vertices=self.shared[1])
            return self.projector.sample(self.data.texels, gradient=gradient)
        return super().sample(theta, gradient)


class ViewsLevelSolver(LevelSolver):
    """A level solved against several views: the views' costs and normal equations at the same controls,
    summed, plus the regularisation (temporal, default, smooth and weak-direction pulls) once.

    `parts`: per view, its projector (with that view's plate and camera shown), its texel set at this level
    and its weight; `references`: the level's ViewsReference list. The first view's projector and texel set
    stand for the level wherever LevelSolver needs one (the weak directions come from the summed J^T J).
    The numpy paths only (the GPU reduction holds one view): the tracker solves several views on "cpu".
    """

    def __init__(self, rig: Rig, parts: Sequence[tuple[Projector, LevelData, float]],
                 references: Sequence[ViewsReference], settings: SolveSettings, prior: np.ndarray | None = None,
                 hold: np.ndarray | None = None, keys: np.ndarray | None = None):
        first_pr, first_data, _ = parts[0]
        main_refs = [Reference(r.views[0].rgb, r.views[0].valid, r.weight) for r in references]
        super().__init__(rig, first_pr, first_data, main_refs, settings, prior, hold, keys)
        self.parts: list[_ViewPart] = []
        for i, (pr, data, weight) in enumerate(parts):
            refs = [replace(r.views[i], weight=r.weight * weight) for r in references]
            self.parts.append(_ViewPart(rig, pr, data, refs, settings))
        # the pulls (hold_weak_directions) as strong as against one view's data: the views' J^T J is their sum
        self.information_share = 1.0 / sum(weight for _, _, weight in parts)
        # the views whose texels are the main view's (the UV raster does not depend on the camera): their shading
        # bases are the main view's too (the texels' normals at the same controls), made once for all of them
        self._same_texels = [i > 0 and np.array_equal(d.tri, first_data.tri) and np.array_equal(d.bary, first_data.bary)
                             for i, (_, d, _) in enumerate(parts)]

    def set_light(self, light: KeyLight | None) -> None:
        """Every view's shading bases with the run's key light (a light fixed in the world lights every view's
        texels alike)."""
        super().set_light(light)
        for part in self.parts:
            part.set_light(light)

    def set_robust_at(self, theta: np.ndarray | None) -> None:
        """Every view's robust weights from its residual at `theta`."""
        super().set_robust_at(theta)
        for part in self.parts:
            part.set_robust_at(theta)

    def evaluate(self, theta: np.ndarray, cols: np.ndarray, jacobian: bool = True) -> Evaluation:
        """The views' evaluations at theta summed, the regularisation added once; the Jacobian sums of each
        view are made when `complete()` asks for them (before the next evaluation)."""
        self.nfev += 1
        theta = np.asarray(theta)
        shared = (theta.tobytes(), self.rig.deform(theta))
        for part in self.parts:
            part.shared = shared
        evs = []
        for part, same in zip(self.parts, self._same_texels, strict=True):
            if same and part._bases is None:
                part._bases = self.parts[0]._bases
            evs.append(part.evaluate(theta, cols, jacobian))
        reg = NormalEquations.zeros(len(cols))
        self._regularise(reg, theta, cols)
        total = NormalEquations.zeros(len(cols))
        for ev in evs:
            total.cost += ev.ne.cost
            total.n_valid += ev.ne.n_valid
            total.n_seen += ev.ne.n_seen
        total.cost += reg.cost
        self.last_counts = (total.n_valid, total.n_seen)
        generation = self.nfev

        def finish(ne: NormalEquations) -> None:
            for part in _complete_all(evs):  # summed in the views' order: the same answer as one after the other
                ne.jtj += part.jtj
                ne.jtr += part.jtr
            ne.jtj += reg.jtj
            ne.jtr += reg.jtr

        return Evaluation(total, finish, lambda: self.nfev == generation)


_POOL: ThreadPoolExecutor | None = None


def _complete_all(evs: Sequence[Evaluation]) -> list[NormalEquations]:
    """Every view's Jacobian sums (`Evaluation.complete`), in threads: numpy work on each view's own arrays, with
    no GL, that releases the GIL, so the views' sums run side by side on the cores the GL passes leave idle."""
    global _POOL
    if len(evs) < 2 or (os.cpu_count() or 1) < 2:
        return [ev.complete() for ev in evs]
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 2), thread_name_prefix="primitex-views")
    futures = [_POOL.submit(ev.complete) for ev in evs[1:]]
    first = evs[0].complete()
    return [first, *(f.result() for f in futures)]
