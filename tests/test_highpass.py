"""The plate high-pass on the GPU (gl/highpass.py) against numpy's (solve/prefilter.py), and the tracker using it."""

from __future__ import annotations

import numpy as np
import pytest

from primitex.gl.highpass import GpuHighpass, gaussian_weights
from primitex.gl.projector import Projector, ProjectorError
from primitex.plates import PlateSequence
from primitex.solve.prefilter import EPS, log_highpass
from primitex.solve.settings import SolveSettings
from primitex.solve.track import ShotTracker


@pytest.fixture(scope="module")
def shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("highpass"), n_frames=3, resolution=(320, 180), albedo_size=256,
                     noise_sigma=0.01, light_drift=0.1, seed=7)


def test_gaussian_weights_are_scipys():
    from scipy.ndimage import gaussian_filter1d

    impulse = np.zeros(101)
    impulse[50] = 1.0
    for sigma in (0.7, 2.0, 3.3):
        w = gaussian_weights(sigma)
        r = len(w) // 2
        np.testing.assert_allclose(w, gaussian_filter1d(impulse, sigma, truncate=3.0)[50 - r:51 + r], atol=1e-12)


@pytest.mark.parametrize("sigma", [8.0, 3.0, 1.0])
def test_gpu_highpass_is_numpys(shot, sigma):
    f = shot.frames[1]
    proj = Projector(shot.rig)
    proj.set_camera(shot.camera_true.camera(f))
    proj.update(shot.truth[f])
    plate = PlateSequence(shot.plate_pattern, shot.frames).read_rgb(f)
    face = proj.shadow_depth() < 1e29
    want = log_highpass(plate, sigma, face)
    hp = GpuHighpass(proj)
    hp.set_plate(plate, sigma, EPS)
    got = hp.read()
    assert face.sum() > 1000 and np.abs(want).max() > 0.1
    np.testing.assert_allclose(got, want, atol=2e-5 * np.abs(want).max())
    # the projector samples it as its plate
    data = proj.texel_set(64, proj.raster(64)[0][:500])
    s = proj.sample(data, gradient=False)
    proj.set_plate(want, shot.camera_true.camera(f))
    np.testing.assert_allclose(s[:, :3], proj.sample(data, gradient=False)[:, :3], atol=1e-4)
    hp.release()
    proj.release()


def test_gpu_highpass_names_bad_input(shot):
    proj = Projector(shot.rig)
    hp = GpuHighpass(proj)
    with pytest.raises(ProjectorError, match="set the camera"):
        hp.set_plate(np.zeros((180, 320, 3), np.float32), 8.0, EPS)
    proj.set_camera(shot.camera_true.camera(shot.frames[0]))
    proj.update(shot.truth[shot.frames[0]])
    with pytest.raises(ProjectorError, match="plate must be 180x320x3"):
        hp.set_plate(np.zeros((10, 10, 3), np.float32), 8.0, EPS)
    bad = np.zeros((180, 320, 3), np.float32)
    bad[3, 4] = np.nan
    with pytest.raises(ProjectorError, match="NaN"):
        hp.set_plate(bad, 8.0, EPS)
    with pytest.raises(ProjectorError, match="too wide"):
        hp.set_plate(np.ones((180, 320, 3), np.float32), 200.0, EPS)
    proj.release()


def test_gpu_path_tracks_with_the_gpu_filter_as_the_cpu_path_does_with_numpys(shot):
    frames = shot.frames
    out = {}
    for solver in ("gpu", "cpu"):
        settings = SolveSettings(levels=(64, 128), max_texels=6000, max_nfev=12, ftol=1e-4, xtol=1e-4, solver=solver,
                                 plate_filter="log-highpass", weak_weight=0.0, smooth_weight=0.0,
                                 pair_weight=0.0, rest_weight=0.0, grazing_cos=0.0,
                                 robust_c=0.0)
        tr = ShotTracker(shot.rig, shot.camera_true, PlateSequence(shot.plate_pattern, frames), settings)
        out[solver] = tr.track(frames, {frames[0]: shot.truth[frames[0]]})
        assert (tr._highpass is not None) == (solver == "gpu")
        tr.projector.release()
    for f in frames[1:]:
        np.testing.assert_allclose(out["gpu"].frames[f], out["cpu"].frames[f], atol=2e-3, err_msg=f"frame {f}")
