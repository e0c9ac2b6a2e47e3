"""Pose accuracy and uncertainty-calibration metrics (pure, masked, NumPy float64 reductions)."""

from __future__ import annotations

import numpy as np
import scipy.special
import scipy.stats

from imupose.geometry import rotations, skeleton
from imupose.inference import novelty

# TransPose/PIP "SIP" joints: L/R hip and L/R shoulder (SMPL indices).
SIP_JOINTS = (1, 2, 16, 17)
# Confidence levels for the reliability curve and ECE.
ECE_LEVELS = tuple(np.round(np.linspace(0.05, 0.95, 19), 2))
_UNPREDICTED = tuple(j for j in range(skeleton.NUM_JOINTS) if j not in skeleton.PREDICTED_JOINTS)


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _weights(mask, shape: tuple[int, ...]) -> np.ndarray:
    """The (...,) frame mask broadcast over the trailing dims of `shape` (all ones when None)."""
    if mask is None:
        return np.ones(shape, np.float64)
    m = _np(mask)
    if m.shape != shape[: m.ndim]:
        raise ValueError(f"mask {m.shape} does not match the leading dims of {shape}")
    return np.broadcast_to(m.reshape(m.shape + (1,) * (len(shape) - m.ndim)), shape)


def _masked_mean(x, mask, axis=None) -> np.ndarray:
    x = _np(x)
    w = _weights(mask, x.shape)
    den = w.sum(axis=axis)
    return (x * w).sum(axis=axis) / np.maximum(den, 1e-12)


def _valid(mask, *arrays) -> list[np.ndarray]:
    """Flattens arrays to 1-D over the valid (mask > 0) entries."""
    shape = np.shape(arrays[0])
    keep = _weights(mask, shape) > 0
    return [_np(a)[keep] for a in arrays]


def geodesic_deg(R_a, R_b) -> np.ndarray:
    """Geodesic angle between rotations, in degrees.

    Args:
      R_a, R_b: (..., 3, 3) rotation matrices.

    Returns:
      (...,) float64 angle of R_a^T R_b in [0, 180].
    """
    return np.degrees(_np(rotations.geodesic_angle(np.asarray(R_a), np.asarray(R_b))))


def _group_summary(per_joint_frames: np.ndarray, mask) -> dict:
    """Reduces (..., 15) per-frame joint errors to group means and a per-joint dict."""
    per_joint = _masked_mean(per_joint_frames, mask, axis=tuple(range(per_joint_frames.ndim - 1)))
    out = {name: float(per_joint[list(pos)].mean()) for name, pos in skeleton.group_positions().items()}
    out["all"] = float(per_joint.mean())
    out["per_joint"] = {
        skeleton.JOINT_NAMES[j]: float(e) for j, e in zip(skeleton.PREDICTED_JOINTS, per_joint)
    }
    return out


def mpjae(pred_R, true_R, mask=None) -> dict:
    """Mean per-joint angle error (geodesic, degrees) per MPJAE group (paper, Table 1).

    Each joint's error is averaged over the valid frames; a group is the mean of its joints.

    Args:
      pred_R, true_R: (..., 15, 3, 3) local rotations of `skeleton.PREDICTED_JOINTS`.
      mask: (...,) frame mask (1 = valid), or None.

    Returns:
      {"distal", "tracking", "other", "all": float, "per_joint": {joint name: float}}.
    """
    if np.shape(pred_R)[-3:] != (15, 3, 3) or np.shape(pred_R) != np.shape(true_R):
        raise ValueError(f"expected (..., 15, 3, 3) pairs, got {np.shape(pred_R)} and {np.shape(true_R)}")
    return _group_summary(geodesic_deg(pred_R, true_R), mask)


def mpjae_component_deg(pred, true, mask=None) -> dict:
    """Mean absolute exp-map component error (degrees), the other reading of "MPJAE".

    Args:
      pred, true: (..., 15, 3) exp maps (radians), or (..., 15, 3, 3) rotations (mapped with
        `rotations.so3_log`, angles in [0, pi]).
      mask: (...,) frame mask, or None.

    Returns:
      the same dict as `mpjae`.
    """
    if np.shape(pred)[-2:] == (3, 3) and np.ndim(pred) >= 3 and np.shape(pred)[-3] == skeleton.NUM_PREDICTED:
        pred, true = rotations.so3_log(np.asarray(pred)), rotations.so3_log(np.asarray(true))
    if np.shape(pred)[-2:] != (15, 3) or np.shape(pred) != np.shape(true):
        raise ValueError(f"expected (..., 15, 3) pairs, got {np.shape(pred)} and {np.shape(true)}")
    err = np.degrees(np.abs(_np(pred) - _np(true))).mean(axis=-1)
    return _group_summary(err, mask)


def _reduced_global(local24) -> np.ndarray:
    """Global rotations with the root and the 9 unpredicted joints set to identity (TransPose)."""
    R = np.array(local24, dtype=np.float32)
    R[..., (0,) + _UNPREDICTED, :, :] = np.eye(3, dtype=np.float32)
    return np.asarray(skeleton.forward_kinematics(R)[0])


def global_angle_deg(pred24, true24, mask=None) -> dict:
    """Global joint-orientation errors in the TransPose/PIP convention, degrees.

    Both poses get the root and the 9 unpredicted joints set to identity, then forward
    kinematics; the error is the geodesic angle between global orientations.

    Args:
      pred24, true24: (..., 24, 3, 3) SMPL local rotations.
      mask: (...,) frame mask, or None.

    Returns:
      {"global_angle": mean over all 24 joints, "sip": mean over hips and shoulders (SIP_JOINTS)}.
    """
    if np.shape(pred24)[-3:] != (24, 3, 3) or np.shape(pred24) != np.shape(true24):
        raise ValueError(f"expected (..., 24, 3, 3) pairs, got {np.shape(pred24)} and {np.shape(true24)}")
    err = geodesic_deg(_reduced_global(pred24), _reduced_global(true24))  # (..., 24)
    per_joint = _masked_mean(err, mask, axis=tuple(range(err.ndim - 1)))
    return {"global_angle": float(per_joint.mean()), "sip": float(per_joint[list(SIP_JOINTS)].mean())}


def jerk(angles, fps: float, mask=None) -> float:
    """Mean absolute third time derivative of joint angles, in degrees/s^3.

    Finite differences `diff(x, 3) * fps^3`; a difference counts only where all four frames it
    spans are valid.

    Args:
      angles: (..., T, C) joint angles in radians (e.g. the 45 exp-map components).
      fps: frame rate (Hz).
      mask: (..., T) frame mask, or None.

    Returns:
      the mean over valid frames and components (0.0 when no sequence has 4 valid frames).
    """
    a = _np(angles)
    if a.ndim < 2:
        raise ValueError(f"angles must be (..., T, C), got {a.shape}")
    m = np.ones(a.shape[:-1]) if mask is None else _np(mask)
    d3 = np.abs(np.diff(a, n=3, axis=-2)) * fps**3
    if d3.shape[-2] == 0:
        return 0.0
    m3 = m[..., :-3] * m[..., 1:-2] * m[..., 2:-1] * m[..., 3:]
    if m3.sum() == 0:
        return 0.0
    return float(np.degrees(_masked_mean(d3, m3)))


def coverage(err, sigma, k: float = 1.0, mask=None) -> float:
    """Fraction of components with |err| <= k sigma (0.683 at k=1 if calibrated).

    Args:
      err: (..., C) prediction - truth; sigma: (..., C) predicted std (same units).
      k: interval half-width in sigmas.
      mask: leading-dims frame mask, or None.
    """
    e, s = _valid(mask, err, sigma)
    return float(np.mean(np.abs(e) <= k * s))


def coverage_per_joint(err, sigma, k: float = 1.0, joints: int = 15) -> np.ndarray:
    """(joints,) each joint's own coverage: the fraction of its components (all of its output columns, over all
    frames) with |err| <= k sigma. err, sigma: (N, joints * C) in the same units."""
    e = np.abs(np.asarray(err, np.float64)).reshape(len(err), joints, -1)
    s = np.asarray(sigma, np.float64).reshape(len(sigma), joints, -1)
    return np.mean(e <= k * s, axis=(0, 2))


def gaussian_nll(err, sigma, mask=None) -> float:
    """Mean Gaussian negative log-likelihood per component, in nats.

    0.5 * log(2 pi sigma^2) + 0.5 * err^2 / sigma^2 (the full density, with the constant;
    the paper's eq. 6 loss is twice this minus log 2 pi, summed instead of averaged).
    """
    e, s = _valid(mask, err, sigma)
    return float(np.mean(0.5 * np.log(2 * np.pi * s**2) + 0.5 * (e / s) ** 2))


def reliability(err, sigma, mask=None, levels=ECE_LEVELS) -> tuple[np.ndarray, np.ndarray]:
    """Observed vs nominal coverage of central Gaussian intervals.

    For confidence p the interval is +-z sigma with z = Phi^-1((1 + p) / 2).

    Returns:
      (levels (L,), observed (L,)) fractions.
    """
    e, s = _valid(mask, err, sigma)
    lv = np.asarray(levels, np.float64)
    z = scipy.special.ndtri((1.0 + lv) / 2.0)
    ratio = np.abs(e) / s
    observed = np.array([np.mean(ratio <= zi) for zi in z])
    return lv, observed


def ece(err, sigma, mask=None, levels=ECE_LEVELS) -> float:
    """Expected calibration error: mean |observed - nominal| coverage over `levels` (0 = calibrated)."""
    lv, obs = reliability(err, sigma, mask, levels)
    return float(np.mean(np.abs(obs - lv)))


def spearman(sigma, abs_err, mask=None) -> float:
    """Spearman rank correlation between predicted sigma and absolute error (ties averaged)."""
    s, e = _valid(mask, sigma, abs_err)
    if s.size < 2:
        return float("nan")
    return float(scipy.stats.spearmanr(s, np.abs(e)).statistic)


def sparsification_curves(sigma, abs_err, mask=None, num_fractions: int = 20):
    """Sparsification curves (Ilg et al. 2018): mean error after dropping the most uncertain.

    Args:
      sigma, abs_err: (..., C); mask: leading-dims frame mask, or None.
      num_fractions: removed fractions 0, 1/n, ..., (n-1)/n.

    Returns:
      (fractions (n,), by_sigma (n,), oracle (n,)): mean |err| of what remains when the fraction
      with the largest sigma (resp. largest error, the oracle) is removed.
    """
    s, e = _valid(mask, sigma, abs_err)
    e = np.abs(e)
    n = e.size
    frac = np.arange(num_fractions) / num_fractions
    keep = np.maximum(n - np.floor(frac * n).astype(np.int64), 1)

    def curve(order):
        c = np.cumsum(e[order])
        return c[keep - 1] / keep

    return frac, curve(np.argsort(s, kind="stable")), curve(np.argsort(e, kind="stable"))


def ause(sigma, abs_err, mask=None, num_fractions: int = 20) -> float:
    """Area under the sparsification error curve (by-sigma minus oracle), in the error's units.

    0 when sigma orders the errors exactly as the errors themselves; the removed fraction runs
    over [0, 1 - 1/num_fractions] (trapezoidal rule).
    """
    frac, by_sigma, oracle = sparsification_curves(sigma, abs_err, mask, num_fractions)
    d = by_sigma - oracle
    if d.size < 2:
        return 0.0
    return float(np.sum((d[1:] + d[:-1]) * np.diff(frac)) / 2.0)


def fit_sigma_scale(err, sigma, mask=None, objective: str = "coverage") -> float:
    """The scalar s for s * sigma (sigma-scaling), by `novelty.scale_from_ratios` of |err| / sigma.

    objective "coverage" (default): the 68.27% quantile, so that the 1-sigma coverage of these errors is the
    nominal one whatever their tails. "nll": the s minimising the Gaussian NLL, d/ds [log s + err^2 / (2 s^2
    sigma^2)] = 0, s^2 = mean(err^2 / sigma^2) (Laves et al. 2020, "Well-calibrated regression uncertainty in
    medical imaging"); it over-covers at 1 sigma when the errors are heavier-tailed than a Gaussian.
    """
    e, s = _valid(mask, err, sigma)
    if e.size == 0:
        raise ValueError("fit_sigma_scale: no valid entries")
    return novelty.scale_from_ratios(e / s, objective)


def uncertainty_metrics(err, sigma, mask=None) -> dict:
    """All calibration metrics of one prediction (err and sigma in radians; AUSE in degrees)."""
    return {
        "coverage_1sigma": coverage(err, sigma, 1.0, mask),
        "coverage_2sigma": coverage(err, sigma, 2.0, mask),
        "nll": gaussian_nll(err, sigma, mask),
        "ece": ece(err, sigma, mask),
        "spearman_sigma_error": spearman(sigma, np.abs(_np(err)), mask),
        "ause": ause(sigma, np.degrees(np.abs(_np(err))), mask),
    }
