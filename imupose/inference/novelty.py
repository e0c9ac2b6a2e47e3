"""Input novelty: sigma that grows when the sensor input is unlike the data the model was calibrated on.

MC dropout and the aleatoric head barely react to motion the model has never seen (experiment 6: the
unscaled sigma on held-out `run` clips was 0.96x that on seen contents while the error doubled). The input
itself does tell: the Mahalanobis distance of a frame's input vector from the calibration inputs is ~1.7x
larger on unseen motion and correlates with |error| / sigma in-domain too. So the calibrated sigma is

    sigma_cal = s * sigma * max(d, 1) ** alpha,   d = sqrt(z^T P z / D) / median_d,   z = x - mean

with mean and P (shrunk inverse covariance) of the calibration inputs x (D per frame), median_d the median
of the unnormalised distance over them (so d = 1 is a typical frame), and s, alpha fitted on the same
(in-domain, held-out from training) frames: alpha by Gaussian NLL (the shape of the growth with d), then s so
that 68.27% of those frames' errors lie within 1 sigma (`scale_from_ratios`, objective "coverage"; "nll" keeps
the NLL-optimal s, which over-covers when the errors are heavier-tailed than a Gaussian). alpha = 0 is plain
sigma-scaling.
Nothing from unseen content is used: the growth with d is learnt from in-domain variation and extrapolated.

That extrapolation is timid: in-domain, error grows little with d, while on unseen motion even frames at
typical distances are worse. Cross-content calibration (`fit_transfer_alpha`) estimates alpha where the
growth is visible: models trained without one content family each are scored on that family, with s
fitted on their in-domain val; the mean alpha is then fixed (`calibrate(..., alpha=)`) and only s is
fitted for the model in use (`experiments/domain_shift.py --calibration-holdouts`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

ALPHA_GRID = np.round(np.arange(0.0, 3.0001, 0.01), 4)
# How a sigma scale is fitted: "coverage" (the 1-sigma quantile of |err| / sigma) or "nll" (Gaussian NLL).
OBJECTIVES = ("coverage", "nll")
COVERAGE_1SIGMA = 0.6826894921370859  # P(|z| <= 1) of a standard normal, erf(1 / sqrt(2))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InputNovelty:
    """Statistics of the calibration inputs and the fitted exponent.

    mean: (D,) input mean; precision: (D, D) shrunk inverse covariance; median: median unnormalised
    distance over the calibration frames; alpha: exponent of the sigma factor (0 = no novelty term).
    """

    mean: jax.Array
    precision: jax.Array
    median: jax.Array
    alpha: jax.Array

    def to_dict(self) -> dict:
        """JSON-ready lists (float32 precision)."""
        return {"mean": np.asarray(self.mean, np.float32).tolist(),
                "precision": np.asarray(self.precision, np.float32).tolist(),
                "median": float(self.median), "alpha": float(self.alpha)}

    @classmethod
    def from_dict(cls, d: dict) -> InputNovelty:
        mean, precision = np.asarray(d["mean"], np.float32), np.asarray(d["precision"], np.float32)
        if mean.ndim != 1 or precision.shape != (mean.size, mean.size):
            raise ValueError(f"novelty: mean {mean.shape} and precision {precision.shape} do not match")
        return cls(mean, precision, np.float32(d["median"]), np.float32(d["alpha"]))


def _raw_distance(mean, precision, x, xp=jnp):
    z = x - xp.reshape(mean, (1,) * (x.ndim - 1) + (-1,))
    q = xp.einsum("...i,ij,...j->...", z, precision, z)
    return xp.sqrt(xp.maximum(q, 0.0) / mean.shape[-1])


def fit_stats(x, shrinkage: float = 1e-3) -> InputNovelty:
    """Mean, shrunk precision and median distance of calibration inputs (alpha = 0).

    Args:
      x: (N, D) input frames (valid frames only).
      shrinkage: ridge added to the covariance, relative to its mean variance (input components that
        never vary, e.g. a root sensor expressed in its own frame, would make it singular).
    """
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[0] <= x.shape[1]:
        raise ValueError(f"fit_stats: need (N, D) frames with N > D, got {x.shape}")
    mean = x.mean(axis=0)
    cov = np.cov(x - mean, rowvar=False).reshape(x.shape[1], x.shape[1])
    cov += shrinkage * max(np.trace(cov) / cov.shape[0], 1e-12) * np.eye(cov.shape[0])
    precision = np.linalg.inv(cov)
    med = float(np.median(_raw_distance(mean, precision, x, xp=np)))
    return InputNovelty(mean.astype(np.float32), precision.astype(np.float32), np.float32(med), np.float32(0.0))


def distance(nov: InputNovelty, x) -> jax.Array:
    """(...) normalised Mahalanobis distance of (..., D) input frames; 1 = a median calibration frame."""
    x = jnp.asarray(x, jnp.float32)
    return _raw_distance(jnp.asarray(nov.mean), jnp.asarray(nov.precision), x) / jnp.asarray(nov.median)


def factor_from_distance(d, alpha) -> jax.Array:
    """max(d, 1) ** alpha: 1 for typical frames, growing with the distance."""
    return jnp.maximum(jnp.asarray(d, jnp.float32), 1.0) ** jnp.asarray(alpha, jnp.float32)


def factor(nov: InputNovelty, x) -> jax.Array:
    """(...) sigma factor of (..., D) input frames."""
    return factor_from_distance(distance(nov, x), nov.alpha)


def scale_from_ratios(r, objective: str = "coverage") -> float:
    """The scale s for sigma given the ratios r = |err| / sigma (any shape, at least one entry).

    "coverage": the 68.27% quantile of r, so that exactly the nominal 1-sigma fraction of these errors lies
    within s * sigma whatever their tails. "nll": s^2 = mean(r^2), the s minimising the Gaussian NLL
    (sigma-scaling, Laves et al. 2020); with heavy-tailed errors it puts more than 68.27% within 1 sigma
    (a Laplace error measured with its own std: 0.757).
    """
    r = np.abs(np.asarray(r, np.float64)).ravel()
    if r.size == 0:
        raise ValueError("scale_from_ratios: no entries")
    if objective == "coverage":
        return float(np.quantile(r, COVERAGE_1SIGMA))
    if objective == "nll":
        return float(np.sqrt(np.mean(r**2)))
    raise ValueError(f"unknown scale objective {objective!r}; expected one of {OBJECTIVES}")


def _arrays(err, sigma, d, who):
    """err, sigma (N, ...) and d (N,) as float64, their shapes checked."""
    err, sigma, d = (np.asarray(a, np.float64) for a in (err, sigma, d))
    if err.shape != sigma.shape or err.shape[:1] != d.shape:
        raise ValueError(f"{who}: err {err.shape}, sigma {sigma.shape}, d {d.shape} do not match")
    return err, sigma, d


def _check(err, sigma, d, who):
    err, sigma, d = _arrays(err, sigma, d, who)
    q = np.mean((err / sigma) ** 2, axis=tuple(range(1, err.ndim)))  # (N,) mean squared z per frame
    return q, np.log(np.maximum(d, 1.0))


def _mean_sq_z(q, logd, alpha):
    """mean(err^2 / (sigma max(d, 1)^alpha)^2): s^2 of the NLL-optimal scale at this alpha."""
    return np.mean(q * np.exp(-2.0 * alpha * logd))


def scale_for_alpha(err, sigma, d, alpha: float, objective: str = "coverage") -> float:
    """s for a fixed alpha: `scale_from_ratios` of |err| / (sigma max(d, 1)^alpha) ("nll": s^2 = their mean
    square)."""
    err, sigma, d = _arrays(err, sigma, d, "scale_for_alpha")
    f = np.maximum(d, 1.0) ** float(alpha)
    return scale_from_ratios(err / (sigma * f.reshape((-1,) + (1,) * (err.ndim - 1))), objective)


def fit_transfer_alpha(val, unseen, alphas=ALPHA_GRID) -> float:
    """The alpha that best predicts errors on unseen content when s is fitted on in-domain val frames.

    For each alpha, s(alpha) = the NLL-optimal scale on `val`; the choice minimises the Gaussian NLL of the
    `unseen` frames under s(alpha) * sigma * max(d, 1)^alpha. This is how the alpha is then used: s is
    refitted on a model's own val split, alpha comes from models that were shown unseen motion
    (cross-content calibration, `experiments/domain_shift.py --calibration-holdouts`).

    Args:
      val, unseen: (err, sigma, d) triples as in `fit_calibration` (radians; d normalised distances).
    """
    qv, lv = _check(*val, "fit_transfer_alpha (val)")
    qu, lu = _check(*unseen, "fit_transfer_alpha (unseen)")
    best = None
    for a in alphas:
        s2 = _mean_sq_z(qv, lv, a)
        nll = 0.5 * np.log(s2) + a * lu.mean() + 0.5 * _mean_sq_z(qu, lu, a) / s2
        if best is None or nll < best[0]:
            best = (nll, float(a))
    return best[1]


def fit_calibration(err, sigma, d, alphas=ALPHA_GRID, objective: str = "coverage") -> tuple[float, float]:
    """(s, alpha) of err under s * sigma * max(d, 1) ** alpha: alpha minimising the Gaussian NLL, then s by
    `objective` at that alpha (`scale_for_alpha`; "nll": the joint NLL optimum).

    For a fixed alpha the NLL-best s is closed-form (s^2 = mean(err^2 / (sigma f)^2)), so the NLL fit is a
    1-D search over `alphas`: NLL(alpha) = log s(alpha) + mean(log f) + const.

    Args:
      err, sigma: (N, O) errors and unscaled sigmas (radians).
      d: (N,) per-frame normalised distances.
    """
    q, logd = _check(err, sigma, d, "fit_calibration")
    best = None
    for a in alphas:
        s = np.sqrt(_mean_sq_z(q, logd, a))
        nll = np.log(s) + a * logd.mean()
        if best is None or nll < best[0]:
            best = (nll, float(s), float(a))
    if objective == "nll":
        return best[1], best[2]
    return scale_for_alpha(err, sigma, d, best[2], objective), best[2]


def calibrate(x, err, sigma, shrinkage: float = 1e-3, alpha: float | None = None,
              objective: str = "coverage") -> tuple[float, InputNovelty]:
    """Input statistics of (N, D) frames `x` and the (s, alpha) fit on their errors and sigmas
    (`fit_calibration`; s by `objective`, one of `OBJECTIVES`).

    With `alpha` given (e.g. from `fit_transfer_alpha`), only s is fitted (`scale_for_alpha`).
    """
    stats = fit_stats(x, shrinkage)
    d = np.asarray(distance(stats, x))
    if alpha is None:
        s, alpha = fit_calibration(err, sigma, d, objective=objective)
    else:
        s = scale_for_alpha(err, sigma, d, float(alpha), objective)
    return s, dataclasses.replace(stats, alpha=np.float32(alpha))
