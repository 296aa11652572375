"""The smooth pull's matrix (solve/level.py, smooth_pull): how much of what the plate says each direction keeps."""

import numpy as np
import pytest

from primitex.solve.level import smooth_pull


def _near_parallel_information() -> tuple[np.ndarray, float]:
    """The information of three controls: two that move the mesh alike (cosine 0.94, as eyeLookUp_L and
    eyeWide_L of the ICT face) and a third, unrelated and seen best, whose own information is the median."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=400)
    b = 0.94 * a + np.sqrt(1 - 0.94**2) * rng.normal(size=400)
    c = 3.0 * rng.normal(size=400)
    j = np.stack([a, b, c], axis=1) * 0.1
    h = j.T @ j
    return h, float(np.median(np.diag(h)))


def _kept(h: np.ndarray, pull: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Where the pulled solve lands (from the frame before at 0) when the plate alone would move by `step`."""
    return np.linalg.solve(h + pull, h @ step)


def test_directions_keep_the_plates_split_between_controls_that_move_alike():
    h, ref = _near_parallel_information()
    least = np.linalg.eigh(h)[1][:, 0]  # the direction the plate sees least: one control up, its twin down
    assert least[0] * least[1] < 0 and abs(least[2]) < 0.05
    split = 0.3 * least  # what the plate shows along it
    weight = 0.15
    kept = _kept(h, smooth_pull(h, ref, weight, "directions"), split)
    assert kept == pytest.approx(split / (1 + weight), abs=1e-9)  # shrunk as the sum would be, no more
    diagonal = _kept(h, smooth_pull(h, ref, weight, "own"), split)
    # a diagonal pull holds most of the split at the frame before's: the difference is seen 30x less
    assert abs(diagonal[0] - diagonal[1]) < 0.5 * abs(kept[0] - kept[1])


def test_directions_pull_no_harder_than_the_median_along_what_the_plate_sees_well():
    h, ref = _near_parallel_information()
    pull = smooth_pull(h, ref, 0.15, "directions")
    evals, evecs = np.linalg.eigh(h)
    along = np.einsum("ij,jk,ki->i", evecs.T, pull, evecs)
    assert np.all(along <= 0.15 * ref * (1 + 1e-9))
    assert along[-1] == pytest.approx(0.15 * ref)  # the best-seen direction is capped at the median's pull
    assert along[0] == pytest.approx(0.15 * evals[0])  # the least seen is pulled by its own information


@pytest.mark.parametrize("scale", ["median", "own"])
def test_the_diagonal_scales(scale):
    h, ref = _near_parallel_information()
    pull = smooth_pull(h, ref, 0.2, scale)
    want = np.full(3, ref) if scale == "median" else np.minimum(np.diag(h), ref)
    assert np.allclose(pull, np.diag(0.2 * want))
