"""Per-frame confidence from the calibrated sigma, the same for files (`imupose predict`) and streams."""

from __future__ import annotations

import numpy as np

# Per-frame confidence = exp(-rms(sigma) / CONFIDENCE_SIGMA_REF): 1 with no uncertainty, 1/e when the
# root-mean-square sigma over the 45 exp-map components equals this (10 degrees).
CONFIDENCE_SIGMA_REF = float(np.radians(10.0))


def confidence(sigma) -> np.ndarray:
    """(T,) per-frame confidence from (T, ...) sigmas in radians: exp(-rms(sigma) / 10 deg)."""
    s = np.asarray(sigma, np.float64).reshape(np.shape(sigma)[0], -1)
    return np.exp(-np.sqrt(np.mean(s**2, axis=1)) / CONFIDENCE_SIGMA_REF)
