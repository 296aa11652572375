"""Key check and key refinement: where a key's mesh lands on its plate, and a camera that lines it up.

The tracker's texture metric cannot see a key that is off: the key's texture is whatever the plate shows
under the misplaced mesh, and every later frame is compared with it. What a single plate does show is
where the face's edges are. The mesh predicts edges from its geometry alone, whatever the skin, the
lighting or the background: its occluding contours (the outline, the nose's side in a turned head) and
its open boundaries (eye and mouth openings, the mesh's rim) that face the camera and are not hidden.

So the check is model-based edge alignment (as in RAPiD-style trackers): sample points along those
visible contour edges, search along each one's image normal for the strongest edge of the plate's
log-luminance (a log makes an edge's strength its contrast ratio: the same for a dark or a bright
background, a dim or a bright light), and fit a small camera correction (rotation, translation and focal
length, in the camera's own frame) to the offsets by iteratively reweighted least squares, coarse to
fine (the plate blurred less and the search window narrowed at each stage). Points whose profile has no
clear edge, or whose offset disagrees with the fit (clutter, hair, a wrong expression), get no weight.

A boundary is a contour only where the depth steps across it: rigs built of parts (the ICT face's mask
stitched onto a scalp) have seams, boundaries of both parts that the plate shows no edge at, and they once
carried the fit hundreds of pixels away. No step of the fit may lower the contours' edge score, and a fit
that would move the mesh by more than MAX_SHIFT_FRACTION of its size is reported as not checked
(KeyCheckError; the result JSON's `misalignment_px: null`) rather than as a figure.

`misalignment_px` is then the mean distance, over the key's visible vertices, between where the mesh
lands through the given camera and where it lands through the corrected one. `refine_camera` fits one
correction to all keys at once and returns the camera file with it applied (`--refine-keys`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.spatial.transform import Rotation

from ..camera import Camera, CameraFile
from ..rig.model import Rig

KEY_OK_PX = 4.0  # a key whose mesh lands further than this from the face is reported not ok
# several views refined as one rig: a key that the rig's cameras leave more than this further off its plate (mean
# px at REFERENCE_WIDTH, by the key check) than every view's camera refined on its own shows that the files do not
# hold as one rig; the views' cameras are then refined each on its own
RIG_AGREE_PX = 1.0
REFERENCE_WIDTH = 1280.0  # the stage sizes below are in pixels of a plate this wide (scaled to the plate)
# (blur sigma, search half-width, Gauss-Newton rounds) per stage, coarse to fine
STAGES = ((6.0, 40.0, 4), (3.0, 14.0, 4), (1.5, 6.0, 4), (1.0, 3.0, 3))
SHIFT_SEARCH_PX, SHIFT_STEP_PX, SHIFT_SIGMA_PX = 64.0, 4.0, 4.0  # the coarse grid search of an image shift
SAMPLE_SPACING_PX = 2.0  # contour sample spacing on the plate
MAX_SHIFT_FRACTION = 0.15  # a fit that moves the mesh more than this part of its size on the plate: not checked
LINE_SEARCH_HALVINGS, SCORE_TOLERANCE, SCORE_CAP = 5, 2e-3, 20.0  # a step must not lower the edge score
MIN_EDGE_POINTS = 24  # fewer weighted contour points than this: the key cannot be checked
# prior scales of the correction (a weak pull to none): rotation (rad), translation (m), log focal
PRIOR_SCALE = np.array([np.radians(3.0)] * 3 + [0.05] * 3 + [0.2])
PRIOR_WEIGHT = 1e-2
SEAM_JUMP, SEAM_JUMP_M = 0.006, 0.004  # the least depth step (relative, metres) across a contour
LUM_EPS = 1e-3  # added to the luminance before the log (plates are linear, ~0..1)


class KeyCheckError(ValueError):
    """A key that cannot be checked or lined up (no visible contour, no plate evidence); names the key."""


@dataclass(frozen=True)
class CameraCorrection:
    """A small camera correction in the camera's own frame: rotation vector (rad), translation (m), log focal."""

    params: np.ndarray

    @classmethod
    def none(cls) -> CameraCorrection:
        """No correction."""
        return cls(np.zeros(7))

    def matrix(self) -> np.ndarray:
        """The 4x4 camera-from-corrected-camera transform (right-multiplied onto world_from_camera)."""
        m = np.eye(4)
        m[:3, :3] = Rotation.from_rotvec(self.params[:3]).as_matrix()
        m[:3, 3] = self.params[3:6]
        return m

    def then(self, other: CameraCorrection) -> CameraCorrection:
        """The one correction that applies `self` and then `other` (in the corrected camera's own frame)."""
        m = self.matrix() @ other.matrix()
        p = np.concatenate([Rotation.from_matrix(m[:3, :3]).as_rotvec(), m[:3, 3], [self.params[6] + other.params[6]]])
        return CameraCorrection(p)

    def seen_from(self, mount: np.ndarray | None) -> CameraCorrection:
        """The same move of a camera rig expressed in the frame of a camera mounted at `mount` (4x4: the rig's
        reference camera from this one; None: the reference itself): a correction of the reference camera moves
        every camera fixed to it, and scales every focal length alike."""
        if mount is None:
            return self
        mount = np.asarray(mount, dtype=np.float64)
        m = np.linalg.inv(mount) @ self.matrix() @ mount
        return CameraCorrection(np.concatenate([Rotation.from_matrix(m[:3, :3]).as_rotvec(), m[:3, 3],
                                                [self.params[6]]]))

    def apply(self, cam: Camera) -> Camera:
        """`cam` with the correction: moved and turned in its own frame, focal length scaled."""
        s = float(np.exp(self.params[6]))
        return replace(cam, fx=cam.fx * s, fy=cam.fy * s,
                       world_from_camera=np.asarray(cam.world_from_camera) @ self.matrix())

    def apply_file(self, cameras: CameraFile) -> CameraFile:
        """The camera file with the correction applied to its base and to every per-frame override."""
        m = self.matrix()
        scale = float(np.exp(self.params[6]))

        def fix(d: Mapping[str, Any]) -> dict[str, Any]:
            out = dict(d)
            if "world_from_camera" in out:
                out["world_from_camera"] = (np.asarray(out["world_from_camera"], dtype=np.float64) @ m).tolist()
            if "focal_length_mm" in out:
                out["focal_length_mm"] = float(out["focal_length_mm"]) * scale
            return out

        return CameraFile(fix(cameras.base), {f: fix(d) for f, d in cameras.frames.items()},
                          f"{cameras.source} (refined from the keys)")

    def describe(self) -> str:
        """A short human summary: degrees, millimetres, percent of focal length."""
        p = self.params
        return (f"rotation {np.degrees(np.linalg.norm(p[:3])):.2f} deg, translation "
                f"{1000 * np.linalg.norm(p[3:6]):.1f} mm, focal length {100 * (np.exp(p[6]) - 1):+.2f}%")


@dataclass
class KeyCheck:
    """One key's check: the estimated mean offset of its mesh on the plate, and whether it is small enough."""

    frame: int
    misalignment_px: float
    ok: bool
    edge_points: int  # contour points that carried weight in the fit
    correction: CameraCorrection

    def to_json(self) -> dict[str, Any]:
        """The result JSON's `keys` entry (DESIGN.md): misalignment_px and ok."""
        return {"misalignment_px": round(float(self.misalignment_px), 3), "ok": bool(self.ok)}

    def warning(self, threshold_px: float = KEY_OK_PX) -> str:
        """The warning for a key that is not ok."""
        return (f"key {self.frame}: its mesh lands about {self.misalignment_px:.1f} px from the face on the plate "
                f"(more than {threshold_px:g} px): it will be tracked from a misplaced key; line it up with the "
                "plate or use --refine-keys")


@dataclass
class _Observation:
    """One key for the fit: its frame, controls, camera and the plate's edge images per stage."""

    frame: int
    theta: np.ndarray
    camera: Camera
    plate: np.ndarray
    # with several cameras fitted as one rig: this camera's place on it (the reference camera from this one,
    # 4x4; None: the reference) and the projector that renders through it (None: the aligner's)
    mount: np.ndarray | None = None
    projector: Any = None

    def corrected(self, c: np.ndarray) -> Camera:
        """This observation's camera under the rig correction `c` (in the reference camera's frame)."""
        return CameraCorrection(c).seen_from(self.mount).apply(self.camera)


def mount_of(reference: Camera, cam: Camera) -> np.ndarray:
    """Where `cam` sits on a rig whose reference camera is `reference`: the reference camera from `cam`, 4x4."""
    return np.linalg.inv(np.asarray(reference.world_from_camera, dtype=np.float64)) @ \
        np.asarray(cam.world_from_camera, dtype=np.float64)


def plate_edges(plate: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The gradient (gx, gy) of the plate's log-luminance blurred by `sigma` px: contrast-ratio edges."""
    rgb = np.asarray(plate, dtype=np.float32)[..., :3]
    lum = np.log(np.maximum(rgb.mean(axis=2), 0.0) + LUM_EPS)
    lum = gaussian_filter(lum, sigma, mode="nearest")
    gy, gx = np.gradient(lum)
    return gx, gy


class KeyAligner:
    """Finds where keys' meshes land against their plates' edges (check) and a camera that lines them up."""

    def __init__(self, rig: Rig, projector: Any, threshold_px: float = KEY_OK_PX):
        if not threshold_px > 0:
            raise ValueError(f"the key check's threshold must be positive, got {threshold_px!r}")
        self.rig, self.projector = rig, projector
        self.threshold_px = float(threshold_px)
        edges, owners = _edges(rig.faces)
        self._edges, self._owners = edges, owners  # (E, 2) vertex ids, (E, 2) face ids (-1: boundary)

    # ---- geometry -------------------------------------------------------------------------------------
    def _depth(self, theta: np.ndarray, cam: Camera, projector: Any = None) -> np.ndarray:
        """The mesh's depth map at `theta` through `cam` (linear depth, huge where no surface), rendered by
        `projector` (default: the aligner's)."""
        projector = self.projector if projector is None else projector
        projector.set_camera(cam)
        projector.update(theta)
        return projector.shadow_depth()

    def contour(self, verts: np.ndarray, cam: Camera, depth: np.ndarray, spacing_px: float, side_px: float = 2.5
                ) -> tuple[np.ndarray, np.ndarray]:
        """Visible contour samples: world points (M, 3) and the contour edge's 3D endpoints (M, 2, 3).

        Contour edges: boundary edges of a camera-facing triangle, and edges between a facing and a turned
        away triangle. Samples hidden behind other parts of the mesh (the depth map) are left out, and so are
        samples without a step in depth across them (`side_px` to either side): a seam where two parts of the
        mesh meet is a boundary of both but no edge on the plate.
        """
        pc = cam.to_camera(verts)
        tri = pc[self.rig.faces]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        facing = np.einsum("fd,fd->f", normal, tri.mean(axis=1)) < 0  # towards the camera at the origin
        o0, o1 = self._owners[:, 0], self._owners[:, 1]
        f0 = facing[o0]
        f1 = np.where(o1 >= 0, facing[np.maximum(o1, 0)], False)
        boundary = o1 < 0
        keep = (boundary & f0) | (~boundary & (f0 != f1))
        e = self._edges[keep]
        if len(e) == 0:
            return np.zeros((0, 3)), np.zeros((0, 2, 3))
        a, b = verts[e[:, 0]], verts[e[:, 1]]
        pa, _ = cam.project(a)
        pb, _ = cam.project(b)
        length = np.linalg.norm(pb - pa, axis=1)
        n = np.maximum(1, np.ceil(length / spacing_px).astype(np.int64))
        idx = np.repeat(np.arange(len(e)), n)
        start = np.cumsum(n) - n
        t = (np.arange(int(n.sum())) - np.repeat(start, n) + 0.5) / np.repeat(n, n)
        pts = a[idx] + t[:, None] * (b[idx] - a[idx])
        ends = np.stack([a[idx], b[idx]], axis=1)
        px, d = cam.project(pts)
        h, w = depth.shape
        inside = (d > 0) & (px[:, 0] >= 1) & (px[:, 0] < w - 1) & (px[:, 1] >= 1) & (px[:, 1] < h - 1)
        px, d, pts, ends = px[inside], d[inside], pts[inside], ends[inside]
        ix, iy = np.floor(px[:, 0]).astype(np.int64), np.floor(px[:, 1]).astype(np.int64)
        # the farthest surface around the point: at an outline the surface a pixel inside is nearer (it bulges
        # towards the camera), while a contour hidden behind another part has only nearer surface around it
        around = np.full(len(px), -np.inf)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                z = depth[np.clip(iy + dy, 0, h - 1), np.clip(ix + dx, 0, w - 1)]
                around = np.maximum(around, np.where(z < 1e29, z, -np.inf))
        visible = ~np.isfinite(around) | (d <= around + np.maximum(0.01 * d, 0.004))
        px, d, pts, ends = px[visible], d[visible], pts[visible], ends[visible]
        # a contour is a step in depth across it: the surface on one side, background or a farther surface on
        # the other. A boundary where two parts of the mesh meet (a seam: the face's mask against the scalp)
        # has the surface going on across it, and the plate shows no edge there.
        pa, _ = cam.project(ends[:, 0])
        pb, _ = cam.project(ends[:, 1])
        tangent = pb - pa
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        sides = []
        for sgn in (1.0, -1.0):
            q = px + sgn * side_px * normal
            jx = np.clip(np.floor(q[:, 0]).astype(np.int64), 0, w - 1)
            jy = np.clip(np.floor(q[:, 1]).astype(np.int64), 0, h - 1)
            z = depth[jy, jx].astype(np.float64)
            sides.append(np.where(z < 1e29, z, np.inf))
        near, far = np.minimum(*sides), np.maximum(*sides)
        step = ~np.isfinite(far) | (far - d > np.maximum(SEAM_JUMP * d, SEAM_JUMP_M) + 2.0 * np.abs(near - d))
        return pts[step], ends[step]

    def visible_vertices(self, verts: np.ndarray, cam: Camera, depth: np.ndarray) -> np.ndarray:
        """Indices of the vertices the camera sees (in the frame, not hidden by the mesh)."""
        px, d = cam.project(verts)
        h, w = depth.shape
        inside = (d > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        ids = np.flatnonzero(inside)
        ix = np.clip(np.floor(px[ids, 0]).astype(np.int64), 0, w - 1)
        iy = np.clip(np.floor(px[ids, 1]).astype(np.int64), 0, h - 1)
        return ids[d[ids] <= depth[iy, ix] + np.maximum(0.01 * d[ids], 0.004)]

    # ---- the fit --------------------------------------------------------------------------------------
    def fit(self, observations: Sequence[_Observation], what: str) -> tuple[CameraCorrection, int]:
        """One camera correction that lines every observation's contours up with its plate's edges.

        Each Gauss-Newton step must not lower the contours' edge score (`_edge_score`: halved until it does, else
        the stage ends), and a correction that moves the mesh by more than MAX_SHIFT_FRACTION of the face's size
        on the plate is no key near its plate: KeyCheckError (not checked) rather than a huge false figure.
        """
        scale = max(max(o.camera.width, o.camera.height) for o in observations) / REFERENCE_WIDTH
        meshes = [self.rig.deform(o.theta) for o in observations]
        limits = [MAX_SHIFT_FRACTION * _extent_px(v, o.camera) for o, v in zip(observations, meshes, strict=True)]
        used = 0
        c = self._coarse_shift(observations, meshes, scale)
        for sigma, reach, rounds in STAGES:
            sigma_px, reach_px = max(sigma * scale, 0.7), max(reach * scale, 2.5)
            edges = [plate_edges(o.plate, sigma_px) for o in observations]
            levels = [float(np.median(np.hypot(gx, gy))) + 1e-4 for gx, gy in edges]
            for _ in range(rounds):
                rows_j, rows_t, rows_w, seen, seen_limits = [], [], [], [], []
                corr = CameraCorrection(c)
                for o, verts, (gx, gy), level, limit in zip(observations, meshes, edges, levels, limits, strict=True):
                    cam = o.corrected(corr.params)
                    depth = self._depth(o.theta, cam, o.projector)
                    pts, ends = self.contour(verts, cam, depth, SAMPLE_SPACING_PX * max(scale, 0.5))
                    if len(pts) == 0:
                        continue
                    px, normal = _image_normals(cam, pts, ends)
                    offset, strength = _edge_offsets(gx, gy, px, normal, reach_px)
                    jac = _normal_jacobian(o, c, pts, px, normal)
                    rows_j.append(jac)
                    rows_t.append(offset)
                    rows_w.append(strength)
                    seen.append((o, pts, ends, gx, gy, level))
                    seen_limits.append(limit)
                if not rows_j:
                    raise KeyCheckError(f"{what}: the camera sees no contour of the mesh (outline, eye or mouth "
                                        "openings) to line up with the plate")
                jac, off, strength = np.concatenate(rows_j), np.concatenate(rows_t), np.concatenate(rows_w)
                step, weights = _robust_step(jac, off, strength, c)
                used = int(np.count_nonzero(weights > 0.05))
                if used < MIN_EDGE_POINTS:
                    raise KeyCheckError(f"{what}: only {used} contour point(s) of the mesh meet a clear edge of the "
                                        "plate; the key cannot be checked (is the face in the plate?)")
                moved = np.abs(jac @ step)
                big = float(np.percentile(moved, 90))
                if big > reach_px:  # a step past the search window is not trusted in full
                    step *= reach_px / big
                    big = reach_px
                before = _edge_score(seen, c)
                for _ in range(LINE_SEARCH_HALVINGS):  # a step that lowers the edge score is halved
                    if _edge_score(seen, c + step) >= before - SCORE_TOLERANCE * abs(before):
                        break
                    step, big = step / 2, big / 2
                else:
                    break  # no step along this direction helps: the stage has converged (or cannot go on)
                c = c + step
                for (o, pts, _, _, _, _), limit in zip(seen, seen_limits, strict=True):
                    a, _ = o.camera.project(pts)
                    b, _ = o.corrected(c).project(pts)
                    shift = float(np.linalg.norm(a - b, axis=1).mean())
                    if shift > limit:
                        raise KeyCheckError(
                            f"{what}: the fit moves the mesh {shift:.0f} px on the plate, more than "
                            f"{100 * MAX_SHIFT_FRACTION:.0f}% of the face's size ({limit:.0f} px): the key is not near "
                            "its plate or the plate's edges mislead the fit; it could not be checked")
                if big < 0.02 * scale:
                    break
        return CameraCorrection(c), used

    def _coarse_shift(self, observations: Sequence[_Observation], meshes: list[np.ndarray], scale: float
                      ) -> np.ndarray:
        """The correction (a turn of the camera) of the image shift, searched over a grid, that puts the most
        contour on strong plate edges: a start the fine stages cannot get from where the key is."""
        reach, step, sigma = SHIFT_SEARCH_PX * scale, max(SHIFT_STEP_PX * scale, 1.0), SHIFT_SIGMA_PX * scale
        grid = np.arange(-reach, reach + step / 2, step)
        score = np.zeros((len(grid), len(grid)))
        rows_j, rows_d = [], []
        for o, verts in zip(observations, meshes, strict=True):
            depth = self._depth(o.theta, o.camera, o.projector)
            pts, ends = self.contour(verts, o.camera, depth, SAMPLE_SPACING_PX * max(scale, 0.5))
            if len(pts) == 0:
                continue
            px, normal = _image_normals(o.camera, pts, ends)
            gx, gy = plate_edges(o.plate, sigma)
            level = np.median(np.hypot(gx, gy)) + 1e-4
            for i, dy in enumerate(grid):
                for j, dx in enumerate(grid):
                    q = px + np.array([dx, dy])
                    coords = [q[:, 1] - 0.5, q[:, 0] - 0.5]
                    sx = map_coordinates(gx, coords, order=1, mode="nearest")
                    sy = map_coordinates(gy, coords, order=1, mode="nearest")
                    score[i, j] += float(np.mean(np.abs(sx * normal[:, 0] + sy * normal[:, 1])) / level)
            for k in range(2):  # image motion of a turn about the camera's x and y axes
                dp, dm = np.zeros(7), np.zeros(7)
                dp[k], dm[k] = 1e-4, -1e-4
                a, _ = o.corrected(dp).project(pts)
                b, _ = o.corrected(dm).project(pts)
                rows_j.append((a - b) / 2e-4)
            rows_d.append(len(pts))
        if not rows_d:
            return np.zeros(7)
        i, j = np.unravel_index(int(np.argmax(score)), score.shape)
        shift = np.array([grid[j], grid[i]])
        if not np.any(shift):
            return np.zeros(7)
        # the turn (rx, ry) whose mean image motion is the shift
        jx = np.concatenate([r.reshape(-1, 2) for r in rows_j[0::2]])
        jy = np.concatenate([r.reshape(-1, 2) for r in rows_j[1::2]])
        jm = np.array([jx.mean(axis=0), jy.mean(axis=0)]).T  # (2 image axes, 2 angles)
        out = np.zeros(7)
        out[:2] = np.linalg.solve(jm, shift)
        return out

    def displacement_px(self, theta: np.ndarray, cam: Camera, correction: CameraCorrection) -> float:
        """Mean distance (px) between the visible vertices through `cam` and through the corrected camera."""
        verts = self.rig.deform(theta)
        ids = self.visible_vertices(verts, cam, self._depth(theta, cam))
        if ids.size == 0:
            ids = np.arange(len(verts))
        a, _ = cam.project(verts[ids])
        b, _ = correction.apply(cam).project(verts[ids])
        return float(np.linalg.norm(a - b, axis=1).mean())

    def check(self, frame: int, theta: np.ndarray, cam: Camera, plate: np.ndarray) -> KeyCheck:
        """Check one key: the correction its own plate asks for, and the mean offset on the plate it implies."""
        theta = np.asarray(theta, dtype=np.float64)
        corr, used = self.fit([_Observation(frame, theta, cam, plate)], f"key {frame}")
        mis = self.displacement_px(theta, cam, corr)
        return KeyCheck(frame, mis, mis < self.threshold_px, used, corr)

    def refine_rig(self, keys: Mapping[int, np.ndarray],
                   views: Sequence[tuple[CameraFile, Mapping[int, np.ndarray], Any]], what: str | None = None
                   ) -> CameraCorrection:
        """One correction of a rig of cameras from all keys (or solved frames) seen by all of them at once: the
        rig moved and turned as a whole and every focal length scaled alike, the cameras' places on it as their
        files say. `views`: per camera its file, its plates by frame and the projector that renders through it,
        the rig's reference camera first. Returns the correction in the reference camera's frame (a camera's
        own: `seen_from(mount_of(reference, camera))`)."""
        if not keys:
            raise KeyCheckError("no key to refine the cameras from")
        obs = []
        for i, (cameras, plates, projector) in enumerate(views):
            for f, th in sorted(keys.items()):
                cam = cameras.camera(f)
                mount = None if i == 0 else mount_of(views[0][0].camera(f), cam)
                obs.append(_Observation(f, np.asarray(th, dtype=np.float64), cam, plates[f], mount, projector))
        corr, _ = self.fit(obs, what or "keys " + ", ".join(str(f) for f in sorted(keys)))
        return corr

    def refine(self, keys: Mapping[int, np.ndarray], cameras: CameraFile, plates: Mapping[int, np.ndarray],
               what: str | None = None) -> tuple[CameraFile, CameraCorrection]:
        """One camera correction from all keys (or any solved frames: controls per frame) at once; the camera
        file with it applied, and the correction. `what` names them in errors (default: "keys 1001, 1012")."""
        if not keys:
            raise KeyCheckError("no key to refine the camera from")
        obs = [_Observation(f, np.asarray(th, dtype=np.float64), cameras.camera(f), plates[f])
               for f, th in sorted(keys.items())]
        corr, _ = self.fit(obs, what or "keys " + ", ".join(str(o.frame) for o in obs))
        return corr.apply_file(cameras), corr


def _edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2) and their one or two triangles (E, 2), -1 where there is none."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    owner = np.tile(np.arange(len(f)), 3)
    key = np.sort(e, axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    owners = np.full((len(uniq), 2), -1, dtype=np.int64)
    first = np.ones(len(order), dtype=bool)
    first[1:] = inv[order][1:] != inv[order][:-1]
    owners[inv[order][first], 0] = owner[order][first]
    second = ~first
    owners[inv[order][second], 1] = owner[order][second]  # a third triangle on one edge: the last one wins
    return uniq, owners


def _extent_px(verts: np.ndarray, cam: Camera) -> float:
    """The larger side (px) of the box the mesh's vertices in front of the camera cover on the plate."""
    px, d = cam.project(verts)
    px = px[d > 0]
    if len(px) == 0:
        return 0.0
    return float(np.max(px.max(axis=0) - px.min(axis=0)))


def _edge_score(seen: Sequence[tuple[_Observation, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]],
                c: np.ndarray) -> float:
    """How strongly the plate's edges lie under the contour samples through the corrected camera (mean of the
    normal gradient over its image median, capped): what a step of the fit must not lower."""
    total, count = 0.0, 0
    for o, pts, ends, gx, gy, level in seen:
        px, normal = _image_normals(o.corrected(c), pts, ends)
        coords = [px[:, 1] - 0.5, px[:, 0] - 0.5]
        sx = map_coordinates(gx, coords, order=1, mode="nearest")
        sy = map_coordinates(gy, coords, order=1, mode="nearest")
        g = np.abs(sx * normal[:, 0] + sy * normal[:, 1]) / level
        total += float(np.minimum(g, SCORE_CAP).sum())
        count += len(g)
    return total / max(count, 1)


def _image_normals(cam: Camera, pts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Contour samples on the plate (M, 2) and the unit image normals of their edges (M, 2)."""
    px, _ = cam.project(pts)
    pa, _ = cam.project(ends[:, 0])
    pb, _ = cam.project(ends[:, 1])
    tangent = pb - pa
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return px, np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _edge_offsets(gx: np.ndarray, gy: np.ndarray, px: np.ndarray, normal: np.ndarray, reach: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per contour point, the signed distance along its normal to the strongest plate edge within `reach`
    px (sub-pixel, by a parabola through the peak), and how clearly that edge stands out of its profile."""
    step = 0.5
    t = np.arange(-reach, reach + step / 2, step)
    q = px[:, None, :] + t[None, :, None] * normal[:, None, :]  # (M, K, 2)
    coords = [q[..., 1].ravel() - 0.5, q[..., 0].ravel() - 0.5]  # pixel (i, j) has its centre at (j+.5, i+.5)
    sx = map_coordinates(gx, coords, order=1, mode="nearest").reshape(len(px), len(t))
    sy = map_coordinates(gy, coords, order=1, mode="nearest").reshape(len(px), len(t))
    g = np.abs(sx * normal[:, 0:1] + sy * normal[:, 1:2])
    k = np.argmax(g, axis=1)
    rows = np.arange(len(px))
    peak = g[rows, k]
    inner = (k > 0) & (k < len(t) - 1)
    km, kp = np.clip(k - 1, 0, len(t) - 1), np.clip(k + 1, 0, len(t) - 1)
    gm, gp = g[rows, km], g[rows, kp]
    denom = gm - 2 * peak + gp
    frac = np.where(inner & (denom < 0), 0.5 * (gm - gp) / np.where(denom < 0, denom, -1.0), 0.0)
    offset = t[k] + np.clip(frac, -0.5, 0.5) * step
    level = np.median(g, axis=1) + 1e-4
    strength = np.where(inner, np.clip(peak / level - 1.5, 0.0, 20.0), 0.0)  # a peak well above its profile
    return offset, strength


def _normal_jacobian(o: _Observation, c: np.ndarray, pts: np.ndarray, px: np.ndarray, normal: np.ndarray
                     ) -> np.ndarray:
    """d(normal . pixel)/d(correction) of each contour point (M, 7), by central differences."""
    steps = np.array([1e-4] * 3 + [1e-4] * 3 + [1e-4])
    out = np.zeros((len(pts), 7))
    for k in range(7):
        dp, dm = c.copy(), c.copy()
        dp[k] += steps[k]
        dm[k] -= steps[k]
        a, _ = o.corrected(dp).project(pts)
        b, _ = o.corrected(dm).project(pts)
        out[:, k] = np.einsum("md,md->m", (a - b) / (2 * steps[k]), normal)
    return out


def _robust_step(jac: np.ndarray, offset: np.ndarray, strength: np.ndarray, c: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The correction step that best explains the edge offsets (IRLS, Tukey weights on the residuals, a weak
    prior towards no correction); returns the step and the final point weights."""
    w = strength.copy()
    step = np.zeros(7)
    inv_prior = 1.0 / PRIOR_SCALE ** 2
    for _ in range(6):
        if not np.any(w > 0):
            return np.zeros(7), w
        jw = jac * w[:, None]
        a = jac.T @ jw + PRIOR_WEIGHT * np.sum(w) * np.diag(inv_prior)
        b = jw.T @ offset - PRIOR_WEIGHT * np.sum(w) * inv_prior * c
        step = np.linalg.lstsq(a, b, rcond=None)[0]
        r = offset - jac @ step
        used = w > 0
        mad = float(np.median(np.abs(r[used] - np.median(r[used])))) if used.any() else 1.0
        s = max(1.4826 * mad, 0.25)
        u = r / (4.685 * s)
        w = strength * np.where(np.abs(u) < 1.0, (1 - u * u) ** 2, 0.0)
    return step, w
