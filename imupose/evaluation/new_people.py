"""Sigma for a new person: a calibration fitted on people the model never trained on, measured without fitting on
the person it is measured on (leave-one-person-out cross-fitting; docs/model_quality.md, issue 32).

The calibrated sigma of component c of joint j at a frame with input distance d (`inference.novelty`, measured from
the model's own in-domain calibration inputs) is

    sigma_cal = s * g_j * max(d, 1) ** alpha * sigma

with alpha fitted by Gaussian NLL on the held-out people's frames, s so that 68.27% of their errors lie within
1 sigma, and (optionally) per-joint factors g_j, each the 68.27% quantile of that joint's |err| / (s f sigma), so
that every joint reaches the nominal coverage on the fitting frames, not only their pool.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping

import numpy as np

from imupose.core import smpl
from imupose.evaluation import metrics
from imupose.inference import novelty

_CMU_SUBJECT = re.compile(r"^(\d+)_\d+")


def person_of(name: str) -> str:
    """A clip's person where its name tells: CMU takes `NN_MM*.bvh` -> "cmu-NN"; else its file's folder name."""
    base = os.path.basename(name.rpartition(":")[2] or name)
    m = _CMU_SUBJECT.match(base)
    return f"cmu-{int(m.group(1))}" if m else os.path.basename(os.path.dirname(name.rpartition(":")[2] or name))


def _factor(d: np.ndarray, alpha: float) -> np.ndarray:
    return np.maximum(np.asarray(d, np.float64), 1.0)[:, None] ** float(alpha)


IN_DOMAIN_TARGET = 0.75  # the in-domain 1-sigma coverage aimed at by `fit(in_domain=...)`: mid-band of 0.65-0.85


def fit(err: np.ndarray, sigma: np.ndarray, d: np.ndarray, *, per_joint: bool = True,
        alpha: float | None = None, in_domain: tuple | None = None,
        in_domain_target: float = IN_DOMAIN_TARGET) -> dict:
    """{"scale", "alpha", "joint_scales" ((15,) list, or None)} fitted on (N, O) errors and unscaled sigmas and
    (N,) distances of new people (module docstring); `alpha` fixes the exponent.

    in_domain: (err, sigma, d) of in-domain frames held out from training (val clips): the exponent is then the one
    of `novelty.ALPHA_GRID` at which the calibration, its scale (and joint factors) fitted for the nominal coverage
    on the new people, covers `in_domain_target` of the in-domain errors, so that sigma is nominal for new people
    and stays near that coverage (not far above) for the people the model knows. A larger exponent widens sigma
    more where the input is unfamiliar and less where it is typical.
    """
    if in_domain is not None and alpha is None:
        best = None
        for a in novelty.ALPHA_GRID[::5]:
            cal = fit(err, sigma, d, per_joint=per_joint, alpha=float(a))
            c = metrics.coverage(in_domain[0], apply(cal, in_domain[1], in_domain[2]), 1.0)
            if best is None or abs(c - in_domain_target) < best[0]:
                best = (abs(c - in_domain_target), cal)
        return best[1]
    if alpha is None:
        s, alpha = novelty.fit_calibration(err, sigma, d)
    else:
        s = novelty.scale_for_alpha(err, sigma, d, alpha)
    g = None
    if per_joint:
        r = np.abs(err) / (s * _factor(d, alpha) * sigma)
        r = r.reshape(len(r), smpl.NUM_PREDICTED, -1)
        g = [novelty.scale_from_ratios(r[:, j]) for j in range(smpl.NUM_PREDICTED)]
    return {"scale": float(s), "alpha": float(alpha), "joint_scales": g}


def apply(cal: Mapping, sigma: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(N, O) calibrated sigma (module docstring) of (N, O) unscaled sigma and (N,) distances."""
    out = float(cal["scale"]) * _factor(d, cal["alpha"]) * np.asarray(sigma, np.float64)
    if cal.get("joint_scales") is not None:
        g = np.repeat(np.asarray(cal["joint_scales"], np.float64), out.shape[1] // smpl.NUM_PREDICTED)
        out = out * g
    return out


def scores(err: np.ndarray, sig: np.ndarray) -> dict:
    """1- and 2-sigma coverage, pooled and per joint ({joint name: coverage}), and the mean sigma in degrees."""
    per = metrics.coverage_per_joint(err, sig)
    names = [smpl.JOINT_NAMES[j] for j in smpl.PREDICTED_JOINTS]
    return {"coverage_1sigma": metrics.coverage(err, sig, 1.0), "coverage_2sigma": metrics.coverage(err, sig, 2.0),
            "coverage_1sigma_per_joint": dict(zip(names, map(float, per))),
            "worst_joint_coverage": float(per.min()), "sigma_mean_deg": float(np.degrees(sig.mean())),
            "frames": int(len(err))}


def cross_fit(people: Mapping[str, tuple], *, per_joint: bool = True, alpha: float | None = None,
              in_domain: tuple | None = None) -> dict:
    """Leave-one-person-out: for each person, the calibration fitted on the others, scored on them.

    Args:
      people: {person: (err (N, O), unscaled sigma (N, O), d (N,))}, at least two people.
      per_joint, alpha, in_domain: as in `fit`.

    Returns:
      {"per_person": {person: scores and the calibration used}, "pooled": scores over all people's frames, each
      scored with the calibration fitted without them}.
    """
    if len(people) < 2:
        raise ValueError("cross_fit: needs at least two people")
    per, errs, sigs = {}, [], []
    for p, (err, sigma, d) in people.items():
        rest = [people[q] for q in people if q != p]
        cal = fit(*(np.concatenate([r[i] for r in rest]) for i in range(3)), per_joint=per_joint, alpha=alpha,
                  in_domain=in_domain)
        sig = apply(cal, sigma, d)
        per[p] = {**scores(err, sig), "calibration": cal}
        errs.append(err)
        sigs.append(sig)
    return {"per_person": per, "pooled": scores(np.concatenate(errs), np.concatenate(sigs))}
