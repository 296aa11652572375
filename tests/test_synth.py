"""primitex.synth: the procedural head, the skin albedo, pyrender plates and synthetic shots (real GL on llvmpipe)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from primitex.camera import Camera, CameraFile, look_at
from primitex.rig import load_gltf, load_rig, uv_overlap, validate_rig
from primitex.rig.model import Param, Rig
from primitex.synth import EXPRESSIONS, make_head, skin_albedo


@pytest.fixture(scope="module")
def head() -> Rig:
    return make_head()


@pytest.fixture(scope="module")
def renderer(head: Rig):
    from primitex.synth.render import PlateRenderer

    r = PlateRenderer(head, skin_albedo(256, seed=3), (480, 360))
    yield r
    r.close()


def _camera(w: int, h: int, eye, target=(0.0, 0.0, 0.05), fx: float | None = None, fy: float | None = None,
            offset=(0.0, 0.0)) -> Camera:
    fx = fx if fx is not None else 1.4 * w
    fy = fy if fy is not None else fx
    return Camera(w, h, fx, fy, w / 2 + offset[0], h / 2 + offset[1], look_at(np.array(eye), np.array(target)))


def _ray_hits(origin: np.ndarray, ends: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Möller-Trumbore: t in (0, 1) of the first hit of each segment origin -> end with the triangles, (R, F)."""
    d = ends - origin  # (R, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]  # (F, 3)
    p = np.cross(d[:, None, :], e2[None])  # (R, F, 3)
    det = (p * e1[None]).sum(-1)
    inv = np.where(np.abs(det) > 1e-15, 1.0 / np.where(det == 0, 1, det), 0.0)
    s = origin[None, None, :] - tri[None, :, 0]
    u = (s * p).sum(-1) * inv
    q = np.cross(s, e1[None])
    v = (d[:, None, :] * q).sum(-1) * inv
    t = (q * e2[None]).sum(-1) * inv
    ok = (np.abs(det) > 1e-15) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
    return np.where(ok, t, np.inf)


# ---- head ---------------------------------------------------------------------------------------------
def test_head_size_uvs_one_to_one_and_in_range(head: Rig) -> None:
    v, uv = head.vertices, head.uvs
    assert 0.16 <= np.ptp(v[:, 0]) <= 0.2 and 0.18 <= np.ptp(v[:, 1]) <= 0.24
    assert np.abs(v.mean(0)).max() < 0.06  # centred near the origin
    assert uv.min() >= 0.0 and uv.max() <= 1.0
    assert uv_overlap(uv, head.faces, grid=2048) is None
    validate_rig(head, "procedural head")
    assert uv[np.argmax(v[:, 1]), 1] < 0.1  # glTF: the top of the head is at small v
    assert uv[np.argmin(v[:, 1]), 1] > 0.9
    assert uv[np.argmax(v[:, 0]), 0] > 0.9  # u grows with +x


def test_head_faces_ccw_outward(head: Rig) -> None:
    v, f = head.vertices, head.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert ((n * v[f].mean(1)).sum(1) > 0).all()  # the shell is star-shaped about the origin
    front = v[f].mean(1)[:, 2] > 0.08
    assert (n[front, 2] > 0).mean() > 0.97  # the face looks down +Z


def test_head_has_eye_and_mouth_holes(head: Rig) -> None:
    f = head.faces
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    border = uniq[count == 1]
    # boundary loops = connected components of the border edges
    parent = {int(a): int(a) for a in border.ravel()}

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in border:
        parent[find(int(a))] = find(int(b))
    loops: dict[int, list[int]] = {}
    for a in parent:
        loops.setdefault(find(a), []).append(a)
    centres = sorted((head.vertices[ids].mean(0) for ids in loops.values() if len(ids) < 200), key=lambda c: c[1])
    assert len(loops) == 4 and len(centres) == 3  # the outer border, two eyes, the mouth
    mouth, eye_a, eye_b = centres
    assert abs(mouth[0]) < 0.005 and -0.06 < mouth[1] < -0.03
    assert sorted([eye_a[0], eye_b[0]]) == pytest.approx([-0.032, 0.032], abs=0.004)
    assert 0.015 < eye_a[1] < 0.045
    # a ray straight through the mouth and each eye hits nothing
    tri = head.vertices[f]
    for c in centres:
        start = np.array([c[0], c[1], 0.5])
        assert np.isinf(_ray_hits(start, np.array([[c[0], c[1], -0.5]]), tri)).all()


def test_nose_occludes_the_far_cheek(head: Rig) -> None:
    v, f = head.vertices, head.faces
    tri = v[f]
    nose_tip = v[np.argmax(v[:, 2])]
    assert abs(nose_tip[0]) < 0.003 and nose_tip[2] - v[np.abs(v[:, 0] - 0.03) < 0.003, 2].max() > 0.02
    cheek = np.flatnonzero((v[:, 0] > -0.032) & (v[:, 0] < -0.012) & (v[:, 1] > -0.03) & (v[:, 1] < 0.0))
    target = np.array([0.0, 0.0, 0.05])
    ang = np.radians(25.0)
    turned = target + 0.6 * np.array([np.sin(ang), 0.0, np.cos(ang)])  # seen from the +x side
    frontal = target + np.array([0.0, 0.0, 0.6])
    for eye, expect in ((turned, True), (frontal, False)):
        t = _ray_hits(eye, v[cheek], tri)
        own = np.isin(f, cheek).any(1)  # the faces around each target point end at t = 1
        t[:, own] = np.inf
        blocked = t.min(1) < 0.999
        if not expect:
            assert not blocked.any()
            continue
        assert blocked.sum() >= 5
        hit = v[f[np.argmin(t[blocked], axis=1)]].mean(1)
        assert (np.abs(hit[:, 0]) < 0.02).all() and (hit[:, 2] > 0.1).all()  # by the nose


def test_expression_targets_distinct_and_localized(head: Rig) -> None:
    assert head.target_names == list(EXPRESSIONS[:14])
    d = head.deltas.reshape(len(head.target_names), -1, 3).astype(np.float64)
    mag = np.linalg.norm(d, axis=2)
    for name, m in zip(head.target_names, mag, strict=True):
        assert 0.003 <= m.max() <= 0.02, name
        assert (m > 1e-4).mean() < 0.3, name  # localized
    flat = d.reshape(len(d), -1)
    corr = np.abs(np.corrcoef(flat))
    np.fill_diagonal(corr, 0)
    assert corr.max() < 0.9
    names = head.target_names
    xs = head.vertices[:, 0]
    for base in ("mouthSmile", "browDown", "eyeBlink", "noseSneer"):
        left, right = mag[names.index(base + "_L")], mag[names.index(base + "_R")]
        assert (xs * left).sum() / left.sum() > 0.005 and (xs * right).sum() / right.sum() < -0.005  # _L is +x
    smile, puff = mag[names.index("mouthSmile_L")] > 1e-3, mag[names.index("cheekPuff")] > 1e-3
    assert (smile & puff).sum() > 0.3 * smile.sum()  # overlapping regions, the paper's hard cases
    theta = head.defaults()
    theta[names.index("jawOpen")] = 1.0
    chin = np.argmin(np.abs(head.vertices[:, 1] + 0.08) + np.abs(xs))
    assert head.deform(theta)[chin, 1] < head.vertices[chin, 1] - 0.008  # the jaw opens downwards


def test_head_controls() -> None:
    rig = make_head(n_expressions=20, resolution=64, seed=1)
    assert len(rig.target_names) == 20
    by = {p.name: p for p in rig.params}
    assert (by["head_ry"].min, by["head_ry"].max, by["head_ry"].rigid) == (-30, 30, "rotate_y")
    assert (by["head_tz"].min, by["head_tz"].max, by["head_tz"].rigid) == (-0.05, 0.05, "translate_z")
    assert all((by[n].min, by[n].max) == (0.0, 1.0) for n in rig.target_names)
    assert rig.pivot[1] < -0.05 and rig.pivot[2] < 0.0  # neck-ish
    assert not make_head(rigid=False).rigid_index()
    with pytest.raises(ValueError):
        make_head(n_expressions=61)
    many = make_head(n_expressions=44, resolution=48)  # the 50-control benchmark rig: seeded region targets
    assert many.n_params == 50 and many.target_names[20:22] == ["region01", "region02"]
    moved = np.linalg.norm(many.deltas[20:], axis=2).max(axis=1)
    assert np.all(moved > 1e-3)  # every region target moves the surface (by millimetres)
    peaks = {int(np.argmax(np.linalg.norm(d, axis=1))) for d in many.deltas[20:]}
    assert len(peaks) >= 20  # at different places on the face


def test_skin_albedo_detail_at_every_scale() -> None:
    a = skin_albedo(512, seed=1)
    assert a.shape == (512, 512, 3) and a.dtype == np.float32
    assert 0.0 <= a.min() and a.max() <= 1.0
    r, g, b = a.reshape(-1, 3).mean(0)
    assert r > g > b  # skin-like
    lum = a.mean(2)
    for k in (1, 2, 4, 8):  # mean gradient at every pyramid scale (512^2 .. 64^2)
        m = lum.reshape(512 // k, k, 512 // k, k).mean((1, 3))
        assert np.abs(np.diff(m, axis=1)).mean() > 0.01 * m.mean(), k
    assert np.array_equal(a, skin_albedo(512, seed=1)) and not np.array_equal(a, skin_albedo(512, seed=2))


# ---- renderer -------------------------------------------------------------------------------------------
def _quad_rig() -> Rig:
    v = np.array([[-0.05, -0.04, 0.0], [0.05, -0.04, 0.0], [0.05, 0.04, 0.0], [-0.05, 0.04, 0.0]])
    uv = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    return Rig(v, uv, np.array([[0, 1, 2], [0, 2, 3]]), [], np.zeros((0, 4, 3)), [Param("p")])


def _polygon_centroid(p: np.ndarray) -> tuple[float, np.ndarray]:
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    area = cr.sum() / 2
    return abs(area), np.array([((x + xn) * cr).sum(), ((y + yn) * cr).sum()]) / (6 * area)


def test_pyrender_projection_matches_camera_project() -> None:
    from primitex.synth.render import PlateRenderer

    rig = _quad_rig()
    w, h = 400, 300
    r = PlateRenderer(rig, np.ones((8, 8, 3), np.float32), (w, h))
    try:
        for eye, fx, fy, off in (([0.0, 0.0, 0.5], 520.0, 520.0, (0, 0)),
                                 ([0.12, -0.05, 0.4], 480.0, 530.0, (23.5, -17.25))):
            cam = _camera(w, h, eye, target=(0.01, 0.005, 0.0), fx=fx, fy=fy, offset=off)
            img, cov = r.render(rig.defaults(), cam, flat=True, return_mask=True)
            px, _ = cam.project(rig.vertices)
            area, centre = _polygon_centroid(px)
            yy, xx = np.mgrid[0:h, 0:w] + 0.5  # pixel centres
            got = np.array([(cov * xx).sum(), (cov * yy).sum()]) / cov.sum()
            assert np.abs(got - centre).max() < 0.5, (got, centre)
            assert np.abs(got - centre).max() < 0.1  # in practice far tighter than the 0.5 px asked
            assert cov.sum() == pytest.approx(area, rel=0.01)
            inside = cov > 0.5
            assert xx[inside].min() - 0.5 == pytest.approx(px[:, 0].min(), abs=1.0)
            assert yy[inside].max() + 0.5 == pytest.approx(px[:, 1].max(), abs=1.0)
            assert np.allclose(img[cov == 1], 1.0, atol=1e-6)  # unlit white
            assert np.allclose(img[cov == 0], 0.05, atol=1e-7)  # background
    finally:
        r.close()


def test_texture_orientation_marker(head: Rig) -> None:
    """Coloured dots painted into the albedo at three vertices' UVs (glTF, v down) appear on those vertices."""
    from primitex.synth.render import PlateRenderer

    n = 512
    albedo = np.full((n, n, 3), 0.1, np.float32)
    v, uv = head.vertices, head.uvs
    picks = [np.argmin(np.abs(v[:, 0]) + np.abs(v[:, 1] - 0.07) - 0.1 * v[:, 2]),  # forehead
             np.argmin(np.abs(v[:, 0] - 0.05) + np.abs(v[:, 1] + 0.02) - 0.1 * v[:, 2]),  # subject's left cheek
             np.argmin(np.abs(v[:, 0] + 0.02) + np.abs(v[:, 1] + 0.075) - 0.1 * v[:, 2])]  # chin, right
    rows, cols = np.mgrid[0:n, 0:n] + 0.5
    for ch, i in enumerate(picks):
        u0, v0 = uv[i] * n
        albedo[(cols - u0) ** 2 + (rows - v0) ** 2 < 3.5**2, ch] = 1.0
    w, h = 640, 480
    cam = _camera(w, h, [0.1, 0.06, 0.55], fx=900.0)
    r = PlateRenderer(head, albedo, (w, h))
    try:
        theta = head.defaults()
        theta[head.param_names.index("head_ry")] = 8.0
        theta[head.param_names.index("jawOpen")] = 0.5
        img = r.render(theta, cam, flat=True)
    finally:
        r.close()
    px, _ = cam.project(head.deform(theta)[picks])
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    for ch in range(3):
        wgt = np.clip(img[..., ch] - 0.1, 0, None) * (img[..., (ch + 1) % 3] < 0.5)
        assert wgt.sum() > 2.0, ch
        got = np.array([(wgt * xx).sum(), (wgt * yy).sum()]) / wgt.sum()
        assert np.abs(got - px[ch]).max() < 0.75, (ch, got, px[ch])


def test_unlit_render_reproduces_albedo(head: Rig) -> None:
    """FLAT plates are the albedo sampled at each pixel's UV (texels cover several pixels here: no filtering)."""
    from scipy.ndimage import map_coordinates

    from primitex.synth.render import PlateRenderer

    w, h = 480, 360
    cam = _camera(w, h, [0.05, 0.03, 0.45], fx=700.0)
    theta = head.defaults()
    theta[head.param_names.index("mouthSmile_L")] = 0.7
    n = 64
    albedo = skin_albedo(n, seed=4)
    # a UV ramp texture tells which UV each pixel sees (linear, so bilinear filtering and MSAA keep it exact)
    ramp = np.zeros((n, n, 3), np.float32)
    ramp[..., 0] = (np.arange(n) + 0.5)[None, :] / n
    ramp[..., 1] = (np.arange(n) + 0.5)[:, None] / n
    out = []
    for tex in (ramp, albedo):
        r = PlateRenderer(head, tex, (w, h))
        try:
            out.append(r.render(theta, cam, flat=True, return_mask=True))
        finally:
            r.close()
    (uvimg, cov), (img, _) = out
    inner = cov == 1.0
    inner[1:-1, 1:-1] &= inner[:-2, 1:-1] & inner[2:, 1:-1] & inner[1:-1, :-2] & inner[1:-1, 2:]
    assert inner.sum() > 30000
    coords = [uvimg[inner, 1] * n - 0.5, uvimg[inner, 0] * n - 0.5]
    want = np.stack([map_coordinates(albedo[..., c], coords, order=1, mode="nearest") for c in range(3)], 1)
    err = np.abs(img[inner] - want)
    assert err.mean() < 1e-3 and np.percentile(err, 99) < 5e-3
    assert np.allclose(img[cov == 0], 0.05)


def test_lit_render_is_linear_and_noise(head: Rig, renderer) -> None:
    from primitex.synth.render import Light

    cam = _camera(renderer.width, renderer.height, [0.0, 0.0, 0.55], fx=650.0)
    theta = head.defaults()
    a, cov = renderer.render(theta, cam, light=Light(intensity=0.8, ambient=0.1), return_mask=True)
    b = renderer.render(theta, cam, light=Light(intensity=1.6, ambient=0.2))
    face = cov == 1.0
    ratio = (b[face] - 0.0) / np.maximum(a[face], 1e-6)
    assert np.median(ratio) == pytest.approx(2.0, rel=0.01)  # radiance doubles with the light: linear output
    assert 0.05 < a[face].mean() < 0.6
    c = renderer.render(theta, cam, light=Light(intensity=0.8, ambient=0.1), noise=0.01,
                        rng=np.random.default_rng(0))
    assert np.std(c - a) == pytest.approx(0.01, rel=0.05)
    assert a.dtype == np.float32 and a.shape == (renderer.height, renderer.width, 3)
    # a new pose uploads new vertices into the live renderer: same image as a fresh renderer's
    from primitex.synth.render import PlateRenderer

    theta[head.param_names.index("jawOpen")] = 1.0
    theta[head.param_names.index("head_ry")] = -12.0
    moved = renderer.render(theta, cam)
    fresh = PlateRenderer(head, renderer._albedo, (renderer.width, renderer.height))
    try:
        assert np.abs(fresh.render(theta, cam) - moved).max() < 1e-5
    finally:
        fresh.close()
    assert np.abs(moved - renderer.render(head.defaults(), cam)).max() > 0.1


def test_render_leaves_another_egl_context_current(head: Rig, renderer) -> None:
    moderngl = pytest.importorskip("moderngl")
    try:
        ctx = moderngl.create_standalone_context(backend="egl")
    except Exception as exc:  # pragma: no cover - no EGL for moderngl here
        pytest.skip(f"no moderngl EGL context: {exc}")
    import ctypes

    from OpenGL import EGL

    def current() -> int | None:
        return ctypes.cast(EGL.eglGetCurrentContext(), ctypes.c_void_p).value

    try:
        data = np.arange(64, dtype=np.float32)
        buf = ctx.buffer(data.tobytes())
        before = current()
        assert before
        renderer.render(head.defaults(), _camera(renderer.width, renderer.height, [0, 0, 0.5]))
        assert current() == before
        assert np.array_equal(np.frombuffer(buf.read(), np.float32), data)
    finally:
        ctx.release()


# ---- shots ----------------------------------------------------------------------------------------------
def _rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    r = np.asarray(a)[:3, :3] @ np.asarray(b)[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def test_make_shot_tiny(tmp_path: Path) -> None:
    from primitex.plates import read_image
    from primitex.synth import load_shot, make_shot
    from primitex.synth.render import PlateRenderer

    calls: list[tuple[int, int]] = []
    shot = make_shot(tmp_path / "shot", n_frames=3, resolution=(320, 180), albedo_size=256, seed=5,
                     progress=lambda done, total: calls.append((done, total)))
    root = tmp_path / "shot"
    assert calls == [(1, 3), (2, 3), (3, 3)]
    for name in ("camera.json", "camera_true.json", "truth.json", "key.json", "head.glb", "rig.json", "albedo.exr",
                 "shot.json"):
        assert (root / name).is_file(), name
    assert shot.frames == [1001, 1002, 1003]
    for f in shot.frames:
        plate = read_image(root / "plates" / f"plate.{f}.exr")
        assert plate.shape == (180, 320, 3) and plate.dtype == np.float32
    assert read_image(root / "albedo.exr").shape == (256, 256, 3)

    rig = load_rig(root / "rig.json")
    assert rig.param_names == shot.rig.param_names and len(rig.rigid_index()) == 6
    assert load_gltf(root / "head.glb").target_names == list(EXPRESSIONS[:14])
    truth = json.loads((root / "truth.json").read_text())
    assert truth["params"] == rig.param_names and sorted(truth["frames"]) == ["1001", "1002", "1003"]
    lo, hi = rig.lower, rig.upper
    series = np.array([[truth["frames"][str(f)][n] for n in rig.param_names] for f in shot.frames])
    assert ((series >= lo) & (series <= hi)).all()
    moved = np.ptp(series, axis=0) > 0
    assert moved.sum() == 12 + 6 and set(np.array(rig.param_names)[moved]) == set(shot.moving)
    assert np.abs(np.diff(series[:, :14], axis=0)).max() < 0.25  # realistic speeds
    assert np.abs(series[:, rig.param_names.index("head_ry")]).max() < 6.0
    assert json.loads((root / "key.json").read_text()) == truth["frames"]["1001"]

    true, given = CameraFile.load(root / "camera_true.json"), CameraFile.load(root / "camera.json")
    ct, cg = true.camera(), given.camera()
    assert abs(cg.fx / ct.fx - 1) == pytest.approx(0.03, abs=1e-9)
    assert np.linalg.norm(cg.position - ct.position) == pytest.approx(0.005, abs=1e-9)
    assert _rotation_angle_deg(cg.world_from_camera, ct.world_from_camera) == pytest.approx(0.5, abs=1e-6)
    px, _ = ct.project(rig.deform(shot.truth[1001]))
    assert 0.58 < np.ptp(px[:, 1]) / 180 < 0.76  # the face fills about 60-70% of the frame height
    light_gain = shot.lights[1003].intensity / shot.lights[1001].intensity
    assert abs(light_gain - 1) == pytest.approx(0.2, abs=1e-6)

    again = load_shot(root)
    assert again.frames == shot.frames and again.moving == shot.moving
    assert all(np.allclose(again.truth[f], shot.truth[f]) for f in shot.frames)
    assert again.rig_path == (root / "rig.json").resolve()

    # the plate is the rig at the truth through the true camera, plus sensor noise of the requested sigma
    from primitex.synth.shot import load_albedo

    r = PlateRenderer(again.rig, load_albedo(again), (320, 180))
    try:
        clean = r.render(again.truth[1002], ct, light=again.lights[1002])
    finally:
        r.close()
    diff = read_image(again.plates[1002]) - clean
    assert np.std(diff) == pytest.approx(0.01, rel=0.05) and abs(diff.mean()) < 1e-3


def test_make_shot_ict(tmp_path: Path, ict_path: Path) -> None:
    from primitex.synth import make_shot

    shot = make_shot(tmp_path, rig=ict_path, n_frames=2, resolution=(160, 90), albedo_size=64, n_moving=5)
    assert shot.rig_path.resolve() == (tmp_path / "rig.json").resolve()
    doc = json.loads((tmp_path / "rig.json").read_text())
    assert Path(tmp_path / doc["mesh"]).resolve() == ict_path.resolve()
    assert len(shot.rig.target_names) == 53 and len(shot.rig.rigid_index()) == 6
    assert not (tmp_path / "head.glb").exists()
    series = np.array([shot.truth[f] for f in shot.frames])
    assert (np.ptp(series, axis=0) > 0).sum() == 5 + 6


def test_the_key_set_through_the_camera_lines_the_mesh_up_with_the_plate(tmp_path, gl_ctx) -> None:
    """key_camera.json: the true expressions, the head moved so that through the (wrong) camera file it lands
    where the true pose lands through the true camera."""
    from primitex.synth.shot import key_through_camera, load_shot, make_shot

    shot = make_shot(tmp_path / "k", n_frames=2, resolution=(320, 180), albedo_size=128, seed=4)
    rig, f = shot.rig, shot.frames[0]
    key = shot.key_camera
    assert key is not None and shot.key_camera_path is not None and shot.key_camera_path.exists()
    blend = ~rig.is_rigid()
    np.testing.assert_allclose(key[blend], shot.truth[f][blend])
    assert np.abs(key - shot.truth[f])[~blend].max() > 1e-4  # the camera is off: the head had to move
    on_plate, _ = shot.camera_true.camera(f).project(rig.deform(shot.truth[f]))
    before, _ = shot.camera.camera(f).project(rig.deform(shot.truth[f]))
    after, _ = shot.camera.camera(f).project(rig.deform(key))
    assert np.linalg.norm(before - on_plate, axis=1).mean() > 3.0  # the true pose is off the plate
    assert np.linalg.norm(after - on_plate, axis=1).mean() < 0.3 * np.linalg.norm(before - on_plate, axis=1).mean()
    np.testing.assert_allclose(load_shot(shot.root).key_camera, key)
    same = key_through_camera(rig, shot.truth[f], shot.camera_true, shot.camera_true, f)
    np.testing.assert_allclose(same, shot.truth[f], atol=1e-6)  # an exact camera keeps the true pose


def test_natural_shot_turns_the_head_lights_it_from_the_world_and_quantises(tmp_path: Path) -> None:
    """make_shot's natural-shot options: the yaw's speed, world-fixed lights (one moving), 8-bit plates, the jaw."""
    from primitex.plates import read_image
    from primitex.synth.shot import make_shot

    shot = make_shot(tmp_path, n_frames=5, resolution=(160, 90), albedo_size=128, head_speed_deg=3.0,
                     lighting="side-moving", plate_bits=8, jaw_open=0.8, light_drift=0.0, seed=2)
    ry = shot.rig.param_names.index("head_ry")
    yaw = np.array([shot.truth[f][ry] for f in shot.frames])
    speed = np.abs(np.diff(yaw))
    assert speed.max() <= 3.0 + 1e-9 and speed[0] > 2.5  # fastest near the first frame
    lights = [shot.lights[f] for f in shot.frames]
    assert all(lt.direction == lights[0].direction and lt.fill_intensity > 0 for lt in lights)
    turn = np.degrees(np.arccos(np.clip(np.dot(lights[0].fill_direction, lights[-1].fill_direction), -1, 1)))
    assert turn > 50.0  # the second light travels around the face
    plate = np.clip(read_image(shot.plates[shot.frames[1]])[..., :3].astype(np.float64), 0, 1)
    srgb = np.where(plate <= 0.0031308, 12.92 * plate, 1.055 * plate ** (1 / 2.4) - 0.055) * 255
    assert np.abs(srgb - np.round(srgb)).max() < 0.02  # 8-bit sRGB codes
    with pytest.raises(ValueError, match="lighting"):
        make_shot(tmp_path / "bad", n_frames=2, lighting="studio")


def test_bursts_rest_at_the_ends_and_rise_in_between(head: Rig) -> None:
    """_motion's bursts: a control at its lower bound at the first and last frames (where keys sit) that rises
    once in between; a control the draw animated gets the bump instead; the other curves are the same shot's."""
    from primitex.synth.shot import _motion

    blink = head.param_names.index("eyeBlink_L")
    plain = _motion(head, 30, 4, True, np.random.default_rng(5), head_speed_deg=1.0)[1]
    names, theta = _motion(head, 30, 4, True, np.random.default_rng(5), head_speed_deg=1.0, seed=5, bursts=[blink])
    lo = head.params[blink].min
    assert "eyeBlink_L" in names
    assert theta[0, blink] == lo and theta[-1, blink] == lo and theta[:4, blink].max() == lo
    assert 0.3 * head.params[blink].span <= theta[:, blink].max() - lo <= 0.7 * head.params[blink].span
    others = [j for j in range(head.n_params) if j != blink]
    np.testing.assert_array_equal(theta[:, others], plain[:, others])
