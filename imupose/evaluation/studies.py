"""Evaluation studies beyond `evaluate.evaluate_model`: the cross-content estimate of the novelty exponent."""

from __future__ import annotations

import jax
import numpy as np

from imupose.core.errors import InputError
from imupose.evaluation import evaluate, metrics
from imupose.inference import novelty


def transfer_alpha(model, in_domain, unseen, *, mc_samples: int = 20, seed: int = 0) -> dict:
    """One cross-content estimate of the novelty exponent (`novelty.fit_transfer_alpha`).

    `model` was trained without the contents of `unseen`: the input statistics and the scale come from its
    predictions on `in_domain`'s val split, alpha is the one that best predicts its errors on `unseen`'s
    test split. Offline, MC dropout.

    Returns:
      {"alpha", "val_frames", "unseen_frames", "unseen_clips", "distance_median_unseen",
       "coverage_1sigma_unseen" (under that alpha), "coverage_1sigma_unseen_plain" (alpha 0)}.
    """
    if not in_domain.split("val") or not unseen.split("test"):
        raise InputError(f"transfer_alpha: need in-domain val clips ({len(in_domain.split('val'))}) and unseen "
                         f"test clips ({len(unseen.split('test'))})")
    settings = {"mode": "offline", "window": (130, 30), "mc_samples": mc_samples}
    pairs_fn, key = evaluate.default_pairs(seed=seed), jax.random.key(seed)
    val = evaluate.predict_split(model, pairs_fn(model.config, in_domain, "val"), key=jax.random.fold_in(key, 1),
                                 **settings)
    un = evaluate.predict_split(model, pairs_fn(model.config, unseen, "test"), key=jax.random.fold_in(key, 3),
                                **settings)
    stats = novelty.fit_stats(np.concatenate(val.x))
    v, u = evaluate.novelty_triple(val, stats), evaluate.novelty_triple(un, stats)
    alpha = novelty.fit_transfer_alpha(v, u)

    def coverage(a):
        f = np.asarray(novelty.factor_from_distance(u[2], a))[:, None]
        return metrics.coverage(u[0], novelty.scale_for_alpha(*v, a) * u[1] * f)

    return {"alpha": alpha, "val_frames": len(v[2]), "unseen_frames": len(u[2]),
            "unseen_clips": len(un.names), "distance_median_unseen": float(np.median(u[2])),
            "coverage_1sigma_unseen": coverage(alpha), "coverage_1sigma_unseen_plain": coverage(0.0)}
