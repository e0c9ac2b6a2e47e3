"""Uncertainty-aware offline smoothing: a Rauch-Tung-Striebel smoother on the exp-map components of a prediction."""

from __future__ import annotations

import numpy as np

# Spectral density of the white-noise acceleration of the constant-velocity model, rad^2/s^3 per exp-map
# component: how fast a joint angle may change its velocity (see `rts_smooth`). Measured with the shipped paper6
# on 20 ds2 test clips at 60 Hz, MC M=20 (experiments/smoothing.py, docs/smoothing.md): 20000 is the smallest of
# 1280 / 5000 / 20000 / 80000 with MPJAE no worse in any group and the posterior sigma's stored 1-sigma coverage
# in 0.65-0.71 (0.686; smaller values over-smooth: jerk below the truth's, posterior sigma too small).
DEFAULT_ACCEL_PSD = 20000.0


def rts_smooth(y, sigma, fps: float, *, accel_psd: float = DEFAULT_ACCEL_PSD) -> tuple[np.ndarray, np.ndarray]:
    """Smooths each component of a sequence with its own per-frame measurement noise.

    Model per component: state (angle, angular velocity), constant velocity with white-noise acceleration of
    spectral density q = `accel_psd`, F = [[1, dt], [0, 1]], Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]; measurement
    y_t = angle_t + noise with std sigma_t (the prediction's own sigma). A Kalman filter forward, then the
    Rauch-Tung-Striebel backward pass; the result is the posterior mean and std of the angle at every frame.
    A frame with a large sigma is pulled toward its neighbours, a confident one is kept; a constant sequence
    stays constant. All in float64.

    Args:
      y: (T, C) measurements (radians: exp-map components).
      sigma: (T, C) their std (radians, > 0).
      fps: frame rate (Hz).
      accel_psd: q in rad^2 / s^3 (larger: follows the measurements more closely).

    Returns:
      (mean (T, C), posterior std (T, C)), float64.

    References:
      Rauch, Tung & Striebel 1965; Bar-Shalom, Li & Kirubarajan 2001, sec. 6.2 (white-noise acceleration).
    """
    y = np.asarray(y, np.float64)
    r = np.square(np.maximum(np.asarray(sigma, np.float64), 1e-9))
    if y.ndim != 2 or r.shape != y.shape:
        raise ValueError(f"rts_smooth: y and sigma must both be (T, C), got {y.shape} and {r.shape}")
    T, C = y.shape
    dt = 1.0 / float(fps)
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = accel_psd * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    # Filter: states (T, C, 2), covariances (T, C, 2, 2); the first velocity is unknown (wide prior).
    xf = np.zeros((T, C, 2))
    Pf = np.zeros((T, C, 2, 2))
    xp = np.zeros((T, C, 2))
    Pp = np.zeros((T, C, 2, 2))
    x = np.stack([y[0], np.zeros(C)], -1)
    P = np.zeros((C, 2, 2))
    P[:, 0, 0], P[:, 1, 1] = 1e6, 1e2
    for t in range(T):
        if t:
            x = x @ F.T
            P = F @ P @ F.T + Q
        xp[t], Pp[t] = x, P
        s = P[:, 0, 0] + r[t]  # innovation variance, H = [1, 0]
        k = P[:, :, 0] / s[:, None]  # (C, 2) gain
        x = x + k * (y[t] - x[:, 0])[:, None]
        P = P - k[:, :, None] * P[:, None, 0, :]
        xf[t], Pf[t] = x, P
    # Smoother (backward).
    xs, Ps = xf.copy(), Pf.copy()
    for t in range(T - 2, -1, -1):
        G = Pf[t] @ F.T @ np.linalg.inv(Pp[t + 1])  # (C, 2, 2)
        xs[t] = xf[t] + np.einsum("cij,cj->ci", G, xs[t + 1] - xp[t + 1])
        Ps[t] = Pf[t] + G @ (Ps[t + 1] - Pp[t + 1]) @ np.swapaxes(G, -1, -2)
    return xs[..., 0], np.sqrt(np.maximum(Ps[..., 0, 0], 0.0))


def smooth_parts(sigma, sigma_post, *parts):
    """The parts of a sigma (epistemic, aleatoric, unscaled ...) scaled by the smoother's sigma_post / sigma, so
    that they keep their share of the total."""
    ratio = np.asarray(sigma_post, np.float64) / np.maximum(np.asarray(sigma, np.float64), 1e-12)
    return tuple(None if p is None else (np.asarray(p, np.float64) * ratio).astype(np.float32) for p in parts)
