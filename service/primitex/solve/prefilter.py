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


def log_highpass(image: np.ndarray, sigma_px: float, mask: np.ndarray | None = None) -> np.ndarray:
    """log(I) minus its local (Gaussian, sigma in pixels) mean over `mask`; 0 outside the mask."""
    img = np.log(np.maximum(np.asarray(image, dtype=np.float32), EPS))
    m = np.ones(img.shape[:2], dtype=np.float32) if mask is None else mask.astype(np.float32)
    den = gaussian_filter(m, sigma_px, truncate=3.0)
    out = np.empty_like(img)
    for c in range(img.shape[2]):
        num = gaussian_filter(img[:, :, c] * m, sigma_px, truncate=3.0)
        out[:, :, c] = np.where(den > 1e-3, img[:, :, c] - num / np.maximum(den, 1e-3), 0.0) * (m > 0)
    return out
