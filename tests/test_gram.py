"""The GPU reduction of the normal equations (gram.comp) and the solver paths built on it.

The algebra (Gram rows -> J^T J, J^T r, cost) is checked against `accumulate` in numpy; the GPU's Gram
matrices against numpy's on a real level; and whole solves of the gpu path against the scipy path.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from primitex.plates import PlateSequence
from primitex.solve.level import LevelSolver, SolveSettings, uses_gpu, uses_own_lm
from primitex.solve.level_data import gram_columns, texel_jacobian
from primitex.solve.metric import Reference, accumulate, from_gram, gram_rows, texture_sigmas
from primitex.solve.track import ShotTracker

SIZE = 128


@pytest.fixture(scope="module")
def shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("gram"), n_frames=4, resolution=(320, 180), albedo_size=256,
                     noise_sigma=0.005, light_drift=0.1, seed=11)


# the metric the GPU's reductions and LM implement: the plate's log high-pass and diagonal priors (the
# "log-shading" basis and the weak-direction prior are numpy's alone: solve/level.py, uses_gpu)
GPU_METRIC = {"plate_filter": "log-highpass", "weak_weight": 0.0, "smooth_weight": 0.0, "pair_weight": 0.0,
              "rest_weight": 0.0, "grazing_cos": 0.0, "robust_c": 0.0}


def _settings(**kw) -> SolveSettings:
    return replace(SolveSettings(levels=(64, SIZE), max_texels=6000, max_nfev=12, ftol=1e-4, xtol=1e-4, **GPU_METRIC),
                   **kw)


def test_gram_algebra_equals_accumulate_with_weights_hidden_texels_and_any_shift():
    rng = np.random.default_rng(4)
    n, p = 700, 5
    a = rng.random((n, 3))
    b = 0.8 * a + 0.1 + 0.05 * rng.normal(size=(n, 3))
    ref = Reference(a, rng.random(n) > 0.1, weight=0.7)
    valid = rng.random(n) > 0.15
    weight = np.where(rng.random(n) > 0.2, rng.uniform(0.2, 1.0, n), 0.0)  # fractional mask weights
    jac = rng.normal(size=(n, 3, p)).astype(np.float32)
    sigma = texture_sigmas(a, b, ref.valid & valid & (weight > 0))
    want = accumulate(ref, b, valid, weight, sigma, jac.copy(), hidden_cost=0.8)
    n_seen = int((ref.valid & (weight > 0)).sum())
    for shift in (np.zeros(3), np.array([3.0, -2.0, 0.5])):  # the shift cancels exactly
        z = gram_rows(ref, b, valid, weight, sigma, jac.astype(np.float64), 0.8, shift)
        got = from_gram(z.T @ z, p, ref.weight, n_seen)
        assert got.cost == pytest.approx(want.cost, rel=1e-9)
        np.testing.assert_allclose(got.jtr, want.jtr, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(got.jtj, want.jtj, rtol=1e-5, atol=1e-7)
        assert (got.n_valid, got.n_seen) == (want.n_valid, want.n_seen)


def _level_problem(shot, solver: str, **kw):
    tr = ShotTracker(shot.rig, shot.camera_true, PlateSequence(shot.plate_pattern, shot.frames),
                     _settings(solver=solver, **kw))
    f0, f1 = shot.frames[:2]
    tr._show(f0, shot.truth[f0])
    refs = tr.references(shot.truth[f0])
    tr._show(f1, shot.truth[f0])
    return tr, refs


@pytest.mark.parametrize("n_refs", [1, 2])
def test_gpu_gram_matches_numpy_on_a_real_level(shot, n_refs):
    tr, refs = _level_problem(shot, "gpu")
    rig = shot.rig
    data = tr._level(SIZE)
    references = [refs[SIZE], replace(refs[SIZE], weight=0.5)][:n_refs]
    theta = shot.truth[shot.frames[0]] + np.where(rig.is_rigid(), 0.0, 0.05)
    for kind, j in rig.rigid_index().items():
        theta[j] += 0.5 if kind.startswith("rotate") else 0.001  # degrees, metres
    tr.projector.update(theta)
    samples = tr.projector.sample(data.texels, gradient=True).copy()
    rgb, valid = samples[:, :3].astype(np.float64), samples[:, 3] > 0.5
    reducer = data.gram_reducer(tr.projector)
    reducer.set_references([r.rgb for r in references], [np.where(r.valid, data.weights, 0.0) for r in references])
    for cols in (np.arange(rig.n_params), np.array([1, 4, *np.flatnonzero(rig.is_rigid())[[0, 4]]])):
        sig = [texture_sigmas(r.rgb, rgb, r.valid & valid) for r in references]
        shift = np.array([[0.1, 0.2, -0.1]] * n_refs)
        gpu = reducer.reduce(**gram_columns(rig, data, theta, cols), inv_sa=np.array([1 / s[0] for s in sig]),
                             inv_sb=np.array([1 / s[1] for s in sig]), shift=shift, hidden_cost=0.9)
        jac = texel_jacobian(rig, data, samples, theta, cols).astype(np.float64)
        for q, r in enumerate(references):
            z = gram_rows(r, rgb, valid, data.weights, sig[q], jac, 0.9, shift[q])
            want = z.T @ z
            scale = np.sqrt(np.outer(np.diag(want), np.diag(want))) + 1e-30
            assert np.max(np.abs(gpu[q] - want) / scale) < 1e-4, (q, cols)
            assert gpu[q][-1, -1] == (r.valid & valid).sum()  # the count column counts texels in V


def test_gpu_and_cpu_normal_equations_agree(shot):
    tr, refs = _level_problem(shot, "gpu")
    data = tr._level(SIZE)
    references = [refs[SIZE], replace(refs[SIZE], weight=0.5)]
    theta = shot.truth[shot.frames[0]] + 0.02
    cols = np.arange(shot.rig.n_params)
    cpu = LevelSolver(shot.rig, tr.projector, data, references, _settings(solver="scipy"))
    gpu = LevelSolver(shot.rig, tr.projector, data, references, _settings(solver="gpu"))
    a, b = cpu.normal_equations(theta, cols), gpu.normal_equations(theta, cols)
    assert b.cost == pytest.approx(a.cost, rel=1e-4)
    assert (b.n_valid, b.n_seen) == (a.n_valid, a.n_seen)
    assert np.max(np.abs(b.jtr - a.jtr)) < 1e-3 * np.max(np.abs(a.jtr))
    assert np.max(np.abs(b.jtj - a.jtj)) < 1e-3 * np.max(np.abs(a.jtj))
    for solver in (gpu, cpu):  # cost only (no plate gradient needed), still in the shape of the controls
        c = solver.normal_equations(theta, cols, jacobian=False)
        assert c.cost == pytest.approx(a.cost, rel=1e-4) and c.jtj.shape == (len(cols), len(cols))


def test_solver_paths_reach_the_same_controls(shot):
    """gpu (GPU sums + our LM), cpu (numpy sums + our LM) and scipy (MINPACK) track a shot alike."""
    from primitex.solve.evaluate import accuracy

    frames = shot.frames
    out = {}
    for solver in ("scipy", "cpu", "gpu"):
        tr = ShotTracker(shot.rig, shot.camera_true, PlateSequence(shot.plate_pattern, frames),
                         _settings(solver=solver))
        out[solver] = tr.track(frames, {frames[0]: shot.truth[frames[0]]})
        tr.projector.release()
    acc = {k: accuracy(shot.rig, r.frames, shot.truth, shot.camera_true, skip={frames[0]}) for k, r in out.items()}
    for f in frames[1:]:
        np.testing.assert_allclose(out["gpu"].frames[f], out["cpu"].frames[f], atol=2e-3, err_msg=f"frame {f}")
    px = {k: a["vertex_error_px_mean"] for k, a in acc.items()}
    assert max(px.values()) < 0.6, px
    assert px["gpu"] < 1.05 * px["scipy"] + 0.02, px


def test_paths_that_need_the_host_jacobian_fall_back_to_numpy():
    s = SolveSettings(solver="gpu", **GPU_METRIC)
    assert uses_gpu(s, 20) and uses_own_lm(s)
    assert not uses_gpu(replace(s, jacobian="fd"), 20)
    assert not uses_gpu(replace(s, relevance=True), 20)
    assert not uses_gpu(replace(s, smooth_weight=0.15), 20)  # the smooth pull's median is the host's
    assert not uses_gpu(replace(s, pair_weight=0.3), 20) and not uses_gpu(replace(s, rest_weight=0.3), 20)
    assert not uses_gpu(replace(s, grazing_cos=0.3), 20)  # the texel weights are made on the host
    assert not uses_gpu(replace(s, robust_c=1.0), 20)  # so are the robust weights
    assert not uses_gpu(s, 200)  # more controls than gram.comp holds
    assert not uses_own_lm(replace(s, bounds="trf")) and not uses_own_lm(replace(s, solver="scipy"))
    with pytest.raises(ValueError, match="solver"):
        uses_gpu(replace(s, solver="cuda"), 3)


def test_one_pass_over_several_references_equals_their_sum():
    from primitex.solve.metric import NormalEquations, accumulate_refs

    rng = np.random.default_rng(8)
    n, p = 900, 4
    a = rng.random((n, 3))
    b = 0.9 * a + 0.05 * rng.normal(size=(n, 3))
    refs = [Reference(a, rng.random(n) > 0.1), Reference(1.2 * a + 0.1, rng.random(n) > 0.3, weight=0.5)]
    valid = rng.random(n) > 0.1
    weight = np.where(rng.random(n) > 0.1, rng.uniform(0.3, 1.0, n), 0.0)
    jac = rng.normal(size=(n, 3, p)).astype(np.float32)
    sig = [texture_sigmas(r.rgb, b, r.valid & valid & (weight > 0)) for r in refs]
    want = NormalEquations.zeros(p)
    for r, s in zip(refs, sig, strict=True):
        want.add(accumulate(r, b, valid, weight, s, jac.copy(), 0.7))
    got = accumulate_refs(refs, b, valid, weight, sig, jac, 0.7)
    assert got.cost == pytest.approx(want.cost, rel=1e-12)
    np.testing.assert_allclose(got.jtj, want.jtj, rtol=1e-4, atol=1e-6 * np.abs(want.jtj).max())
    np.testing.assert_allclose(got.jtr, want.jtr, rtol=1e-4, atol=1e-6 * np.abs(want.jtr).max())
    assert (got.n_valid, got.n_seen) == (want.n_valid, want.n_seen)
    assert accumulate_refs(refs, b, valid, weight, sig, None, 0.7).cost == pytest.approx(want.cost, rel=1e-12)


@pytest.mark.ict
def test_gpu_normal_equations_on_the_ict_rig_with_59_controls(ict_path, gl_ctx):
    """53 blendshapes + 6 rigid controls: the largest Gram matrices gram.comp holds in practice."""
    from conftest import smooth_plate
    from primitex.gl.projector import Projector
    from primitex.rig import load_rig
    from primitex.solve.level import LevelData
    from primitex.synth.shot import _with_rigid
    from test_ict_projector import H, W, orbit

    rig = _with_rigid(load_rig(ict_path))
    assert rig.n_params == 59
    proj = Projector(rig, gl_ctx)
    try:
        proj.set_plate(smooth_plate(W, H) ** 2, orbit(25.0, 5.0))
        data = LevelData(rig, proj, 256, 5000, None)
        theta0 = rig.defaults()
        proj.update(theta0)
        ref_s = proj.sample(data.texels, gradient=False)
        ref = Reference(ref_s[:, :3].astype(np.float64), ref_s[:, 3] > 0.5)
        theta = theta0 + np.where(rig.is_rigid(), 0.0, 0.1)
        for kind, j in rig.rigid_index().items():
            theta[j] = 1.0 if kind.startswith("rotate") else 0.002  # degrees, metres
        cols = np.arange(rig.n_params)
        ne = {}
        for solver in ("scipy", "gpu"):
            ls = LevelSolver(rig, proj, data, [ref, replace(ref, weight=0.5)],
                             SolveSettings(solver=solver, **GPU_METRIC))
            ne[solver] = ls.normal_equations(theta, cols)
        a, b = ne["scipy"], ne["gpu"]
        assert b.cost == pytest.approx(a.cost, rel=1e-4) and b.n_valid == a.n_valid > 1000
        assert np.max(np.abs(b.jtr - a.jtr)) < 1e-3 * np.max(np.abs(a.jtr))
        assert np.max(np.abs(b.jtj - a.jtj)) < 1e-3 * np.max(np.abs(a.jtj))
        # LM's steps on the GPU (lm.comp) against the host's LM: the same path through 59 controls
        res = {}
        for on_gpu in (False, True):
            settings = SolveSettings(solver="gpu", gpu_lm=on_gpu, temporal_weight=0.05, **GPU_METRIC)
            ls = LevelSolver(rig, proj, data, [ref, replace(ref, weight=0.5)], settings, prior=theta)
            res[on_gpu] = ls.solve(theta, cols)
        host, gpu = res[False], res[True]
        assert gpu.nfev == host.nfev and gpu.cost == pytest.approx(host.cost, rel=1e-5) and gpu.cost < host.initial_cost
        np.testing.assert_allclose(gpu.theta, host.theta, atol=1e-4)
        assert sorted(gpu.active) == sorted(host.active)
        data.release()
    finally:
        proj.release()


def test_factored_jacobian_sums_equal_the_full_jacobian_sums():
    """accumulate_factored (weights on the 3x3 plate-gradient factor) = accumulate_refs on j = grad @ dx."""
    from primitex.solve.metric import accumulate_factored, accumulate_refs

    rng = np.random.default_rng(9)
    n, p = 800, 6
    a = rng.random((n, 3))
    b = 0.9 * a + 0.05 * rng.normal(size=(n, 3))
    refs = [Reference(a, rng.random(n) > 0.1), Reference(a + 0.1, rng.random(n) > 0.3, weight=0.5)]
    valid = rng.random(n) > 0.1
    weight = np.where(rng.random(n) > 0.1, rng.uniform(0.3, 1.0, n), 0.0)
    grad = rng.normal(size=(n, 3, 3)).astype(np.float32)
    dx = rng.normal(size=(n, 3, p)).astype(np.float32)
    sig = [texture_sigmas(r.rgb, b, r.valid & valid & (weight > 0)) for r in refs]
    want = accumulate_refs(refs, b, valid, weight, sig, np.matmul(grad, dx), 0.7)
    got = accumulate_factored(refs, b, valid, weight, sig, grad, dx, 0.7)
    assert got.cost == pytest.approx(want.cost, rel=1e-12)
    np.testing.assert_allclose(got.jtj, want.jtj, rtol=1e-4, atol=1e-5 * np.abs(want.jtj).max())
    np.testing.assert_allclose(got.jtr, want.jtr, rtol=1e-4, atol=1e-5 * np.abs(want.jtr).max())


def test_a_gpu_reduction_that_disagrees_with_numpy_is_caught_on_first_use(shot, monkeypatch, caplog):
    """A driver that miscompiles gram.comp: auto falls back to numpy (with a warning), gpu raises."""
    import primitex.solve.level as level
    from primitex.gl.gram import GramReducer

    monkeypatch.setattr(level, "GPU_HEALTH", replace(level.GPU_HEALTH, reduction_checked=False, reduction_failed=""))
    monkeypatch.setattr(level, "gpu_solver_available", lambda: True)  # as on a hardware GPU
    honest = GramReducer.reduce
    monkeypatch.setattr(GramReducer, "reduce", lambda self, **kw: 1.5 * honest(self, **kw))
    tr, refs = _level_problem(shot, "auto")
    data = tr._level(SIZE)
    theta = shot.truth[shot.frames[0]] + 0.02
    cols = np.arange(shot.rig.n_params)
    want = LevelSolver(shot.rig, tr.projector, data, [refs[SIZE]], _settings(solver="cpu")).normal_equations(theta,
                                                                                                         cols)
    auto = LevelSolver(shot.rig, tr.projector, data, [refs[SIZE]], _settings(solver="auto"))
    with caplog.at_level("WARNING", logger="primitex.solve"):
        got = auto.normal_equations(theta, cols)
    assert got.cost == pytest.approx(want.cost, rel=1e-6)  # numpy's sums (the sigmas came from the GPU's)
    assert "unusable" in caplog.text and "numpy" in caplog.text
    assert not uses_gpu(_settings(solver="auto"), 5)  # the rest of the process stays on numpy
    monkeypatch.setattr(level, "GPU_HEALTH", replace(level.GPU_HEALTH, reduction_checked=False))
    strict = LevelSolver(shot.rig, tr.projector, data, [refs[SIZE]], _settings(solver="gpu"))
    with pytest.raises(level.GpuSolverError, match="--solver cpu"):
        strict.normal_equations(theta, cols)


def test_texture_statistics_on_the_gpu_give_numpys_sigmas(shot):
    """texstats.comp's sums give the weighted sigmas and residual offset numpy computes from read-back samples."""
    from primitex.solve.metric import sigmas_from_stats

    tr, refs = _level_problem(shot, "gpu")
    data = tr._level(SIZE)
    rng = np.random.default_rng(3)
    weights = np.where(rng.random(data.n) > 0.2, rng.uniform(0.3, 1.0, data.n), 0.0)  # a soft mask
    references = [refs[SIZE], replace(refs[SIZE], valid=refs[SIZE].valid & (rng.random(data.n) > 0.3))]
    tr.projector.update(shot.truth[shot.frames[0]] + 0.03)
    samples = tr.projector.sample(data.texels, gradient=False).copy()
    rgb, valid = samples[:, :3].astype(np.float64), samples[:, 3] > 0.5
    reducer = data.gram_reducer(tr.projector)
    reducer.set_references([r.rgb for r in references], [np.where(r.valid, weights, 0.0) for r in references])
    for q, st in enumerate(reducer.texture_stats()):
        both = references[q].valid & valid & (weights > 0)
        sig, shift = sigmas_from_stats(st)
        want = texture_sigmas(references[q].rgb, rgb, both, weights)
        np.testing.assert_allclose(sig, want, rtol=1e-4)
        w2 = weights[both] ** 2
        d = references[q].rgb[both] / want[0] - rgb[both] / want[1]
        np.testing.assert_allclose(shift, w2 @ d / w2.sum(), rtol=1e-3, atol=1e-4)


def test_interleaved_reductions_of_two_levels_keep_their_own_constants(shot):
    """gram.comp is shared by every level's reducer and each writes its per-solve uniforms only when they
    change: reductions of two levels in turn (other texels, references, sigmas, columns) each stay numpy's."""
    tr, refs = _level_problem(shot, "gpu")
    rig = shot.rig
    theta = shot.truth[shot.frames[0]] + np.where(rig.is_rigid(), 0.1, 0.03)
    tr.projector.update(theta)
    jobs = []
    for size, cols, sig, hidden in ((64, np.arange(rig.n_params), 0.8, 0.5),
                                    (SIZE, np.array([0, 2, *np.flatnonzero(rig.is_rigid())[:3]]), 1.3, 1.0)):
        data = tr._level(size)
        reducer = data.gram_reducer(tr.projector)
        reducer.set_references([refs[size].rgb], [np.where(refs[size].valid, data.weights, 0.0)])
        shift = np.array([0.05, 0.0, -0.05])
        kw = dict(gram_columns(rig, data, theta, cols), inv_sa=np.array([[1 / sig] * 3]),
                  inv_sb=np.array([[1.0] * 3]), shift=shift[None], hidden_cost=hidden)
        samples = tr.projector.sample(data.texels, gradient=True).copy()
        rgb, valid = samples[:, :3].astype(np.float64), samples[:, 3] > 0.5
        jac = texel_jacobian(rig, data, samples, theta, cols).astype(np.float64)
        z = gram_rows(refs[size], rgb, valid, data.weights, (np.full(3, sig), np.ones(3)), jac, hidden, shift)
        jobs.append((data, reducer, kw, z.T @ z))
    for _ in range(2):
        for data, reducer, kw, want in jobs:
            tr.projector.sample(data.texels, gradient=True, read=False)
            got = reducer.reduce(**kw)[0]
            scale = np.sqrt(np.outer(np.diag(want), np.diag(want))) + 1e-30
            assert np.max(np.abs(got - want) / scale) < 1e-4, data.size


@pytest.mark.parametrize("case", ["default", "one trial", "converged start", "two references, defaults pull"])
def test_lm_on_the_gpu_steps_as_the_host_lm(shot, case):
    """lm.comp runs a level's LM loop (Nielsen's damping, projected bounds, MINPACK's stops, the prior and
    defaults pulls) as `_lm_normal` does on the host: same evaluations, cost, controls and held bounds."""
    tr, refs = _level_problem(shot, "gpu")
    rig = shot.rig
    theta = shot.truth[shot.frames[0]].copy()
    theta[~rig.is_rigid()] = np.clip(theta[~rig.is_rigid()] - 0.08, rig.lower[~rig.is_rigid()], None)
    kw: dict = {}
    references = [refs[SIZE]]
    if case == "one trial":
        kw = dict(max_nfev=1)
    elif case == "converged start":
        kw = dict(ftol=0.5, xtol=0.5)
    elif case == "two references, defaults pull":
        kw = dict(default_weight=0.2)
        references = [refs[SIZE], replace(refs[SIZE], weight=0.5)]
    res = {}
    for on_gpu in (False, True):
        solver = LevelSolver(rig, tr.projector, tr._level(SIZE), references,
                             _settings(solver="gpu", gpu_lm=on_gpu, **kw), prior=theta)
        res[on_gpu] = solver.solve(theta, np.arange(rig.n_params))
    host, gpu = res[False], res[True]
    assert gpu.nfev == host.nfev
    assert gpu.cost == pytest.approx(host.cost, rel=1e-5)
    assert gpu.valid_fraction == pytest.approx(host.valid_fraction, abs=1e-6)
    np.testing.assert_allclose(gpu.theta, host.theta, atol=2e-5 * np.max(rig.upper - rig.lower))
    assert sorted(gpu.active) == sorted(host.active)
    if case == "default":
        assert host.nfev > 3 and host.cost < 0.9 * host.initial_cost and host.active  # a real solve, at bounds
    if case == "one trial":
        assert host.nfev == 2


def test_lm_on_the_gpu_that_disagrees_with_the_host_is_caught_on_first_use(shot, monkeypatch, caplog):
    """A driver that miscompiles lm.comp: the first GPU loop of the process is checked against the host's LM,
    the host's answer is kept (with a warning) and later solves step on the host."""
    import primitex.solve.level as level
    from primitex.gl.lm import GpuLevelLM

    monkeypatch.setattr(level, "GPU_HEALTH", replace(level.GPU_HEALTH, lm_checked=False, lm_failed=""))
    honest = GpuLevelLM.solve

    def wrong(self, problem, reducer, **kw):
        out = honest(self, problem, reducer, **kw)
        out.x = out.x + 0.05
        return out

    monkeypatch.setattr(GpuLevelLM, "solve", wrong)
    tr, refs = _level_problem(shot, "gpu")
    theta = shot.truth[shot.frames[0]] + 0.03
    free = np.arange(shot.rig.n_params)
    host = LevelSolver(shot.rig, tr.projector, tr._level(SIZE), [refs[SIZE]], _settings(solver="gpu", gpu_lm=False),
                       prior=theta).solve(theta, free)
    checked = LevelSolver(shot.rig, tr.projector, tr._level(SIZE), [refs[SIZE]], _settings(solver="gpu"), prior=theta)
    with caplog.at_level("WARNING", logger="primitex.solve"):
        got = checked.solve(theta, free)
    assert "disagrees" in caplog.text
    np.testing.assert_allclose(got.theta, host.theta, atol=1e-9)
    assert got.nfev == host.nfev
    later = LevelSolver(shot.rig, tr.projector, tr._level(SIZE), [refs[SIZE]], _settings(solver="gpu"), prior=theta)
    np.testing.assert_allclose(later.solve(theta, free).theta, host.theta, atol=1e-9)  # the (wrong) GPU loop unused
    assert level.GPU_HEALTH.lm_failed


def test_reference_slots_are_uploaded_again_only_when_their_sources_change(shot):
    """set_references skips a slot whose sources are the objects it holds already (the key frame's texture
    over a segment): after a change of one slot, or of the number of references, the sums are a fresh
    reducer's."""
    from primitex.gl.gram import GramReducer

    tr, refs = _level_problem(shot, "gpu")
    rig = shot.rig
    data = tr._level(SIZE)
    theta = shot.truth[shot.frames[0]] + 0.02
    tr.projector.update(theta)
    cols = np.arange(rig.n_params)
    a, b = refs[SIZE], replace(refs[SIZE], rgb=refs[SIZE].rgb[::-1].copy())
    c = replace(refs[SIZE], rgb=refs[SIZE].rgb * 1.1)
    w = data.weights

    def sums(reducer, references):
        tr.projector.sample(data.texels, gradient=True, read=False)
        n = len(references)
        return reducer.reduce(**gram_columns(rig, data, theta, cols), inv_sa=np.ones((n, 3)), inv_sb=np.ones((n, 3)),
                              shift=np.zeros((n, 3)), hidden_cost=1.0)

    kept = data.gram_reducer(tr.projector)
    for references in ([a, b], [c, b], [c, b], [b], [a, b]):
        kept.set_references([r.rgb for r in references], [np.where(r.valid, w, 0.0) for r in references],
                            sources=[(r.rgb, r.valid, w) for r in references])
        fresh = GramReducer(tr.projector, data.texels, data.dx_full[:, :, data.blend_idx])
        fresh.set_references([r.rgb for r in references], [np.where(r.valid, w, 0.0) for r in references])
        try:
            np.testing.assert_array_equal(sums(kept, references), sums(fresh, references))
        finally:
            fresh.release()


@pytest.mark.parametrize("case", ["default", "two references, defaults pull", "too few valid texels"])
def test_a_level_queued_whole_on_the_gpu_solves_as_the_host(shot, monkeypatch, case):
    """Once the first-use checks have passed, a level goes to the GPU whole: sigmas.comp makes the first
    evaluation's sigmas, lm.comp its normal equations and the skip test. Same result as the host's
    evaluations and LM, initial cost and valid fraction included."""
    import primitex.solve.level as level

    monkeypatch.setattr(level, "GPU_HEALTH", level.GpuHealth(reduction_checked=True, lm_checked=True))
    queued = []
    honest = LevelSolver._solve_on_gpu
    monkeypatch.setattr(LevelSolver, "_solve_on_gpu", lambda self, *a: queued.append(1) or honest(self, *a))
    tr, refs = _level_problem(shot, "gpu")
    rig = shot.rig
    theta = shot.truth[shot.frames[0]].copy()
    theta[~rig.is_rigid()] = np.clip(theta[~rig.is_rigid()] - 0.08, rig.lower[~rig.is_rigid()], None)
    references, kw, min_valid = [refs[SIZE]], {}, 0.05
    if case == "two references, defaults pull":
        references, kw = [refs[SIZE], replace(refs[SIZE], weight=0.5)], dict(default_weight=0.2)
    if case == "too few valid texels":
        min_valid = 1.01
    res = {}
    for on_gpu in (False, True):
        solver = LevelSolver(rig, tr.projector, tr._level(SIZE), references,
                             _settings(solver="gpu", gpu_lm=on_gpu, **kw), prior=theta)
        res[on_gpu] = solver.solve(theta, np.arange(rig.n_params), min_valid=min_valid, min_texels=64)
    host, gpu = res[False], res[True]
    assert queued == [1]
    assert (gpu.nfev, gpu.skipped) == (host.nfev, host.skipped)
    assert gpu.initial_cost == pytest.approx(host.initial_cost, rel=1e-5)
    assert gpu.cost == pytest.approx(host.cost, rel=1e-5)
    assert gpu.valid_fraction == pytest.approx(host.valid_fraction, abs=1e-6)
    np.testing.assert_allclose(gpu.theta, host.theta, atol=2e-5 * np.max(rig.upper - rig.lower))
    assert sorted(gpu.active) == sorted(host.active)
    assert host.skipped == (case == "too few valid texels")
    if not host.skipped:
        assert host.nfev > 3 and host.cost < 0.9 * host.initial_cost


def test_sigmas_made_on_the_gpu_are_numpys(shot):
    """sigmas.comp turns texstats.comp's sums into the scales gram.comp reads, as sigmas_from_stats does."""
    from primitex.solve.metric import sigmas_from_stats

    tr, refs = _level_problem(shot, "gpu")
    data = tr._level(SIZE)
    references = [refs[SIZE], replace(refs[SIZE], rgb=refs[SIZE].rgb * 0.7 + 0.05)]
    tr.projector.update(shot.truth[shot.frames[0]] + 0.03)
    tr.projector.sample(data.texels, gradient=False, read=False)
    reducer = data.gram_reducer(tr.projector)
    reducer.set_references([r.rgb for r in references], [np.where(r.valid, data.weights, 0.0) for r in references])
    want = [sigmas_from_stats(st) for st in reducer.texture_stats()]
    reducer.sigmas_on_gpu()
    got = np.frombuffer(reducer._scales.read(), dtype=np.float32).reshape(2, 3, 3)
    for q, (sig, shift) in enumerate(want):
        np.testing.assert_allclose(got[q, 0], 1 / sig[0], rtol=1e-5)
        np.testing.assert_allclose(got[q, 1], 1 / sig[1], rtol=1e-5)
        np.testing.assert_allclose(got[q, 2], shift, rtol=1e-4, atol=1e-6)
    assert not np.allclose(got[0], got[1])


def test_lm_on_the_gpu_with_the_compute_shadow_pass(shot, monkeypatch):
    """The queued level with the shadow map made by compute shaders (as on datacenter GPUs: the raster and
    resolve passes run indirect, zeroed when LM stops) steps as the host's LM does with the same shadow pass,
    and lands within a hair of the graphics pipeline's shadow map."""
    import primitex.solve.level as level
    from primitex.gl.projector import ProjectorSettings

    monkeypatch.setattr(level, "GPU_HEALTH", level.GpuHealth(reduction_checked=True, lm_checked=True))
    rig = shot.rig
    f0, f1 = shot.frames[:2]
    theta = shot.truth[f0] + np.where(rig.is_rigid(), 0.2, 0.04)
    res = {}
    for shadow, on_gpu in (("compute", False), ("compute", True), ("raster", True)):
        settings = _settings(solver="gpu", gpu_lm=on_gpu)
        tr = ShotTracker(rig, shot.camera_true, PlateSequence(shot.plate_pattern, shot.frames), settings,
                         projector_settings=ProjectorSettings(shadow_pass=shadow))
        try:
            assert tr.projector.shadow_on_compute == (shadow == "compute")
            tr._show(f0, shot.truth[f0])
            refs = tr.references(shot.truth[f0])
            tr._show(f1, shot.truth[f0])
            solver = LevelSolver(rig, tr.projector, tr._level(SIZE), [refs[SIZE]], settings, prior=theta)
            res[(shadow, on_gpu)] = solver.solve(theta, np.arange(rig.n_params))
        finally:
            tr.projector.release()
    host, gpu, raster = res[("compute", False)], res[("compute", True)], res[("raster", True)]
    assert gpu.nfev == host.nfev > 3 and gpu.cost == pytest.approx(host.cost, rel=1e-5)
    np.testing.assert_allclose(gpu.theta, host.theta, atol=2e-5 * np.max(rig.upper - rig.lower))
    np.testing.assert_allclose(raster.theta, gpu.theta, atol=2e-3 * np.max(rig.upper - rig.lower))


@pytest.mark.parametrize("min_valid, locked", [(0.05, False), (1.01, False), (0.05, True)])
def test_a_frame_queued_whole_solves_as_level_by_level(shot, monkeypatch, min_valid, locked):
    """solve_levels_on_gpu chains a frame's levels on the GPU (each starts where the one before ends, made by
    lm.comp) and waits once: the same results as the host's level-by-level solve, skipped levels and locked
    controls (kept where they start) included."""
    import primitex.solve.level as level

    monkeypatch.setattr(level, "GPU_HEALTH", level.GpuHealth(reduction_checked=True, lm_checked=True))
    tr, refs = _level_problem(shot, "gpu")
    rig = shot.rig
    theta = shot.truth[shot.frames[0]] + np.where(rig.is_rigid(), 0.3, 0.05)
    free = np.arange(rig.n_params)
    if locked:  # a blendshape and a rigid control held where they start
        free = np.delete(free, [1, int(np.flatnonzero(rig.is_rigid())[2])])
    out = {}
    for on_gpu in (False, True):
        settings = _settings(solver="gpu", gpu_lm=on_gpu)
        solvers = [LevelSolver(rig, tr.projector, tr._level(size), [refs[size], replace(refs[size], weight=0.7)],
                               settings, prior=theta) for size in settings.levels]
        if on_gpu:
            assert all(sv.level_queueable(free) for sv in solvers)
            out[on_gpu] = level.solve_levels_on_gpu(solvers, theta, free, min_valid, 64)
        else:
            results, th = [], theta
            for sv in solvers:
                r = sv.solve(th, free, min_valid, 64)
                th = th if r.skipped else r.theta
                results.append(r)
            out[on_gpu] = results
    for host, gpu in zip(out[False], out[True], strict=True):
        assert (gpu.nfev, gpu.skipped) == (host.nfev, host.skipped)
        # a chained level's raster shadow pass keeps the frame's first depth range, not its own start's: a few
        # texels at the depth buffer's precision may change sides (each moves the cost by about 5e-5)
        assert gpu.initial_cost == pytest.approx(host.initial_cost, rel=3e-4)
        assert gpu.cost == pytest.approx(host.cost, rel=3e-4)
        np.testing.assert_allclose(gpu.theta, host.theta, atol=2e-5 * np.max(rig.upper - rig.lower))
        assert sorted(gpu.active) == sorted(host.active)
    assert all(r.skipped for r in out[False]) == (min_valid > 1)
    held = np.setdiff1d(np.arange(rig.n_params), free)
    for r in out[True]:
        np.testing.assert_array_equal(r.theta[held], np.clip(theta, rig.lower, rig.upper)[held])
    if min_valid < 1:
        assert all(r.cost < 0.99 * r.initial_cost and r.nfev > 3 for r in out[False])  # real solves


def test_pass_timings_of_the_gpu_loop_leave_its_answer_alone(shot, monkeypatch):
    """With pass_timings set (benchmarks), every pass of the queued level is waited for and timed under its
    name; the level's answer is the untimed one's."""
    import primitex.solve.level as level

    monkeypatch.setattr(level, "GPU_HEALTH", level.GpuHealth(reduction_checked=True, lm_checked=True))
    tr, refs = _level_problem(shot, "gpu")
    theta = shot.truth[shot.frames[0]] + 0.03
    free = np.arange(shot.rig.n_params)
    res = []
    timings: dict[str, float] = {}
    for timed in (False, True):
        solver = LevelSolver(shot.rig, tr.projector, tr._level(SIZE), [refs[SIZE]], _settings(solver="gpu"), theta)
        if timed:
            solver.pass_timings = timings
        res.append(solver.solve(theta, free))
    np.testing.assert_array_equal(res[0].theta, res[1].theta)
    assert res[0].nfev == res[1].nfev > 2
    assert set(timings) == {"lm", "deform", "shadow", "texels", "gram"} and min(timings.values()) > 0


def test_lm_loops_of_two_rigs_keep_their_own_constants(shot, monkeypatch):
    """lm.comp is shared by every loop, each keyed by a token that is never reused: a loop made after another
    one was freed (another rig: a pivot elsewhere, the same controls) solves with its own rig's constants."""
    import gc

    import primitex.solve.level as level

    monkeypatch.setattr(level, "GPU_HEALTH", level.GpuHealth(reduction_checked=True, lm_checked=True))
    f0, f1 = shot.frames[:2]
    free = np.arange(shot.rig.n_params)
    moved = replace(shot.rig, pivot=shot.rig.pivot + np.array([0.03, -0.02, 0.01]))
    for rig in (shot.rig, moved):
        tr = ShotTracker(rig, shot.camera_true, PlateSequence(shot.plate_pattern, shot.frames), _settings(solver="gpu"))
        try:
            theta = shot.truth[f0] + np.where(rig.is_rigid(), 0.5, 0.03)
            tr._show(f0, shot.truth[f0])
            refs = tr.references(shot.truth[f0])
            tr._show(f1, shot.truth[f0])
            res = [LevelSolver(rig, tr.projector, tr._level(SIZE), [refs[SIZE]],
                               _settings(solver="gpu", gpu_lm=on_gpu), prior=theta).solve(theta, free)
                   for on_gpu in (False, True)]
            np.testing.assert_allclose(res[1].theta, res[0].theta, atol=2e-5 * np.max(rig.upper - rig.lower))
            assert res[1].cost == pytest.approx(res[0].cost, rel=1e-5)
        finally:
            for data in tr._levels.values():
                data.release()
            tr.projector.release()
            del tr
            gc.collect()


def test_the_gpu_lm_starts_as_the_host_lm_does():
    """lm.comp's loop and solve/lm.py must take the same steps: they start from the same damping."""
    import primitex.gl.lm as gpu_lm
    import primitex.solve.lm as host_lm

    assert gpu_lm.INITIAL_DAMPING == host_lm.INITIAL_DAMPING
