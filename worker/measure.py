"""The one error measure's parts that the bake's own estimate and the ruler share: Rec. 709
luminance of linear RGB radiance and the noise-corrected relative RMS (worker/ruler/accuracy.py
explains the measure)."""
from __future__ import annotations

import numpy as np

REC709 = np.array([0.2126, 0.7152, 0.0722])


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` of (..., 3) linear RGB."""
    return np.asarray(rgb, np.float64) @ REC709


def luminance_stderr(rgb_stderr: np.ndarray) -> np.ndarray:
    """Standard error of Y from per-channel standard errors, channels taken as fully correlated.

    The channels of one path share its geometry, so their errors move together; the fully
    correlated sum is the upper bound ``sum_c w_c s_c``.
    """
    return np.abs(np.asarray(rgb_stderr, np.float64)) @ REC709


def relative_rms(x, ref, noise2, w) -> float:
    """The noise-corrected relative RMS (worker/ruler/accuracy.py) of `x` against `ref`.

    Parameters
    ----------
    x, ref : ndarray, shape (n,)
        A shading and its reference (luminance or one channel), same units.
    noise2 : ndarray, shape (n,)
        Expected squared error from noise alone (the variances of both estimates), subtracted.
    w : ndarray, shape (n,)
        Weights (vertex areas, draw counts, or 1 per pixel).

    Returns
    -------
    float
        ``sqrt(max(0, sum w (x - ref)^2 - sum w noise2) / sum w ref^2)``.
    """
    num = np.sum(w * (x - ref) ** 2) - np.sum(w * noise2)
    return float(np.sqrt(max(0.0, num) / max(np.sum(w * ref * ref), 1e-300)))
