"""Plate pre-filtering for the solve: remove smooth shading so the metric sees surface detail.

The paper's centring and normalisation remove one gain and offset per texture, but a head that turns
under a fixed light changes its shading smoothly across the face, and the lighting of a real shot
drifts. Shading multiplies the albedo and varies slowly, so in the log domain it is a low-frequency
term: subtracting a Gaussian-blurred log image (normalised convolution over the face, so the background
does not bleed in) keeps the albedo's detail and drops the shading.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

EPS = 1e-3
ALIGN = 12  # every coarse-grid step (1..4) divides it


def log_highpass(image: np.ndarray, sigma_px: float, mask: np.ndarray | None = None) -> np.ndarray:
    """log(I) minus its local (Gaussian, sigma in pixels) mean over `mask`; 0 outside the mask.

    The local mean is smooth, so it is computed on a grid `step` times coarser (box-averaged) and
    interpolated back (within ~2% of the full-resolution filter inside the face, several times cheaper).
    """
    image = np.asarray(image, dtype=np.float32)
    if mask is not None:
        # only the mask's bounding box matters (0 outside the mask): filter that crop alone
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        out = np.zeros(image.shape, dtype=np.float32)
        if rows.size == 0:
            return out
        # a margin of the filter's reach and a start on the coarse grid keep the result that of the whole plate
        reach, grid = int(np.ceil(3.0 * sigma_px)) + 2 * ALIGN, ALIGN
        h, w = mask.shape
        r0, c0 = max(0, (rows[0] - reach) // grid * grid), max(0, (cols[0] - reach) // grid * grid)
        box = (slice(r0, min(h, rows[-1] + 1 + reach)), slice(c0, min(w, cols[-1] + 1 + reach)))
        out[box] = _log_highpass(image[box], sigma_px, mask[box])
        return out
    return _log_highpass(image, sigma_px, None)


def _log_highpass(image: np.ndarray, sigma_px: float, mask: np.ndarray | None) -> np.ndarray:
    img = np.log(np.maximum(image, EPS))
    h, w = img.shape[:2]
    m = np.ones((h, w), dtype=np.float32) if mask is None else mask.astype(np.float32)
    step = max(1, min(4, int(sigma_px // 2)))
    hc, wc = -(-h // step), -(-w // step)

    def down(a: np.ndarray) -> np.ndarray:
        pad = np.zeros((hc * step, wc * step) + a.shape[2:], dtype=np.float32)
        pad[:h, :w] = a
        return pad.reshape(hc, step, wc, step, *a.shape[2:]).mean(axis=(1, 3))

    mc = down(m)
    num = down(img * m[:, :, None])
    sig = sigma_px / step
    den = gaussian_filter(mc, sig, truncate=3.0)
    low = np.stack([gaussian_filter(num[:, :, c], sig, truncate=3.0) for c in range(img.shape[2])], -1)
    low /= np.maximum(den, 1e-3)[:, :, None]
    # back to full resolution: bilinear, sample centres aligned
    yy = np.clip((np.arange(h) + 0.5) / step - 0.5, 0, hc - 1)
    xx = np.clip((np.arange(w) + 0.5) / step - 0.5, 0, wc - 1)
    low = map_coordinates_2d(low, yy, xx)
    ok = (m > 0)[:, :, None]
    return np.where(ok, img - low, 0.0).astype(np.float32)


def map_coordinates_2d(a: np.ndarray, yy: np.ndarray, xx: np.ndarray) -> np.ndarray:
    """Separable bilinear resampling of an (H, W, C) array at row coordinates yy and column coordinates xx."""
    y0 = np.floor(yy).astype(int)
    y1 = np.minimum(y0 + 1, a.shape[0] - 1)
    fy = (yy - y0)[:, None, None].astype(np.float32)
    rows = a[y0] * (1 - fy) + a[y1] * fy
    x0 = np.floor(xx).astype(int)
    x1 = np.minimum(x0 + 1, a.shape[1] - 1)
    fx = (xx - x0)[None, :, None].astype(np.float32)
    return rows[:, x0] * (1 - fx) + rows[:, x1] * fx
