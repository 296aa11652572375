"""The solver: metric, analytic Jacobian, bounds, pyramid convergence, multi-key tracking, bad input."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from primitex.plates import PlateSequence
from primitex.solve.level import LevelData, LevelSolver, SolveSettings
from primitex.solve.level_data import texel_jacobian
from primitex.solve.metric import NormalEquations, Reference, accumulate, compress
from primitex.solve.track import ShotTracker, TrackError

LEVELS = (128, 256)


@pytest.fixture(scope="module")
def shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("shot"), n_frames=6, resolution=(480, 270), albedo_size=512,
                     noise_sigma=0.005, light_drift=0.1, seed=3)


def settings(**kw) -> SolveSettings:
    return replace(SolveSettings(levels=LEVELS, max_texels=20000, ftol=1e-4, xtol=1e-4, max_nfev=30), **kw)


def tracker(shot, true_camera=True, **kw) -> ShotTracker:
    cams = shot.camera_true if true_camera else shot.camera
    return ShotTracker(shot.rig, cams, PlateSequence(shot.plate_pattern, shot.frames), settings(**kw))


# ---- metric ---------------------------------------------------------------------------------------------
def test_metric_ignores_gain_and_offset_and_penalises_hidden_texels():
    rng = np.random.default_rng(0)
    a = rng.random((1000, 3))
    valid = np.ones(1000, bool)
    w = np.ones(1000)
    sigma = np.stack([a.std(0), a.std(0)])
    same = accumulate(Reference(a, valid), 1.7 * a + 0.3, valid, w, sigma * [[1], [1.7]], None, 1.0)
    other = accumulate(Reference(a, valid), rng.random((1000, 3)), valid, w, sigma, None, 1.0)
    assert same.cost == pytest.approx(0.0, abs=1e-12) and other.cost > 1.0
    exact = accumulate(Reference(a, valid), a, valid, w, sigma, None, 1.0)
    assert exact.cost == pytest.approx(0.0, abs=1e-12)
    # hiding 10% of the texels costs hidden_cost^2 each instead of vanishing from the sum
    hidden = valid.copy()
    hidden[:100] = False
    hid = accumulate(Reference(a, valid), a, hidden, w, sigma, None, 1.0)
    assert hid.cost == pytest.approx(100 / 1000, rel=1e-9)
    assert accumulate(Reference(a, valid), a, hidden, w, sigma, None, 0.0).cost == pytest.approx(0.0, abs=1e-12)
    # zero-weight texels do not count
    w0 = w.copy()
    w0[:500] = 0
    assert accumulate(Reference(a, valid), a, hidden, w0, sigma, None, 1.0).cost == 0.0


def test_compressed_problem_keeps_cost_and_gauss_newton_model():
    rng = np.random.default_rng(1)
    j = rng.normal(size=(500, 6))
    r = rng.normal(size=500)
    ne = NormalEquations(j.T @ j, j.T @ r, float(r @ r))
    rt, jt = compress(ne)
    assert rt.shape == (7,) and jt.shape == (7, 6)
    assert rt @ rt == pytest.approx(r @ r)
    np.testing.assert_allclose(jt.T @ jt, j.T @ j, atol=1e-9)
    np.testing.assert_allclose(jt.T @ rt, j.T @ r, atol=1e-9)
    d = rng.normal(size=6)
    assert np.sum((rt + jt @ d) ** 2) == pytest.approx(np.sum((r + j @ d) ** 2))


# ---- Jacobian -------------------------------------------------------------------------------------------
def test_analytic_jacobian_matches_central_differences(shot):
    tr = tracker(shot)
    f = shot.frames[2]
    theta = shot.truth[f]
    tr._show(f, theta)
    data: LevelData = tr._level(256)
    proj = tr.projector
    proj.update(theta)
    samples = proj.sample(data.texels, gradient=True).copy()
    cols = np.arange(shot.rig.n_params)
    jac = texel_jacobian(shot.rig, data, samples, theta, cols)
    valid = samples[:, 3] > 0.5
    span = shot.rig.upper - shot.rig.lower
    for k in cols:
        h = 1e-3 * span[k]
        tp, tm = theta.copy(), theta.copy()
        tp[k] += h
        tm[k] -= h
        proj.update(tp)
        plus = proj.sample(data.texels, gradient=False)[:, :3].copy()
        proj.update(tm)
        minus = proj.sample(data.texels, gradient=False)[:, :3].copy()
        fd = ((plus - minus) / (2 * h))[valid]
        an = jac[valid][:, :, k]
        corr = np.corrcoef(fd.ravel(), an.ravel())[0, 1]
        ratio = float((an * fd).sum() / (fd * fd).sum())
        name = shot.rig.param_names[k]
        assert corr > 0.9, f"{name}: correlation {corr:.3f}"
        assert 0.75 < ratio < 1.25, f"{name}: analytic / finite-difference = {ratio:.3f}"


# ---- one frame: bounds and the pyramid --------------------------------------------------------------------
def _frame_problem(shot, f, **kw):
    tr = tracker(shot, **kw)
    key = shot.frames[0]
    tr._show(key, shot.truth[key])
    refs = tr.references(shot.truth[key])
    tr._show(f, shot.truth[key])
    return tr, refs


def test_pyramid_converges_from_a_deliberately_wrong_start(shot):
    """The paper's Figure 2: every control off by 0.3 from the truth (rigid ones by 1 degree / 3 mm)."""
    f = shot.frames[3]
    tr, refs = _frame_problem(shot, f, levels=(128, 256, 512))
    rig = shot.rig
    truth = shot.truth[f]
    start = truth + np.where(rig.is_rigid(), 0.0, 0.3)
    for kind, j in rig.rigid_index().items():
        start[j] += 1.0 if kind.startswith("rotate") else 0.003
    start = np.clip(start, rig.lower, rig.upper)
    out = tr.solve_frame(f, start, refs, None, None)
    blend = ~rig.is_rigid()
    err = np.abs(out.theta - truth)
    assert np.sqrt(np.mean((start - truth)[blend] ** 2)) > 0.2
    # from 0.3 off to a few hundredths (a 190-pixel-high face: the weakest controls, e.g. noseSneer, lag)
    assert np.sqrt(np.mean(err[blend] ** 2)) < 0.06, dict(zip(rig.param_names, err.round(3), strict=True))
    assert np.median(err[blend]) < 0.02
    for kind, j in rig.rigid_index().items():
        assert err[j] < (0.25 if kind.startswith("rotate") else 0.0006), (kind, err[j])
    assert all(out.stats["cost"][str(s)] <= out.stats["initial_cost"][str(s)] for s in (128, 256, 512))


@pytest.mark.parametrize("bounds", ["projected", "active-set", "clamp", "trf"])
def test_solutions_respect_control_ranges(shot, bounds):
    f = shot.frames[1]
    tr, refs = _frame_problem(shot, f, bounds=bounds)
    rig = shot.rig
    # push every blendshape control hard against its lower bound; the truth has many near 0
    start = np.where(rig.is_rigid(), shot.truth[f], 0.0)
    data = tr._level(256)
    solver = LevelSolver(rig, tr.projector, data, [refs[256]], tr.settings)
    res = solver.solve(start, tr.free)
    assert np.all(res.theta >= rig.lower - 1e-12) and np.all(res.theta <= rig.upper + 1e-12)
    assert res.cost <= res.initial_cost


@pytest.mark.parametrize("field", ["bounds", "jacobian", "solver", "plate_filter"])
def test_settings_name_a_bad_choice(field):
    with pytest.raises(ValueError, match=f"{field} must be one of .*got 'bogus'"):
        SolveSettings(**{field: "bogus"})


def test_projected_bounds_hold_controls_at_zero_in_one_lm_run(shot):
    """Controls the truth has at 0, started at 0 with the data pushing them below: held at the bound in-step,
    at a cost no worse than the active-set rounds' and in fewer evaluations."""
    f = shot.frames[2]
    rig = shot.rig
    results = {}
    for bounds in ("projected", "active-set"):
        # the bounds alone: no pull to rest (it would hold the controls this test starts at 0), and every texel at
        # full weight (the frame whose data pushes controls below their bounds)
        tr, refs = _frame_problem(shot, f, bounds=bounds, max_nfev=8, rest_weight=0.0, pair_weight=0.0,
                                  grazing_cos=0.0)
        start = np.where(rig.is_rigid(), shot.truth[f], 0.0)
        solver = LevelSolver(rig, tr.projector, tr._level(256), [refs[256]], tr.settings)
        results[bounds] = solver.solve(start, tr.free)
    proj, act = results["projected"], results["active-set"]
    assert np.all(proj.theta >= rig.lower) and np.all(proj.theta <= rig.upper)
    assert proj.active, "some controls should end held at their lower bound"
    assert all(proj.theta[k] == rig.lower[k] for k in proj.active)
    assert proj.cost <= act.cost * 1.02 and proj.nfev <= act.nfev
    blend = ~rig.is_rigid()

    def rmse(res):
        return np.sqrt(np.mean((res.theta - shot.truth[f])[blend] ** 2))

    # one frame's RMSEs differ by a few thousandths (0.0265 against 0.0226 with the shading normals): the cost is
    # the solve's own measure, the RMSE only has to stay comparable
    assert rmse(proj) < 0.1 and rmse(proj) <= 1.25 * rmse(act)


def test_lazy_evaluation_equals_eager_and_refuses_stale_samples(shot):
    f = shot.frames[2]
    tr, refs = _frame_problem(shot, f)
    solver = LevelSolver(shot.rig, tr.projector, tr._level(256), [refs[256]], tr.settings, prior=shot.truth[f])
    theta = shot.truth[f] + np.where(shot.rig.is_rigid(), 0.0, 0.05)
    eager = solver.normal_equations(theta, tr.free)
    lazy = solver.evaluate(theta, tr.free)
    assert lazy.cost == pytest.approx(eager.cost, rel=1e-12) and not lazy.ne.jtj.any()
    done = lazy.complete()
    np.testing.assert_allclose(done.jtj, eager.jtj, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(done.jtr, eager.jtr, rtol=1e-6, atol=1e-12)
    stale = solver.evaluate(theta, tr.free)
    solver.evaluate(shot.truth[f], tr.free)  # overwrites the texel set's samples
    with pytest.raises(RuntimeError, match="overwrote"):
        stale.complete()


def test_locked_controls_stay_at_their_key(shot):
    tr = tracker(shot, locked=None) if False else ShotTracker(
        shot.rig, shot.camera_true, PlateSequence(shot.plate_pattern, shot.frames), settings(),
        locked=("jawOpen", "head_rx"))
    frames = shot.frames[:3]
    res = tr.track(frames, {frames[0]: shot.truth[frames[0]]})
    j, r = shot.rig.param_names.index("jawOpen"), shot.rig.param_names.index("head_rx")
    for f in frames:
        assert res.frames[f][j] == shot.truth[frames[0]][j] and res.frames[f][r] == shot.truth[frames[0]][r]


# ---- shots ----------------------------------------------------------------------------------------------
def test_forward_tracking_is_accurate_with_the_true_camera(shot):
    from primitex.solve.evaluate import accuracy

    tr = tracker(shot, min_texel_px=0.0)  # both levels, as `--levels` names them (the rule would leave 256 out)
    res = tr.track(shot.frames, {shot.frames[0]: shot.truth[shot.frames[0]]})
    acc = accuracy(shot.rig, res.frames, shot.truth, shot.camera_true, skip={shot.frames[0]})
    assert acc["control_rmse"] < 0.05 and acc["vertex_error_px_mean"] < 0.5, acc
    for f in shot.frames[1:]:
        st = res.stats[f]
        assert set(st["cost"]) == {"128", "256"} and st["time_s"] > 0 and not st["warnings"]
        assert all(0.5 < v <= 1 for v in st["valid_fraction"].values())
    doc = res.to_json()
    assert doc["params"] == shot.rig.param_names and len(doc["frames"]) == len(shot.frames)


@pytest.mark.parametrize("blend_by", ["place", "cost"])
def test_two_keys_solve_both_ways_and_blend(shot, blend_by):
    """Between two keys each frame is solved from both and the two answers mixed: by the frame's place between
    the keys, or by the mix (the place or a fixed one) whose texture matches both keys' best."""
    from primitex.solve.evaluate import accuracy
    from primitex.solve.track import BLEND_MIXES

    frames = shot.frames
    keys = {frames[0]: shot.truth[frames[0]], frames[-1]: shot.truth[frames[-1]]}
    tr = tracker(shot, blend_by=blend_by)
    res = tr.track(frames, keys)
    assert res.stats[frames[0]] == {"key": True} and res.stats[frames[-1]] == {"key": True}
    np.testing.assert_array_equal(res.frames[frames[-1]], shot.truth[frames[-1]])
    mid = frames[1:-1]
    alphas = [res.stats[f]["blend"] for f in mid]
    places = [(f - frames[0]) / (frames[-1] - frames[0]) for f in mid]
    if blend_by == "place":
        np.testing.assert_allclose(alphas, places)
    for f, alpha, place in zip(mid, alphas, places, strict=True):
        if blend_by == "cost" and "blend_costs" in res.stats[f]:  # the two runs disagree there
            costs = res.stats[f]["blend_costs"]
            assert set(costs) == {f"{t:g}" for t in {round(place, 6), *BLEND_MIXES}}
            assert costs[f"{alpha:g}"] == min(costs.values())
        else:
            assert alpha == pytest.approx(place)
    for f in mid:
        assert res.stats[f]["backward"]["from_key"] == frames[-1] and res.stats[f]["from_key"] == frames[0]
    acc = accuracy(shot.rig, res.frames, shot.truth, shot.camera_true, skip=set(keys))
    assert acc["control_rmse"] < 0.05, acc


@pytest.mark.parametrize("rest_mix", [0.0, 0.5])
def test_controls_both_keys_rest_lean_to_the_lower_run(shot, rest_mix):
    """A control both keys leave at its lower bound takes, between them, the lower of the forward and backward
    runs' values plus rest_mix of the way to their mix by place (its error is one-sided at the bound); every
    other control is mixed by place."""
    frames = shot.frames
    a, b, mid = frames[0], frames[-1], frames[1:-1]
    rig = shot.rig
    moving = np.ptp(np.stack([shot.truth[f] for f in frames]), axis=0) * ~rig.is_rigid()
    c = int(np.argmax(moving))  # the expression control that moves most: keyed at rest, the runs disagree on it
    ka, kb = shot.truth[a].copy(), shot.truth[b].copy()
    ka[c] = kb[c] = rig.lower[c]
    tr = tracker(shot, rest_mix=rest_mix)
    try:
        rest = tr.rested_by(ka, kb)
        assert rest[c] and not rest[rig.is_rigid()].any()
        np.testing.assert_array_equal(rest, (np.maximum(ka, kb) - rig.lower <= 1e-6) & ~rig.is_rigid())
        res = tr.track(frames, {a: ka, b: kb})
        tr.prepare_keys({a: ka, b: kb})
        fwd = {f: o.theta for f, o in tr.iter_run(a, ka, mid, other_key=(b, kb))}
        bwd = {f: o.theta for f, o in tr.iter_run(b, kb, mid[::-1], other_key=(a, ka))}
    finally:
        tr.release()
    assert any(abs(fwd[f][c] - bwd[f][c]) > 1e-4 for f in mid)
    for f in mid:
        place = (f - a) / (b - a)
        mix = (1 - place) * fwd[f] + place * bwd[f]
        lower = np.minimum(fwd[f], bwd[f])
        np.testing.assert_allclose(res.frames[f][rest], (lower + rest_mix * (mix - lower))[rest], atol=1e-9)
        np.testing.assert_allclose(res.frames[f][~rest], mix[~rest], atol=1e-9)


@pytest.mark.parametrize("astray", ["forward", "backward"])
def test_blend_by_cost_leaves_out_the_run_that_went_astray(shot, astray):
    """blend_by "cost": where one run's answer has a control the plate does not show (the jaw opened 0.35 too
    far), the mix that matches both keys' textures best is the other run's."""
    frames = shot.frames
    a, b = frames[0], frames[-1]
    jaw = shot.rig.param_names.index("jawOpen")
    good = {f: shot.truth[f].copy() for f in frames[1:-1]}
    bad = {f: t.copy() for f, t in good.items()}
    for t in bad.values():
        t[jaw] = min(t[jaw] + 0.35, shot.rig.upper[jaw])
    fwd, bwd = (bad, good) if astray == "forward" else (good, bad)
    tr = tracker(shot)
    try:
        chosen = tr.blend_by_cost(frames[1:-1], (a, shot.truth[a]), (b, shot.truth[b]), fwd, bwd)
    finally:
        tr.release()
    for f, (t, costs) in chosen.items():
        assert (t == 1.0) if astray == "forward" else (t == 0.0), (f, t, costs)


def test_frames_before_the_first_key_are_tracked_backward_and_solved_frames_kept(shot):
    frames = shot.frames[:4]
    kept = {frames[1]: shot.truth[frames[1]] + 0.01}
    res = tracker(shot).track(frames, {frames[2]: shot.truth[frames[2]]}, already=kept)
    assert res.stats[frames[1]] == {"kept": True}
    np.testing.assert_array_equal(res.frames[frames[1]], kept[frames[1]])
    assert res.stats[frames[0]]["from_key"] == frames[2] and res.stats[frames[3]]["from_key"] == frames[2]


def test_bad_tracking_input_is_named(shot):
    tr = tracker(shot)
    with pytest.raises(TrackError, match="no key"):
        tr.track(shot.frames, {})
    with pytest.raises(TrackError, match="outside the frame range"):
        tr.track(shot.frames[:3], {2000: shot.truth[shot.frames[0]]})
    with pytest.raises(TrackError, match="unknown control"):
        ShotTracker(shot.rig, shot.camera_true, PlateSequence(shot.plate_pattern, shot.frames), settings(),
                    locked=("noSuchControl",))
    from primitex.rig.model import RigError

    with pytest.raises(RigError, match="unknown control"):
        shot.rig.params_from_dict({"jawOpen": 0.1, "jawOpenn": 0.2})


def test_a_frame_with_almost_no_valid_texels_is_a_warning_not_a_crash(shot):
    """Mask away everything but a sliver: the level is skipped with a warning and the previous controls kept."""
    frames = shot.frames[:3]

    def sliver(size: int) -> np.ndarray:
        w = np.zeros((size, size), np.float32)
        w[:2, :2] = 1.0  # a corner no triangle covers
        w[size // 2, size // 2] = 1.0
        return w

    tr = ShotTracker(shot.rig, shot.camera_true, PlateSequence(shot.plate_pattern, frames), settings(), mask=sliver)
    res = tr.track(frames, {frames[0]: shot.truth[frames[0]]})
    for f in frames[1:]:
        assert res.stats[f]["warnings"], res.stats[f]
        np.testing.assert_array_equal(res.frames[f], shot.truth[frames[0]])


def test_log_highpass_removes_smooth_shading_and_keeps_detail():
    from scipy.ndimage import gaussian_filter

    from primitex.solve.prefilter import log_highpass

    rng = np.random.default_rng(2)
    albedo = (0.2 + 0.6 * rng.random((180, 320, 3))).astype(np.float32)
    yy, xx = np.mgrid[0:180, 0:320]
    shading = (0.5 + 0.4 * np.sin(xx / 320 * np.pi) * np.cos(yy / 180 * 1.5))[:, :, None].astype(np.float32)
    mask = np.zeros((180, 320), bool)
    mask[20:160, 40:280] = True
    a = log_highpass(albedo, 8.0, mask)
    b = log_highpass(albedo * shading * 1.3, 8.0, mask)
    inner = np.zeros_like(mask)
    inner[40:140, 60:260] = True
    assert np.abs(a - b)[inner].mean() < 0.02 * np.abs(a[inner]).mean() + 1e-3
    assert np.all(a[~mask] == 0)
    # detail survives: correlation with the log albedo's own fine structure
    fine = np.log(albedo) - gaussian_filter(np.log(albedo), (8, 8, 0))
    assert np.corrcoef(a[inner].ravel(), fine[inner].ravel())[0, 1] > 0.95


def test_a_resumed_run_solves_against_the_last_kept_frame(shot, monkeypatch):
    frames = shot.frames[:4]
    kept = {f: shot.truth[f] for f in frames[1:3]}
    tr = tracker(shot)
    shown = []
    original = tr._show

    def spy(frame, theta):
        shown.append(frame)
        return original(frame, theta)

    monkeypatch.setattr(tr, "_show", spy)
    res = tr.track(frames, {frames[0]: shot.truth[frames[0]]}, already=kept)
    assert res.stats[frames[3]]["from_key"] == frames[0]
    # the key (anchor), then the last kept frame as the reference, then the frame itself
    assert shown == [frames[0], frames[2], frames[3]]


def test_relevance_regions_keep_only_texels_a_free_control_moves(shot):
    rig = shot.rig
    rigid = tuple(p.name for p in rig.params if p.rigid is not None)
    frames = shot.frames[:3]
    plain = ShotTracker(rig, shot.camera_true, PlateSequence(shot.plate_pattern, frames),
                        settings(max_texels=10**6), locked=rigid)
    relevant = ShotTracker(rig, shot.camera_true, PlateSequence(shot.plate_pattern, frames),
                           settings(relevance=True, max_texels=10**6), locked=rigid)
    for tr in (plain, relevant):
        tr._show(frames[0], shot.truth[frames[0]])
    a, b = plain._level(256), relevant._level(256)
    assert b.n < a.n  # the forehead's and temples' texels move with no expression of this head
    assert b.relevant is not None and b.relevant.any(axis=1).all()
    # a control's Jacobian vanishes where it does not move the surface
    theta = shot.truth[frames[0]]
    relevant.projector.update(theta)
    samples = relevant.projector.sample(b.texels, gradient=True).copy()
    jac = texel_jacobian(rig, b, samples, theta, relevant.free)
    jaw = list(relevant.free).index(rig.param_names.index("jawOpen"))
    assert not b.relevant[:, rig.param_names.index("jawOpen")].all()
    assert np.all(jac[~b.relevant[:, rig.param_names.index("jawOpen")], :, jaw] == 0)
    # this shot's head moves, so with the rigid controls locked neither solve is exact: the regions must
    # not make it worse
    blend = ~rig.is_rigid()

    def error(tr: ShotTracker) -> float:
        res = tr.track(frames, {frames[0]: shot.truth[frames[0]]})
        return float(np.sqrt(np.mean([(res.frames[f] - shot.truth[f])[blend] ** 2 for f in frames[1:]])))

    assert error(relevant) <= error(plain) + 0.02


def test_each_frame_starts_at_the_constant_velocity_prediction(shot, monkeypatch):
    frames = shot.frames[:4]
    tr = ShotTracker(shot.rig, shot.camera_true, PlateSequence(shot.plate_pattern, frames), settings(),
                     locked=("jawOpen",))
    starts, solved = [], []
    original = tr.solve_frame

    def spy(frame, init, *args, **kwargs):
        starts.append(init.copy())
        out = original(frame, init, *args, **kwargs)
        solved.append(out.theta.copy())
        return out

    monkeypatch.setattr(tr, "solve_frame", spy)
    tr.track(frames, {frames[0]: shot.truth[frames[0]]})
    key = shot.truth[frames[0]]
    np.testing.assert_array_equal(starts[0], key)
    np.testing.assert_allclose(starts[1], np.clip(2 * solved[0] - key, shot.rig.lower, shot.rig.upper)
                                  * (np.arange(shot.rig.n_params) != 0) + key * (np.arange(shot.rig.n_params) == 0),
                               atol=1e-12)
    np.testing.assert_allclose(starts[2], np.clip(2 * solved[1] - solved[0], shot.rig.lower, shot.rig.upper)
                               * (np.arange(shot.rig.n_params) != 0) + key * (np.arange(shot.rig.n_params) == 0),
                               atol=1e-12)


@pytest.mark.parametrize(("plate_filter", "tol"), [("log-highpass", (0.005, 0.02, 0.06)),
                                                   ("log-shading", (0.01, 0.03, 0.09))])
def test_finite_difference_jacobian_reaches_the_analytic_solution(shot, plate_filter, tol):
    """The reference path: same frame, same start, both Jacobians; the solutions agree closely."""
    f = shot.frames[2]
    out = {}
    for kind in ("analytic", "fd"):
        tr, refs = _frame_problem(shot, f, levels=(128,), jacobian=kind, plate_filter=plate_filter, weak_weight=0.0)
        out[kind] = tr.solve_frame(f, shot.truth[shot.frames[0]], refs, None, None)
    blend = ~shot.rig.is_rigid()
    gap = np.abs(out["fd"].theta - out["analytic"].theta)[blend]
    # at 128^2 a weakly seen control (an eyelid) may settle a few hundredths apart; the rest agree closely. In the
    # log domain ("log-shading") the dark texels' noise is larger against float32 differences (measured: median
    # 0.0072, max 0.072 at this level)
    assert np.median(gap) < tol[0] and np.sqrt(np.mean(gap**2)) < tol[1] and gap.max() < tol[2]
    assert out["fd"].stats["cost"]["128"] <= 1.05 * out["analytic"].stats["cost"]["128"] + 1e-9


def test_robust_weights_are_cauchy_in_the_residual():
    from primitex.solve.level import robust_weights

    rng = np.random.default_rng(2)
    a = rng.random((400, 3))
    b = a.copy()
    b[:50] += np.where(np.arange(50) % 2 == 0, 1.0, -1.0)[:, None] * (1.0 + rng.random((50, 3)))  # nothing explains
    valid = np.ones(400, bool)
    w = np.ones(400)
    sig = np.stack([a.std(0), a.std(0)])
    rw = robust_weights([Reference(a, valid)], b, valid, w, [sig], 0.5)
    assert rw.shape == (400,) and np.all((rw > 0) & (rw <= 1))
    assert rw[:50].max() < 0.2 and rw[50:].min() > 0.8
    hidden = valid.copy()
    hidden[:10] = False  # texels the candidate does not see keep weight 1 (the hidden-cost term handles them)
    assert np.all(robust_weights([Reference(a, valid)], b, hidden, w, [sig], 0.5)[:10] == 1.0)


def test_robust_weights_keep_an_occluder_from_dragging_the_solve(shot):
    """A patch of the plate that no motion explains (an occluder over part of the face): with robust weights
    the frame's solve stays closer to the truth than without. With robust_from above every level they are off."""
    f0, f = shot.frames[1], shot.frames[2]
    errors = {}
    for c, start_size in ((0.0, 0), (0.5, 0), (0.5, 2 * max(LEVELS))):
        tr = tracker(shot, robust_c=c, robust_from=start_size)
        tr._show(f0, shot.truth[f0])
        refs = tr.references(shot.truth[f0])
        plate = tr.filtered_plate(f, shot.truth[f0]).copy()
        ys, xs = np.nonzero(np.abs(plate).sum(axis=2) > 0)
        y0, x0 = int(np.quantile(ys, 0.55)), int(np.quantile(xs, 0.5))
        patch = plate[y0:y0 + 25, x0:x0 + 30]
        patch[:] = np.random.default_rng(5).normal(0.0, 3.0 * plate[ys, xs].std(), patch.shape)
        tr.projector.set_plate(plate, shot.camera_true.camera(f))
        start = shot.truth[f0] + 0.5 * (shot.truth[f0] - shot.truth[shot.frames[0]])
        out = tr.solve_frame(f, np.clip(start, shot.rig.lower, shot.rig.upper), refs, None, shot.truth[f0])
        blend = ~shot.rig.is_rigid()
        errors[c, start_size] = float(np.sqrt(np.mean((out.theta - shot.truth[f])[blend] ** 2)))
    assert errors[0.5, 0] < errors[0.0, 0], errors
    assert errors[0.5, 2 * max(LEVELS)] == errors[0.0, 0], errors


def test_shading_basis_removes_smooth_shading_and_its_jacobian_sums_are_exact():
    """The "log-shading" metric: a difference spanned by the shading basis costs nothing, and J^T J, J^T r
    match the explicitly projected Jacobian (two references, texel weights, hidden texels)."""
    from primitex.solve.metric import (
        accumulate_factored,
        orthonormal_basis,
        residual_sums,
        shading_basis,
        texture_sigmas,
    )

    rng = np.random.default_rng(4)
    n, p = 800, 5
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    raw = shading_basis(normals)
    basis = orthonormal_basis(raw)  # the metric takes orthonormal bases
    a = rng.normal(size=(n, 3))
    shading = raw @ rng.normal(size=(9, 3))  # any smooth (band <= 2) log-shading change, per channel
    valid = np.ones(n, bool)
    w = rng.uniform(0.5, 1.0, n)
    refs = [Reference(a, valid), Reference(a + 0.01 * rng.normal(size=(n, 3)), rng.random(n) > 0.1, 0.7)]
    sig = [texture_sigmas(r.rgb, a + shading, r.valid & valid, w, basis) for r in refs]
    ne, _ = residual_sums(refs[:1], a + shading, valid, w, [np.ones((2, 3))], 1.0, p, basis)
    assert ne.cost == pytest.approx(0.0, abs=1e-18)
    plain, _ = residual_sums(refs[:1], a + shading, valid, w, [np.ones((2, 3))], 1.0, p)
    assert plain.cost > 0.1  # centring alone does not remove it
    b = a + shading + 0.05 * rng.normal(size=(n, 3))
    bvalid = rng.random(n) > 0.05
    grad = rng.normal(size=(n, 3, 3)).astype(np.float32)
    dx = rng.normal(size=(n, 3, p)).astype(np.float32)
    got = accumulate_factored(refs, b, bvalid, w, sig, grad, dx, 1.0, basis)
    jac = np.einsum("ncd,ndp->ncp", grad.astype(np.float64), dx.astype(np.float64))
    jtj, jtr, cost = np.zeros((p, p)), np.zeros(p), 0.0
    for ref, sg in zip(refs, sig, strict=True):  # brute force: project with a dense weighted least squares
        seen = ref.valid & (w > 0)
        both = seen & bvalid
        s2 = ref.weight / (3.0 * seen.sum())
        wv = np.where(both, w, 0.0)
        proj = basis @ np.linalg.pinv(wv[:, None] * basis) * wv[None, :]  # weighted projector (N, N)
        for c in range(3):
            d = ref.rgb[:, c] / sg[0, c] - b[:, c] / sg[1, c]
            r = np.sqrt(s2) * wv * (d - proj @ d)
            jc = -np.sqrt(s2) * wv[:, None] * (jac[:, c, :] - proj @ jac[:, c, :]) / sg[1, c]
            jtj += jc.T @ jc
            jtr += jc.T @ r
            cost += r @ r
        cost += 3.0 * s2 * np.sum(w[seen & ~bvalid] ** 2)
    assert got.cost == pytest.approx(cost, rel=1e-9)
    np.testing.assert_allclose(got.jtr, jtr, rtol=2e-4, atol=1e-6 * np.abs(jtr).max())
    np.testing.assert_allclose(got.jtj, jtj, rtol=2e-4, atol=1e-5 * np.abs(jtj).max())


@pytest.mark.parametrize("weak_weight", [1.0, 0.0])
def test_a_direction_the_plate_cannot_see_is_held_at_the_key(shot, weak_weight):
    """A control that duplicates jawOpen: their difference moves nothing. Started away from the key along
    that difference (as a motion prediction may), the weak-direction prior takes it back to the key's;
    without it, it stays where it started. The sum, which the plate sees, is solved either way."""
    rig0 = shot.rig
    jaw = rig0.param_names.index("jawOpen")
    ghost = replace(rig0.params[jaw], name="jawGhost")
    rig = rig0.with_params([*rig0.params, ghost])
    f, key = shot.frames[2], shot.frames[0]
    tr = ShotTracker(rig, shot.camera_true, PlateSequence(shot.plate_pattern, shot.frames),
                     settings(weak_weight=weak_weight, rest_weight=0.0, pair_weight=0.0))
    key_theta = np.append(shot.truth[key], 0.0)
    tr._show(key, key_theta)
    refs = tr.references(key_theta)
    tr._show(f, key_theta)
    start = np.append(shot.truth[f], 0.0)
    moved = min(0.15, float(start[jaw]))  # along the invisible difference: jawOpen + jawGhost stays the truth's
    assert moved > 0.08, "the test needs a frame whose jaw is open"
    start[jaw] -= moved
    start[-1] += moved
    # no temporal prior: it too pulls every direction (weakly) towards the frame before
    out = tr.solve_frame(f, start, refs, None, None, hold=key_theta)
    diff = out.theta[jaw] - out.theta[-1]
    key_diff = key_theta[jaw] - key_theta[-1]
    total = out.theta[jaw] + out.theta[-1]
    assert total == pytest.approx(shot.truth[f][jaw], abs=0.05)
    if weak_weight > 0:
        assert abs(diff - key_diff) < 0.03, (diff, key_diff)
        assert any(n >= 1 for n in out.stats.get("weak_directions", {}).values())
    else:
        assert abs(diff - (start[jaw] - start[-1])) < 0.03, (diff, start[jaw] - start[-1])


@pytest.mark.parametrize("weak_target", ["key", "previous"])
def test_weak_directions_are_held_at_the_key_or_at_the_frame_before(shot, weak_target):
    """weak_target: the direction the plate cannot see (jawOpen - jawGhost) is held at the run's key's value
    ("key") or at the frame before's ("previous"), here a known frame that has it elsewhere."""
    rig0 = shot.rig
    jaw = rig0.param_names.index("jawOpen")
    rig = rig0.with_params([*rig0.params, replace(rig0.params[jaw], name="jawGhost")])
    key, f1, f2 = shot.frames[0], shot.frames[1], shot.frames[2]
    # the key's light off: its column changes the data term's LM path, and so how far the pull has moved the
    # direction no data sees within the frame's budget (0.021 from the key's value without it, 0.028 with it)
    tr = ShotTracker(rig, shot.camera_true, PlateSequence(shot.plate_pattern, shot.frames),
                     settings(weak_target=weak_target, weak_weight=0.1, smooth_weight=0.0,
                              temporal_weight=0.0, rest_weight=0.0, shading_light="off"))
    key_theta = np.append(shot.truth[key], 0.0)
    before = np.append(shot.truth[f1], 0.0)
    moved = min(0.15, float(before[jaw]))
    assert moved > 0.08, "the test needs a frame whose jaw is open"
    before[jaw] -= moved  # the frame before: the same mesh, the invisible difference elsewhere than the key's
    before[-1] += moved
    try:
        out = tr.run(key, key_theta, [f2], known={f1: before}, sequence=[key, f1, f2])[f2].theta
    finally:
        tr.release()
    diff = out[jaw] - out[-1]
    assert out[jaw] + out[-1] == pytest.approx(shot.truth[f2][jaw], abs=0.05)  # the sum is seen: solved
    want = key_theta[jaw] - key_theta[-1] if weak_target == "key" else before[jaw] - before[-1]
    assert abs(diff - want) < 0.03, (diff, want)


@pytest.mark.parametrize("smooth_weight", [0.0, 100.0])
def test_the_smooth_pull_holds_expressions_at_the_frame_before_and_lets_the_head_move(shot, smooth_weight):
    """smooth_weight pulls the expression controls (not the rigid ones) towards the frame before's, in units of
    the level's median information: off, the frame's expressions are solved; very strong, they stay at the frame
    before's while the head's pose is still solved (the rigid controls are not pulled)."""
    f, key = shot.frames[3], shot.frames[0]
    tr = tracker(shot, smooth_weight=smooth_weight, weak_weight=0.0, temporal_weight=0.0)
    tr._show(key, shot.truth[key])
    refs = tr.references(shot.truth[key])
    tr._show(f, shot.truth[key])
    before = shot.truth[key]
    out = tr.solve_frame(f, before.copy(), refs, None, before)
    rigid = shot.rig.is_rigid()
    blend = np.flatnonzero(~rigid)
    moved = np.abs(shot.truth[f][blend] - before[blend])
    assert moved.max() > 0.1, "the test needs expressions that change between the two frames"
    err_truth = np.abs(out.theta[blend] - shot.truth[f][blend])
    err_before = np.abs(out.theta[blend] - before[blend])
    if smooth_weight > 0:
        assert err_before.max() < 0.02, err_before.max()
    else:
        assert np.sqrt(np.mean(err_truth**2)) < 0.5 * np.sqrt(np.mean(moved**2)), (err_truth, moved)
    head = np.flatnonzero(rigid)
    head_moved = np.abs(shot.truth[f][head] - before[head])
    # the pull leaves the rigid controls free: the head goes (most of) the way to the frame's pose either way
    assert np.sum(np.abs(out.theta[head] - shot.truth[f][head])) < 0.5 * np.sum(head_moved)


@pytest.mark.parametrize("smooth_target", ["previous", "predicted"])
def test_the_smooth_pull_targets_the_frame_before_or_the_prediction(shot, smooth_target):
    """smooth_target: a very strong smooth pull holds the expressions at the frame before's controls
    ("previous") or where constant velocity from the two frames before puts them ("predicted")."""
    key, f1, f2, f3 = shot.frames[:4]
    tr = tracker(shot, smooth_weight=100.0, smooth_target=smooth_target, weak_weight=0.0, temporal_weight=0.0)
    older = shot.truth[f2].copy()
    older[~shot.rig.is_rigid()] -= 0.1  # the frame before that: the expressions 0.1 back (only the start uses it)
    known = {f1: np.clip(older, shot.rig.lower, shot.rig.upper), f2: shot.truth[f2]}
    try:
        out = tr.run(key, shot.truth[key], [f3], known=known, sequence=[key, f1, f2, f3])[f3].theta
    finally:
        tr.release()
    blend = np.flatnonzero(~shot.rig.is_rigid())
    predicted = np.clip(2 * shot.truth[f2] - known[f1], shot.rig.lower, shot.rig.upper)
    target = shot.truth[f2] if smooth_target == "previous" else predicted
    other = predicted if smooth_target == "previous" else shot.truth[f2]
    assert np.abs(out - target)[blend].max() < 0.02, np.abs(out - target)[blend].max()
    assert np.abs(out - other)[blend].max() > 0.04


def test_a_runs_first_frame_solves_the_pose_first_and_the_others_do_not(shot):
    """pose_first "first" (the default): the first frame after a key has no motion to predict from, so the
    head's pose is solved alone before the levels, with first_frame_nfev times the evaluations; the frames
    after it start from the prediction and have neither."""
    key = shot.frames[0]
    tr = tracker(shot, pose_first="first", max_nfev=2, ftol=1e-12, xtol=1e-12, first_frame_nfev=3)
    out = dict(tr.iter_run(key, shot.truth[key], shot.frames[1:4]))
    first = out[shot.frames[1]].stats
    assert "pose_first" in first
    assert all("pose_first" not in out[f].stats for f in shot.frames[2:4])
    # LM's evaluations of a level: its budget plus the one it starts with
    assert max(first["iterations"].values()) > 3 and max(first["iterations"].values()) <= 7, first["iterations"]
    assert all(max(out[f].stats["iterations"].values()) <= 3 for f in shot.frames[2:4])
    with pytest.raises(ValueError, match="pose_first"):
        SolveSettings(pose_first="always")


def test_the_solve_runs_on_one_blas_thread_and_gives_the_callers_back(shot, monkeypatch):
    """OpenBLAS's threads spin on the solve's skinny products when other jobs load the machine (41 s a frame
    against 2.2 s): a run limits BLAS to one thread, and the caller's setting is back once it ends."""
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads() -> set[int]:
        return {int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"}

    seen: list[set[int]] = []
    tr = tracker(shot)
    real = tr.solve_frame

    def spy(*args, **kwargs):
        seen.append(blas_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(tr, "solve_frame", spy)
    with threadpool_limits(limits=2, user_api="blas"):
        tr.run(shot.frames[0], shot.truth[shot.frames[0]], shot.frames[1:3])
        assert blas_threads() == {2}
    assert seen == [{1}, {1}]


def test_with_anchor_keys_both_a_segment_matches_both_of_its_keys(shot, monkeypatch):
    """anchor_keys "both": every frame between two keys is compared with the far key's texture too (each run
    one more reference per level, at the far key's own plate and controls); a one-key run has none."""
    from primitex.solve.level import LevelSolver as Solver

    frames = shot.frames
    keys = {frames[0]: shot.truth[frames[0]], frames[-1]: shot.truth[frames[-1]]}
    counts: list[int] = []
    real_init = Solver.__init__

    def spy(self, rig, projector, data, references, *args, **kwargs):
        counts.append(len(references))
        real_init(self, rig, projector, data, references, *args, **kwargs)

    monkeypatch.setattr(Solver, "__init__", spy)
    tr = tracker(shot, anchor_keys="both", pose_first=False)  # the pose-first solve has its own references
    res = tr.track(frames, keys)
    n_levels = len(tr.levels)
    # per run: the first frame's reference is its key, and the far key; then the frame before, the key, the far key
    run = [2] * n_levels + [3] * ((len(frames) - 3) * n_levels)
    assert counts == run + run
    counts.clear()
    one = tracker(shot, anchor_keys="both", pose_first=False).track(frames[:3], {frames[0]: shot.truth[frames[0]]})
    assert counts == [1] * n_levels + [2] * n_levels  # the key, then the frame before and the key
    from primitex.solve.evaluate import accuracy

    acc = accuracy(shot.rig, res.frames, shot.truth, shot.camera_true, skip=set(keys))
    assert acc["control_rmse"] < 0.05, acc
    assert set(one.frames) == set(frames[:3])


def test_the_normals_columns_remove_the_shading_an_expression_makes():
    """shading_normals: a texture difference that is the log-shading change of normals turned by an expression is
    removed by the rest basis plus polynomials of the normals at both frames' controls, and not by the rest basis
    alone: under a smooth light by degree 1 mostly and degree 2 nearly all; with an attached shadow's edge (a
    light from the side: a kink in the log shading) more with each degree. A basis per reference projects each
    reference with its own."""
    from primitex.solve.metric import normal_monomials, orthonormal_basis, residual_sums, shading_basis

    rng = np.random.default_rng(7)
    n = 3000
    rest = rng.normal(size=(n, 3))
    rest /= np.linalg.norm(rest, axis=1, keepdims=True)

    def turned(amount: float) -> np.ndarray:  # an expression: normals turned by a smooth field, more in places
        bend = amount * np.sin(3 * rest[:, [0]]) * np.cross(rest, [0.0, 0.0, 1.0])
        out = rest + bend
        return out / np.linalg.norm(out, axis=1, keepdims=True)

    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    now, before = turned(0.08), turned(-0.05)
    valid, w, sig = np.ones(n, bool), np.ones(n), [np.ones((2, 3))]
    base = orthonormal_basis(shading_basis(rest))

    def left(log_shade, degree: int) -> float:  # the cost left by a degree's basis, against the rest basis's
        albedo = rng.normal(size=(n, 3))
        ref = Reference(albedo + log_shade(before)[:, None], np.ones(n, bool))
        plate = albedo + log_shade(now)[:, None]
        alone, _ = residual_sums([ref], plate, valid, w, sig, 1.0, 3, base)
        basis = orthonormal_basis(np.hstack([base, normal_monomials(now, degree), normal_monomials(before, degree)]))
        both, _ = residual_sums([ref], plate, valid, w, sig, 1.0, 3, [basis])
        return both.cost / alone.cost

    def smooth(m: np.ndarray) -> np.ndarray:  # a Lambert-like light that lights every normal, plus ambient
        return np.log(0.6 + 0.35 * m @ light)

    def terminator(m: np.ndarray) -> np.ndarray:  # Lambert with its attached shadow, plus ambient
        return np.log(0.2 + np.maximum(m @ light, 0.0))

    assert left(smooth, 1) < 0.25 and left(smooth, 2) < 0.05
    kink = [left(terminator, d) for d in (1, 2, 3, 4)]
    assert kink[0] < 0.9 and all(np.diff(kink) < 0) and kink[3] < 0.6 * kink[0], kink
    # one basis per reference: the second reference (the same texture) keeps the rest basis only
    albedo = rng.normal(size=(n, 3))
    ref = Reference(albedo + smooth(before)[:, None], np.ones(n, bool))
    plate = albedo + smooth(now)[:, None]
    with_normals = orthonormal_basis(np.hstack([base, now, before]))
    alone, _ = residual_sums([ref], plate, valid, w, sig, 1.0, 3, base)
    both, _ = residual_sums([ref], plate, valid, w, sig, 1.0, 3, [with_normals])
    two, _ = residual_sums([ref, ref], plate, valid, w, sig * 2, 1.0, 3, [with_normals, base])
    assert two.cost == pytest.approx(both.cost + alone.cost, rel=1e-9)


@pytest.mark.parametrize("degree", [1, 3])
def test_shading_normals_give_each_reference_its_normals_columns(shot, degree):
    """With shading_normals, a level's references carry the texels' rest-frame normals at their controls and the
    level solve projects out the rest basis plus the monomials up to that degree of the normals at its start and
    at the reference; 0 keeps the rest basis alone."""
    f, key = shot.frames[2], shot.frames[0]
    tr = tracker(shot, shading_normals=degree)
    try:
        tr._show(key, shot.truth[key])
        refs = tr.references(shot.truth[key])
        data = tr._level(LEVELS[-1])
        np.testing.assert_allclose(refs[LEVELS[-1]].normals, data.model_normals(shot.truth[key]))
        tr._show(f, shot.truth[key])
        solver = LevelSolver(shot.rig, tr.projector, data, [refs[LEVELS[-1]]], tr.settings)
        bases = solver._shading_bases(shot.truth[f])
        per = {1: 3, 3: 19}[degree]  # the monomials of degree 1 to d in x, y, z
        q = bases[0]
        assert len(bases) == 1 and 9 + per <= q.shape[1] <= 9 + 2 * per and q.shape[0] == data.n
        np.testing.assert_allclose(q.T @ q, np.eye(q.shape[1]), atol=1e-9)
        for normals in (data.model_normals(shot.truth[f]), refs[LEVELS[-1]].normals):  # both frames' normals
            np.testing.assert_allclose(q @ (q.T @ normals), normals, atol=1e-8)
        plain = tracker(shot, shading_normals=0)
        plain._show(key, shot.truth[key])
        plain_refs = plain.references(shot.truth[key])
        assert plain_refs[LEVELS[-1]].normals is None
        plain.release()
    finally:
        tr.release()


def test_coarse_levels_solve_with_fewer_texels():
    """full_texels_from: below it (or below the finest level, if that is coarser) a level's budget shrinks with the
    square root of its size; 0 gives every level max_texels; a per-level max_texels is taken as given."""
    from primitex.solve.jobs import settings_from_dict

    s = SolveSettings()
    assert [s.texel_budget(t) for t in (256, 512, 1024, 2048)] == [12288, 17378, 24576, 24576]
    small = SolveSettings(levels=(128, 256), max_texels=20000)
    assert [small.texel_budget(t) for t in (128, 256)] == [14142, 20000]  # the finest level gets the budget
    assert SolveSettings(full_texels_from=0).texel_budget(256) == 24576
    assert SolveSettings(max_texels=(100, 200, 300, 400)).texel_budget(512) == 200
    with pytest.raises(TrackError, match="full_texels_from"):
        settings_from_dict({"full_texels_from": -1})
    with pytest.raises(ValueError, match="full_texels_from"):
        SolveSettings(full_texels_from=True)


@pytest.mark.parametrize("bad", [5, -1, True])
def test_shading_normals_is_a_degree_up_to_4(bad):
    with pytest.raises(ValueError, match="shading_normals must be 0"):
        SolveSettings(shading_normals=bad)


@pytest.mark.parametrize("kind", ["binary", "graded"])
def test_weighted_inverse_root_whitens_an_orthonormal_basis(kind):
    """weighted_inverse_root: Q M is orthonormal under the weights, both where most weights are 1 (the rows with
    another weight are the only ones it sums) and where none is; a direction no weighted texel sees is dropped."""
    from primitex.solve.metric import orthonormal_basis, project, weighted_inverse_root

    rng = np.random.default_rng(3)
    n = 500
    raw = rng.normal(size=(n, 6))
    raw[:, 5] = np.where(np.arange(n) < 20, rng.normal(size=n), 0.0)  # a column only the first 20 texels have
    q = orthonormal_basis(raw)
    np.testing.assert_allclose(q.T @ q, np.eye(6), atol=1e-10)
    w2 = (rng.random(n) > 0.1).astype(float) if kind == "binary" else rng.uniform(0.2, 1.0, n)
    w2[:20] = 0.0  # nobody sees the texels of the last column
    root = weighted_inverse_root(q, w2)
    psi = q @ root
    assert root.shape == (6, 5)
    np.testing.assert_allclose(psi.T @ (w2[:, None] * psi), np.eye(5), atol=1e-9)
    x = rng.normal(size=(n, 3))
    want = psi @ (psi.T @ (w2[:, None] * x))
    np.testing.assert_allclose(project(q, root, w2, x), want, atol=1e-10)
    assert weighted_inverse_root(q, np.zeros(n)) is None


def test_a_known_gram_leaves_an_evaluation_only_the_rows_it_changes():
    """weighted_gram from a known Gram (a reference's own weights) equals the dense Q^T diag(w2) Q, and the
    inverse root made from it whitens as the one made from scratch does."""
    from primitex.solve.metric import (
        Reference,
        orthonormal_basis,
        reference_weights,
        weighted_gram,
        weighted_inverse_root,
    )

    rng = np.random.default_rng(8)
    n = 600
    q = orthonormal_basis(rng.normal(size=(n, 7)))
    weight = np.where(rng.random(n) > 0.1, rng.uniform(0.3, 1.0, n), 0.0)
    ref = Reference(rng.normal(size=(n, 3)), rng.random(n) > 0.3)
    b2 = reference_weights(ref, weight)
    known = (weighted_gram(q, b2), b2)
    np.testing.assert_allclose(known[0], q.T @ (b2[:, None] * q), atol=1e-12)
    candidate = rng.random(n) > 0.05  # the candidate hides a few texels the reference sees
    w2 = np.where(candidate, b2, 0.0)
    np.testing.assert_allclose(weighted_gram(q, w2, known), q.T @ (w2[:, None] * q), atol=1e-12)
    root = weighted_inverse_root(q, w2, known)
    psi = q @ root
    np.testing.assert_allclose(psi.T @ (w2[:, None] * psi), np.eye(root.shape[1]), atol=1e-9)
    assert root.shape == weighted_inverse_root(q, w2).shape


def _solve_with_a_control_added(shot, rig, start: np.ndarray, keys: np.ndarray, **kw):
    """Frame 3 of `shot` solved from `start` against the first frame's texture (the truth's, the added last
    control at 0) with `rig` (the shot's rig with one control more), the given pull and no other (no weak
    directions, smooth or temporal pull); `keys`: the segment's keys."""
    f, key = shot.frames[2], shot.frames[0]
    alone = {"weak_weight": 0.0, "smooth_weight": 0.0, "temporal_weight": 0.0, "pair_weight": 0.0,
             "rest_weight": 0.0}
    tr = ShotTracker(rig, shot.camera_true, PlateSequence(shot.plate_pattern, shot.frames),
                     settings(**{**alone, **kw}))
    try:
        key_theta = np.append(shot.truth[key], 0.0)
        tr._show(key, key_theta)
        refs = tr.references(key_theta)
        tr._show(f, key_theta)
        return tr.solve_frame(f, start, refs, None, key_theta, keys=keys)
    finally:
        tr.release()


@pytest.mark.parametrize(("pair_weight", "key_drives_both"), [(0.3, False), (0.0, False), (0.3, True)])
def test_an_opposing_pair_does_not_cancel_itself(shot, pair_weight, key_drives_both):
    """pair_weight: a pair whose controls move the mesh in opposite directions (here the jaw as eyeLookOut_R and
    its negative as eyeLookIn_R: their sum moves nothing). Started with both up by 0.15 (the mesh where the truth
    has it), the pull takes the smaller one to its bound and the other to the truth's opening; without it, or
    when the run's key drives both (that performance uses them together), the pair stays where it started.
    Their difference, which the plate sees, is solved either way."""
    rig0 = shot.rig
    jaw = rig0.param_names.index("jawOpen")
    out_p = replace(rig0.params[jaw], name="eyeLookOut_R")
    in_p = replace(rig0.params[jaw], name="eyeLookIn_R", targets={t: -w for t, w in rig0.params[jaw].targets.items()})
    params = list(rig0.params)
    params[jaw] = out_p
    rig = rig0.with_params([*params, in_p])
    f, key = shot.frames[2], shot.frames[0]
    start = np.append(shot.truth[f], 0.15)
    start[jaw] += 0.15
    assert start[jaw] <= rig.params[jaw].max
    run_key = np.append(shot.truth[key], 0.0)
    if key_drives_both:
        run_key[jaw] += 0.1
        run_key[-1] = 0.1
    out = _solve_with_a_control_added(shot, rig, start, run_key[None], pair_weight=pair_weight)
    assert out.theta[jaw] - out.theta[-1] == pytest.approx(shot.truth[f][jaw], abs=0.03)
    if pair_weight > 0 and not key_drives_both:
        assert out.theta[-1] < 0.05 and out.theta[jaw] == pytest.approx(shot.truth[f][jaw], abs=0.05)
    else:
        assert out.theta[-1] > 0.12


def test_pair_weight_must_not_be_negative():
    with pytest.raises(ValueError, match="pair_weight must be 0"):
        SolveSettings(pair_weight=-1.0)


@pytest.mark.parametrize(("start_ghost", "rest_weight", "keyed"),
                         [(0.06, 0.3, False), (0.06, 0.0, False), (0.15, 0.3, False), (0.06, 0.3, True)])
def test_a_control_near_its_rest_is_pulled_to_it(shot, start_ghost, rest_weight, keyed):
    """rest_weight: a control that duplicates jawOpen (their difference moves nothing), started a little above 0
    with jawOpen lowered as much (the mesh where the truth has it), goes back to 0 and jawOpen to the truth's;
    without the pull it stays up, started further up than rest_band, or where a key of the segment drives it,
    it is not pulled down. The sum, which the plate sees, is solved either way."""
    rig0 = shot.rig
    jaw = rig0.param_names.index("jawOpen")
    rig = rig0.with_params([*rig0.params, replace(rig0.params[jaw], name="jawGhost")])
    f, key = shot.frames[2], shot.frames[0]
    start = np.append(shot.truth[f], start_ghost)
    start[jaw] -= start_ghost
    assert start[jaw] >= 0, "the test needs a frame whose jaw is open"
    keys = np.stack([np.append(shot.truth[key], 0.0), np.append(shot.truth[key], 0.2 if keyed else 0.0)])
    out = _solve_with_a_control_added(shot, rig, start, keys, rest_weight=rest_weight)
    assert out.theta[jaw] + out.theta[-1] == pytest.approx(shot.truth[f][jaw], abs=0.03)
    if start_ghost < 0.1 and rest_weight > 0 and not keyed:
        assert out.theta[-1] < 0.02, out.theta[-1]
    else:
        assert out.theta[-1] > 0.04, out.theta[-1]


@pytest.mark.parametrize("name", ["rest_weight", "rest_band"])
def test_rest_settings_must_not_be_negative(name):
    with pytest.raises(ValueError, match=f"{name} must be 0"):
        SolveSettings(**{name: -0.5})


@pytest.mark.parametrize("value", [-0.1, 1.5, float("nan")])
def test_rest_mix_must_be_a_share(value):
    with pytest.raises(ValueError, match="rest_mix must be a number from 0 to 1"):
        SolveSettings(rest_mix=value)


def test_grazing_texels_weigh_less(shot):
    """grazing_cos: a texel whose normal is turned from its ray to the camera by more than acos(grazing_cos) weighs
    its view cosine over grazing_cos, down to 0 at 90 deg; the texels seen nearer face-on keep their weight."""
    f = shot.frames[1]
    tr, refs = _frame_problem(shot, f, grazing_cos=0.3)
    try:
        size = tr.levels[-1]
        solver = tr._level_solver(size, [refs[size]], tr.settings, None, None, None)
        solver.evaluate(shot.truth[shot.frames[0]], tr.free, jacobian=False)
        data, pr = solver.data, solver.projector
        cos = data.view_cosines(pr.vertices, pr.camera.position)
        # the same angle from each texel's flat triangle, through its centroid: the interpolated normals agree
        tri = pr.vertices[shot.rig.faces[data.tri]]
        flat = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ray = pr.camera.position - tri.mean(axis=1)
        flat_cos = np.einsum("nd,nd->n", flat, ray) / (np.linalg.norm(flat, axis=1) * np.linalg.norm(ray, axis=1))
        assert np.corrcoef(cos, np.clip(flat_cos, 0, 1))[0, 1] > 0.95
        assert 0 <= cos.min() and cos.max() <= 1 and (cos < 0.3).sum() > 20 and (cos >= 0.3).sum() > 1000
        np.testing.assert_allclose(solver.weights, data.weights * np.minimum(cos / 0.3, 1.0))
        assert np.all(solver.weights[cos >= 0.3] == data.weights[cos >= 0.3])
    finally:
        tr.release()


@pytest.mark.parametrize("value", [-0.1, 1.0])
def test_grazing_cos_must_be_a_cosine_below_one(value):
    with pytest.raises(ValueError, match="grazing_cos must be a cosine"):
        SolveSettings(grazing_cos=value)


@pytest.mark.parametrize("value", [-1, 1.5, True])
def test_robust_from_must_be_a_texture_size(value):
    with pytest.raises(ValueError, match="robust_from must be 0"):
        SolveSettings(robust_from=value)


@pytest.mark.parametrize("where", ["prediction", "both"])
def test_robust_weights_come_from_the_residual_at_robust_at(shot, where):
    """set_robust_at(t2): a level solved from t1 takes its robust weights from the plate sampled with the mesh at
    t2 (and its sigmas from t1; robust_at "both": the less of those and t1's own), then evaluates at t1 again;
    without it the weights come from t1 itself."""
    from primitex.solve.level import VALID, robust_weights

    f = shot.frames[2]
    tr, refs = _frame_problem(shot, f, robust_c=1.0, robust_from=0, grazing_cos=0.0, robust_at=where)
    try:
        size = tr.levels[-1]
        t1, t2 = shot.truth[shot.frames[0]], shot.truth[f]
        at = tr._level_solver(size, [refs[size]], tr.settings, None, None, None)
        at.set_robust_at(t2)
        first = at.evaluate(t1, tr.free).complete()  # the Jacobian sums from t1's samples, not t2's
        # (copies: a sample is the texel set's buffer, which the next one overwrites)
        s1, s2 = at.sample(t1, gradient=False).copy(), at.sample(t2, gradient=False).copy()
        valid1 = s1[:, 3] > VALID
        from_t2 = robust_weights(at.references, s2[:, :3].astype(np.float64), (s2[:, 3] > VALID) & valid1,
                                 at.data.weights, at.sigma, 1.0)
        if where == "both":
            from_t1 = robust_weights(at.references, s1[:, :3].astype(np.float64), valid1, at.data.weights, at.sigma,
                                     1.0)
            assert np.any(from_t1 < from_t2) and np.any(from_t2 < from_t1)
            from_t2 = np.minimum(from_t2, from_t1)
        np.testing.assert_allclose(at.weights, at.data.weights * from_t2)
        plain = tr._level_solver(size, [refs[size]], tr.settings, None, None, None)
        plain_cost = plain.evaluate(t1, tr.free, jacobian=False).ne.cost
        np.testing.assert_allclose(plain.weights, at.data.weights * robust_weights(
            plain.references, s1[:, :3].astype(np.float64), valid1, at.data.weights, plain.sigma, 1.0))
        assert not np.allclose(at.weights, plain.weights)
        # the cost and the sums are t1's under the weights from t2: the same as a second evaluation at t1
        again = at.evaluate(t1, tr.free).complete()
        assert again.cost == pytest.approx(first.cost) and first.cost != pytest.approx(plain_cost)
        np.testing.assert_allclose(first.jtj, again.jtj, rtol=1e-9)
        np.testing.assert_allclose(first.jtr, again.jtr, rtol=1e-9, atol=1e-12)
    finally:
        tr.release()


def test_robust_at_must_be_a_known_place():
    with pytest.raises(ValueError, match="robust_at must be one of both, prediction, start"):
        SolveSettings(robust_at="key")
