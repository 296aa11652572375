"""A procedural face rig: a head-sized superellipsoid shell facing +Z with face features and ARKit-like targets.

The surface is a grid over (longitude, latitude) from -100 to +100 degrees across and -65 to +75 degrees
up, so it wraps past the cheeks (a turned head hides its far side) and is open at the back. The grid is
denser at the front (the texture gets more texels where the camera looks) and the UVs are the grid
parameters, so they are one-to-one by construction (glTF convention: the forehead is at small v).
Features are z displacements in front-view coordinates (x right = the subject's left, y up, metres):
a nose that protrudes ~3 cm, brows, eye sockets, cheekbones, lips and chin. Two eye openings and the
mouth are real holes. Expression targets are smooth, compactly supported displacement fields of a few
millimetres to ~1.5 cm; `_L` targets act on the subject's left (+x).
"""

from __future__ import annotations

import numpy as np

from primitex.rig.model import Param, Rig
from primitex.rig.validate import uv_overlap

MAX_REGIONS = 40  # extra procedural targets beyond the named expressions
EXPRESSIONS = (
    "jawOpen", "mouthSmile_L", "mouthSmile_R", "cheekPuff", "mouthPucker", "browInnerUp",
    "browDown_L", "browDown_R", "eyeBlink_L", "eyeBlink_R", "noseSneer_L", "noseSneer_R",
    "mouthLeft", "mouthRight", "mouthFunnel", "jawLeft", "browOuterUp_L", "browOuterUp_R",
    "mouthShrugUpper", "jawForward",
)
RIGID_CONTROLS = (
    ("head_rx", "rotate_x", 30.0), ("head_ry", "rotate_y", 30.0), ("head_rz", "rotate_z", 30.0),
    ("head_tx", "translate_x", 0.05), ("head_ty", "translate_y", 0.05), ("head_tz", "translate_z", 0.05),
)
PIVOT = (0.0, -0.09, -0.02)  # neck-ish: below and behind the face

_LON = np.radians(100.0)
_LAT_MID, _LAT_HALF = np.radians(5.0), np.radians(70.0)
_A, _B, _C, _EPS = 0.088, 0.108, 0.098, 0.8  # semi-axes (m) and superellipsoid exponent
_UV_MARGIN = 0.01


def make_head(n_expressions: int = 14, resolution: int = 96, rigid: bool = True, seed: int = 0) -> Rig:
    """The procedural head rig: `n_expressions` targets on a `resolution` x `resolution` grid.

    The first 20 are named ARKit expressions; beyond them (up to 60, for benchmarks of many-control rigs)
    come `region01`, `region02`, ...: smooth local displacements at seeded places on the face.
    """
    if not 1 <= n_expressions <= len(EXPRESSIONS) + MAX_REGIONS:
        raise ValueError(f"n_expressions must be 1..{len(EXPRESSIONS) + MAX_REGIONS}, got {n_expressions}")
    if resolution < 32:
        raise ValueError(f"resolution must be at least 32 (the holes need a few vertices), got {resolution}")
    f = _Features(np.random.default_rng(seed), seed)

    # grid: rows top (t=0) to bottom, columns left (-x) to right (+x); UVs are the grid parameters
    s, t = np.meshgrid(np.linspace(0.0, 1.0, resolution), np.linspace(0.0, 1.0, resolution))
    s, t = s.ravel(), t.ravel()
    idx = np.arange(resolution * resolution).reshape(resolution, resolution)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()  # top-left, bottom-left
    c, d = idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()  # top-right, bottom-right
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([c, b, d], 1)])  # CCW seen from +Z

    # openings: drop triangles whose centroid (front view) lies in an eye or the mouth, then move the rim
    # vertices (in the grid parameters, so UVs follow) onto the ellipse for a clean edge
    x, y, _, _ = _surface(s, t, f)
    fx, fy = x[faces].mean(1), y[faces].mean(1)
    holes = f.holes()
    hole = np.zeros(len(faces), bool)
    for hx, hy, rx, ry in holes:
        hole |= ((fx - hx) / rx) ** 2 + ((fy - hy) / ry) ** 2 < 1.0
    rim = np.intersect1d(np.unique(faces[hole]), np.unique(faces[~hole]))
    faces = faces[~hole]
    s_new, t_new = _snap_to_holes(s[rim], t[rim], f, holes)
    ds, dt = s_new - s[rim], t_new - t[rim]
    cell = 1.0 / (resolution - 1) ** 2 / 2  # parameter-space area of an untouched triangle
    for _ in range(12):  # shorten the moves that would fold or squash a triangle (keeps UVs one-to-one)
        ss, tt = s.copy(), t.copy()
        ss[rim], tt[rim] = s[rim] + ds, t[rim] + dt
        area = _signed_area(ss, tt, faces)
        bad = np.isin(rim, faces[area > -0.2 * cell].ravel())
        if not bad.any():
            break
        ds[bad] *= 0.5
        dt[bad] *= 0.5
    for attempt in range(8):  # and those that make two triangles overlap in UV across a thin hole
        ss, tt = s.copy(), t.copy()
        ss[rim], tt[rim] = s[rim] + ds, t[rim] + dt
        report = uv_overlap(np.stack([ss, tt], 1), faces, grid=2048)
        if report is None:
            break
        bad = np.isin(rim, faces[report.triangles].ravel())
        ds[bad] *= 0.0 if attempt == 7 else 0.5
        dt[bad] *= 0.0 if attempt == 7 else 0.5
    s[rim], t[rim] = s[rim] + ds, t[rim] + dt
    used = np.unique(faces)
    remap = np.full(len(s), -1, np.int64)
    remap[used] = np.arange(len(used))
    faces = remap[faces].astype(np.int32)
    s, t = s[used], t[used]
    x0, y0, z0, fr = _surface(s, t, f)
    verts = np.stack([x0, y0, z0], 1)
    m = _UV_MARGIN
    uvs = np.stack([m + (1 - 2 * m) * s, m + (1 - 2 * m) * t], 1)

    rig0 = Rig(verts, uvs, faces, [], np.zeros((0, len(verts), 3)), [], np.array(PIVOT), name="procedural_head")
    normals = rig0.vertex_normals()
    names = list(EXPRESSIONS[:n_expressions])
    names += [f"region{i + 1:02d}" for i in range(n_expressions - len(names))]
    deltas = np.stack([f.target(n, verts, normals, x0, y0) * fr[:, None] for n in names]).astype(np.float32)
    params = [Param(n, 0.0, 1.0, 0.0, {n: 1.0}) for n in names]
    if rigid:
        params += [Param(n, -r, r, 0.0, rigid=k) for n, k, r in RIGID_CONTROLS]
    return Rig(verts, uvs, faces, names, deltas, params, np.array(PIVOT),
               face_groups={"skin": np.arange(len(faces))}, name="procedural_head")


class _Features:
    """Positions and sizes of the face features (jittered a little by the seed) and the targets built on them."""

    def __init__(self, rng: np.random.Generator, seed: int = 0) -> None:
        self.seed = seed
        def j(v: float, mm: float = 1.0) -> float:
            return float(v + rng.normal(0.0, mm * 1e-3 / 2))

        def k(v: float) -> float:
            return float(v * (1.0 + 0.06 * np.clip(rng.normal(), -2, 2)))

        self.eye_x, self.eye_y = abs(j(0.032)), j(0.028)
        self.eye_rx, self.eye_ry = k(0.0125), k(0.0045)
        self.mouth_y, self.mouth_rx, self.mouth_ry = j(-0.046), k(0.022), k(0.0026)
        self.nose_h = k(0.024)
        self.nose_tip_y = j(-0.022)
        self.brow = k(0.006)
        self.cheek = k(0.006)
        self.chin = k(0.008)
        self.lip = k(0.006)

    def holes(self) -> list[tuple[float, float, float, float]]:
        return [(-self.eye_x, self.eye_y, self.eye_rx, self.eye_ry), (self.eye_x, self.eye_y, self.eye_rx, self.eye_ry),
                (0.0, self.mouth_y, self.mouth_rx, self.mouth_ry)]

    def relief(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Outward (z) relief of the neutral face at front-view coordinates (x, y)."""
        ty = self.nose_tip_y
        bridge = 0.024
        u = np.clip((bridge - y) / (bridge - ty), 0.0, 1.0)
        h = 0.004 + self.nose_h * u**1.4
        h = h * (1.0 - _smoothstep(ty - 0.001, ty - 0.013, y)) * (1.0 - _smoothstep(bridge, bridge + 0.016, y))
        rx = 0.0065 + 0.0085 * u
        nose = h * np.clip(1.0 - (x / rx) ** 2, 0.0, None) ** 1.5
        nose += 0.004 * _bump(x, y, 0.0, ty + 0.002, 0.011, 0.010)
        ala = 0.006 * (_bump(x, y, 0.014, ty - 0.003, 0.008, 0.008) + _bump(x, y, -0.014, ty - 0.003, 0.008, 0.008))
        ex, ey = self.eye_x, self.eye_y
        socket = -0.012 * (_bump(x, y, ex, ey, 0.024, 0.017) + _bump(x, y, -ex, ey, 0.024, 0.017))
        lids = 0.007 * (_bump(x, y, ex, ey, 0.016, 0.010) + _bump(x, y, -ex, ey, 0.016, 0.010))
        brow = self.brow * (_bump(x, y, 0.03, ey + 0.02, 0.032, 0.012) + _bump(x, y, -0.03, ey + 0.02, 0.032, 0.012))
        cheek = self.cheek * (_bump(x, y, 0.045, 0.0, 0.03, 0.025) + _bump(x, y, -0.045, 0.0, 0.03, 0.025))
        my = self.mouth_y
        lips = self.lip * (_bump(x, y, 0.0, my + 0.006, 0.027, 0.009)
                           + 0.85 * _bump(x, y, 0.0, my - 0.006, 0.023, 0.009))
        corners = -0.003 * (_bump(x, y, 0.026, my, 0.007, 0.007) + _bump(x, y, -0.026, my, 0.007, 0.007))
        chin = self.chin * _bump(x, y, 0.0, my - 0.032, 0.026, 0.018)
        return nose + ala + socket + lids + brow + cheek + lips + corners + chin

    def target(self, name: str, v: np.ndarray, n: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The displacement field (V, 3) in metres of target `name` at full weight."""
        side = 1.0
        base = name
        if name.endswith("_L") or name.endswith("_R"):
            side = 1.0 if name.endswith("_L") else -1.0
            base = name[:-2]
        d = np.zeros_like(v)
        my = self.mouth_y
        ex, ey = side * self.eye_x, self.eye_y

        def add(w: np.ndarray, vec: tuple[float, float, float]) -> None:
            d[:] += w[:, None] * np.asarray(vec)[None, :]

        if base in ("jawOpen", "jawLeft", "jawForward"):
            w = self._jaw_weight(x, y)
            if base == "jawOpen":
                ang = 0.12
                hinge = np.array([0.0, -0.005, -0.02])
                p = v - hinge
                c, s = np.cos(ang), np.sin(ang)
                rot = np.stack([p[:, 0], c * p[:, 1] - s * p[:, 2], s * p[:, 1] + c * p[:, 2]], 1)
                d[:] = (rot - p) * w[:, None]
            elif base == "jawLeft":
                add(w, (0.007, 0.0, 0.0))
            else:
                add(w, (0.0, -0.001, 0.007))
        elif base == "mouthSmile":
            add(_bump(x, y, side * 0.024, my, 0.02, 0.016), (side * 0.005, 0.008, -0.003))
            add(_bump(x, y, side * 0.036, my + 0.026, 0.022, 0.02), (side * 0.001, 0.004, 0.004))
            add(_bump(x, y, ex, ey - 0.006, 0.014, 0.006), (0.0, 0.0015, 0.0))  # squint of the lower lid
        elif base == "cheekPuff":
            w = _bump(x, y, 0.042, my + 0.008, 0.026, 0.026) + _bump(x, y, -0.042, my + 0.008, 0.026, 0.026)
            d[:] = n * (0.011 * w)[:, None]
            add(_bump(x, y, 0.0, my, 0.024, 0.014), (0.0, 0.0, 0.002))
        elif base == "mouthPucker":
            w = _bump(x, y, 0.0, my, 0.034, 0.022)
            d[:] = np.stack([-0.3 * x * w, -0.25 * (y - my) * w, 0.009 * w], 1)
        elif base == "mouthFunnel":
            w = _bump(x, y, 0.0, my, 0.03, 0.02)
            open_ = np.tanh((y - my) / 0.003)
            d[:] = np.stack([-0.12 * x * w, (0.0035 + 0.0005 * open_) * open_ * w, 0.006 * w], 1)
        elif base == "browInnerUp":
            w = _bump(x, y, 0.012, ey + 0.022, 0.022, 0.02) + _bump(x, y, -0.012, ey + 0.022, 0.022, 0.02)
            add(w, (0.0, 0.008, 0.001))
        elif base == "browDown":
            add(_bump(x, y, side * 0.03, ey + 0.02, 0.028, 0.02), (-side * 0.002, -0.006, 0.001))
        elif base == "browOuterUp":
            add(_bump(x, y, side * 0.046, ey + 0.02, 0.022, 0.02), (0.0, 0.007, 0.0))
        elif base == "eyeBlink":
            dx = (x - ex) / (self.eye_rx * 1.15)
            lateral = np.clip(1.0 - dx**2, 0.0, None)
            rim = ey + self.eye_ry * np.sqrt(np.clip(1.0 - ((x - ex) / self.eye_rx) ** 2, 0.0, None))
            above = y >= ey
            w_up = np.where(above, 1.0 - _smoothstep(rim, ey + 0.015, y), 0.0) * lateral
            add(w_up, (0.0, -2.0 * self.eye_ry, 0.002))
            d[:, 1] += np.where(above, 0.0, 0.0015 * (1.0 - _smoothstep(ey - self.eye_ry, ey - 0.01, y)) * lateral)
        elif base == "noseSneer":
            add(_bump(x, y, side * 0.012, self.nose_tip_y + 0.008, 0.012, 0.015), (side * 0.001, 0.004, 0.001))
            add(_bump(x, y, side * 0.01, ey + 0.012, 0.012, 0.01), (0.0, -0.002, 0.0))
        elif base in ("mouthLeft", "mouthRight"):
            sgn = 1.0 if base == "mouthLeft" else -1.0  # the mouth slides to that side, its corner there tucks in
            add(_bump(x, y, sgn * 0.01, my, 0.036, 0.026), (sgn * 0.008, 0.0, 0.0))
            add(_bump(x, y, sgn * 0.026, my, 0.012, 0.012), (0.0, 0.002, -0.004))
        elif base.startswith("region"):
            # a bump of 1-2 cm at a seeded place, moving 3-6 mm in a seeded direction
            rng = np.random.default_rng(self.seed * 1000 + int(base[6:]))
            cx, cy = rng.uniform(-0.05, 0.05), rng.uniform(-0.06, 0.05)
            r = rng.uniform(0.01, 0.02)
            vec = rng.normal(size=3)
            add(_bump(x, y, cx, cy, r, r), tuple(rng.uniform(0.003, 0.006) * vec / np.linalg.norm(vec)))
        elif base == "mouthShrugUpper":
            add(_bump(x, y, 0.0, my + 0.008, 0.026, 0.011), (0.0, 0.004, 0.002))
        else:  # pragma: no cover - EXPRESSIONS lists only the names above
            raise ValueError(f"unknown expression {name!r}")
        return d

    def _jaw_weight(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        my = self.mouth_y
        ax = np.abs(x)
        width = 0.0025 + 0.02 * _smoothstep(0.6 * self.mouth_rx, 1.8 * self.mouth_rx, ax)
        w = _smoothstep(my + 0.0005, my - width, y)
        return w * (1.0 - _smoothstep(0.05, 0.078, ax))


def _surface(s: np.ndarray, t: np.ndarray, f: _Features) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Neutral surface at grid parameters (s, t) in [0, 1]: x, y, z and the front weight of the features."""
    lon = _LON * _warp(2 * s - 1)
    lat = _LAT_MID + _LAT_HALF * _warp(1 - 2 * t)
    cl = _spow(np.cos(lat), _EPS)
    x = _A * cl * _spow(np.sin(lon), _EPS)
    y = _B * _spow(np.sin(lat), _EPS)
    z = _C * cl * _spow(np.cos(lon), _EPS)
    low = _smoothstep(0.0, -_B, y)  # narrower jaw and chin
    x = x * (1.0 - 0.2 * low)
    z = z - 0.012 * low * (np.abs(x) / _A) ** 2
    front = _smoothstep(0.0, 0.6 * _C, z)  # features only on the front
    return x, y, z + front * f.relief(x, y), front


def _signed_area(s: np.ndarray, t: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed parameter-space (UV) area of each face; negative for every face of the intact grid (v down)."""
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    return 0.5 * ((s[b] - s[a]) * (t[c] - t[a]) - (t[b] - t[a]) * (s[c] - s[a]))


def _snap_to_holes(s: np.ndarray, t: np.ndarray, f: _Features,
                   holes: list[tuple[float, float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Grid parameters moved so that each point's front-view (x, y) lies on its nearest hole's ellipse."""
    s, t = s.copy(), t.copy()
    x, y, _, _ = _surface(s, t, f)
    r2 = np.stack([((x - hx) / rx) ** 2 + ((y - hy) / ry) ** 2 for hx, hy, rx, ry in holes])
    which = np.argmin(r2, axis=0)
    hole = np.array(holes)[which]  # (n, 4): centre x, y and semi-axes
    q = np.stack([x, y], 1) - hole[:, :2]
    r = hole[:, 2:]
    for _ in range(8):  # towards the nearest point of the ellipse: q -= F grad F / |grad F|^2
        fval = ((q / r) ** 2).sum(1) - 1.0
        grad = 2 * q / r**2
        q = q - (fval / np.maximum((grad**2).sum(1), 1e-30))[:, None] * grad
    target = hole[:, :2] + q
    h = 1e-6
    for _ in range(4):  # Newton on (s, t) -> (x, y)
        x, y, _, _ = _surface(s, t, f)
        xs, ys, _, _ = _surface(s + h, t, f)
        xt, yt, _, _ = _surface(s, t + h, f)
        j = np.stack([np.stack([(xs - x) / h, (xt - x) / h], -1), np.stack([(ys - y) / h, (yt - y) / h], -1)], 1)
        step = np.linalg.solve(j, (target - np.stack([x, y], 1))[..., None])[..., 0]
        s, t = s + step[:, 0], t + step[:, 1]
    return s, t


def _warp(p: np.ndarray) -> np.ndarray:
    """Monotone map of [-1, 1] onto itself, about 1.8x denser at 0 (more vertices and texels at the front)."""
    alpha = 0.55
    return alpha * p + (1 - alpha) * p**3


def _spow(v: np.ndarray, e: float) -> np.ndarray:
    return np.sign(v) * np.abs(v) ** e


def _smoothstep(e0: float | np.ndarray, e1: float | np.ndarray, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _bump(x: np.ndarray, y: np.ndarray, cx: float, cy: float, rx: float, ry: float) -> np.ndarray:
    """Smooth compactly supported bump: (1 - r^2)^3 inside the ellipse, 0 outside."""
    r2 = ((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2
    return np.clip(1.0 - r2, 0.0, None) ** 3
