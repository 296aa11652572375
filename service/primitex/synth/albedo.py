"""A procedural skin albedo with detail at every scale (linear RGB, float32, tileable).

Band-limited Gaussian noise fields are made in the frequency domain (complex white noise times a
radial filter, one inverse FFT giving two independent real fields). The albedo multiplies a skin base
colour by: a 1/f log-luminance field (equal variance per octave, from the whole texture down to one
texel), mid-scale red/brown blotches, freckles clustered by a low-frequency field (2-6 texels), pores
(sparse dark dots of 1-2 texels) and a fine grain. So a texture-matching tracker sees gradients at
256^2 and at 2048^2 alike.
"""

from __future__ import annotations

import numpy as np
import scipy.fft

SKIN_BASE = (0.58, 0.32, 0.21)  # linear sRGB, a medium skin tone


def skin_albedo(size: int = 2048, seed: int = 0) -> np.ndarray:
    """A (size, size, 3) float32 linear skin albedo in [0, 1] with detail from the whole texture to 1 texel."""
    if size < 16:
        raise ValueError(f"albedo size must be at least 16, got {size}")
    rng = np.random.default_rng(seed)
    fy = np.fft.fftfreq(size).astype(np.float32)[:, None]
    fx = np.fft.fftfreq(size).astype(np.float32)[None, :]
    f = np.sqrt(fx * fx + fy * fy)  # cycles per texel, 0..0.707
    f[0, 0] = 1.0

    def pair(weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Two independent unit-variance real fields whose amplitude spectrum is `weight`."""
        w = weight.astype(np.float32)
        w[0, 0] = 0.0
        spec = rng.standard_normal((size, size, 2), np.float32).view(np.complex64)[..., 0]
        spec *= w
        out = scipy.fft.ifft2(spec, workers=-1, overwrite_x=True)
        # each part of the inverse FFT of unit complex white noise times w has std sqrt(sum w^2) / size^2
        std = max(float(np.sqrt(np.sum(w.astype(np.float64) ** 2))) / size**2, 1e-30)
        return out.real / std, out.imag / std

    def band(period_lo: float, period_hi: float) -> np.ndarray:
        """Smooth radial band-pass between two periods in texels (log-Gaussian in frequency)."""
        fc = float(np.sqrt(1.0 / period_lo * 1.0 / period_hi))
        width = float(max(np.log(period_hi / period_lo) / 2.0, 0.35))
        return np.exp(-0.5 * (np.log(f / fc) / width) ** 2)

    pink = np.where(f < 0.5, 1.0 / np.maximum(f, 1.0 / size), 0.0)  # 1/f: equal variance per octave
    tone, mottle = pair(pink)
    blotch, cluster = pair(band(size / 48.0, size / 8.0))
    freck, speck = pair(band(2.5, 6.0))
    pores, grain = pair(np.clip((f - 0.15) / 0.15, 0.0, 1.0))  # 1-3 texel detail

    lum = np.exp(0.16 * tone + 0.03 * mottle + 0.03 * speck + 0.03 * grain)  # every scale, 1/f plus fine grain
    red = 0.5 * blotch  # redness / brownish blotches
    cl = 1.0 / (1.0 + np.exp(-2.5 * (cluster - 0.3)))  # where the freckles cluster
    fr = np.clip((freck - 1.3) / 0.9, 0.0, 1.0) * cl  # freckle coverage 0..1
    po = np.clip((pores - 2.0) / 0.8, 0.0, 1.0)  # sparse pores

    out = np.empty((size, size, 3), np.float32)
    freckle_col = (0.72, 0.6, 0.52)
    red_gain = (0.1, -0.05, -0.07)
    for c in range(3):
        ch = SKIN_BASE[c] * lum * (1.0 + red_gain[c] * red)
        ch *= 1.0 - (1.0 - freckle_col[c]) * fr
        ch *= 1.0 - 0.3 * po
        out[..., c] = ch
    return np.clip(out, 0.0, 1.0, out=out)
