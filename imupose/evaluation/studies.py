"""Evaluation on bank objects (views, subsets, custom sensor pipelines) and deep ensembles, for experiments."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import jax
import numpy as np

from imupose.evaluation import evaluate, metrics
from imupose.geometry import rate
from imupose.inference import mc_dropout as infer, novelty
from imupose.core.errors import InputError

# pairs_fn(config, bank, split) -> iterable of (Batch, data.EvalBatch)
PairsFn = Callable


def default_pairs(*, fps: float | None = None, perturb: str = "none", seed: int = 0,
                  convert: bool = True) -> PairsFn:
    """Clean (or `perturb`ed) whole clips at `fps` via `data.make_eval_batches`; with `convert`, the inputs at
    the model's rate (`config.data.fps`) when it differs (`evaluate.predict_split` converts the outputs back)."""
    from imupose.data import pipeline as data

    return lambda cfg, bank, split: data.make_eval_batches(cfg, bank, split, fps=fps, perturb=perturb, seed=seed,
                                                           model_fps=cfg.data.fps if convert else None)


def predict_split_ensemble(models: Sequence, pairs) -> evaluate.Sequences:
    """Deep-ensemble prediction: each member deterministic (dropout off), combined like MC samples.

    The members' means and aleatoric sigmas are stacked on a leading axis and reduced with
    `infer.combine_mc` (eq. 7-8 with members in place of dropout masks): the epistemic part is the
    spread of the members' means (Lakshminarayanan et al. 2017).

    Args:
      models: LoadedModels with equal data configs.
      pairs: (Batch, EvalBatch) pairs.
    """
    out = evaluate.Sequences([], [], [], [], [], [], [], [])
    for batch, ev in pairs:
        x, y, mask = (np.asarray(a) for a in (batch.x, batch.y, batch.mask))
        preds = [infer.predict_offline(m, x, mask, num_samples=1, sigma_scale=1.0) for m in models]
        means = np.stack([np.asarray(p.mean) for p in preds])
        sigmas = np.stack([np.asarray(p.sigma) for p in preds])
        parts = [np.asarray(a) for a in infer.combine_mc(means, sigmas)]
        lengths = mask.sum(axis=1).astype(int)[: len(ev.names)]
        for b, n in enumerate(lengths):
            out.names.append(ev.names[b])
            for lst, a in zip(out[1:5], parts):
                lst.append(a[b, :n])
            out.y.append(y[b, :n])
            out.rot.append(np.asarray(ev.rot)[b, :n])
            out.x.append(x[b, :n])
    return out


def _is_ensemble(model) -> bool:
    # LoadedModel is a NamedTuple: a tuple, but one model.
    return isinstance(model, (list, tuple)) and not hasattr(model, "config")


def _predict(model, pairs, *, mode, window, mc_samples, key, fps=None) -> evaluate.Sequences:
    if _is_ensemble(model):
        if mode != "offline":
            raise ValueError("ensembles are evaluated offline only")
        return predict_split_ensemble(model, pairs)
    from imupose.core import progress

    bar = progress.bar(None, f"{mode} prediction", unit="clip")  # a terminal only: the demo, the studies
    try:
        return evaluate.predict_split(model, pairs, mode=mode, window=window, mc_samples=mc_samples, key=key,
                                      fps=fps, bar=bar)
    finally:
        progress.close(bar)


def evaluate_model(model, bank, split: str = "test", *, val_bank=None, mode: str = "offline",
                   window=None, mc_samples: int = 20, fps: float | None = None, perturb: str = "none",
                   seed: int = 0, pairs_fn: PairsFn | None = None, sigma_scale: float | None = None,
                   fit_scale: bool = True, novelty: bool = False, novelty_alpha: float | None = None,
                   cross_alpha: float | None = None, plots=None, smooth: bool = False) -> tuple[dict, evaluate.Sequences]:
    """`evaluate.run_evaluate` for bank objects: metrics of a model (or an ensemble) on one split.

    The sigma scale is `sigma_scale` when given, else fitted (`metrics.fit_sigma_scale`) on the val
    split of `val_bank` (default `bank`) with the same settings, else 1.0 (`fit_scale=False` or no val).

    Args:
      model: a `checkpoint.LoadedModel`, or a list of them (a deep ensemble, offline only).
      bank: a `Bank`, `MemoryBank` or `subsets.BankView`.
      split: the split to evaluate.
      val_bank: where the val split for the sigma scale comes from.
      mode, window, mc_samples, fps, perturb, seed: as in `evaluate.run_evaluate`.
      pairs_fn: builds the (Batch, EvalBatch) pairs (default: `default_pairs(fps, perturb, seed)`), e.g.
        `perturb.make_eval_batches` for other bodies.
      novelty: also fit the input-novelty calibration (`novelty.calibrate`: input statistics and the
        joint (s, alpha) fit) on the same val predictions and report the test uncertainty under it in
        result["novelty"] (accuracy is unchanged by it).
      novelty_alpha: fix the novelty exponent (e.g. a cross-content `novelty.fit_transfer_alpha`) and fit
        only the scale.
      cross_alpha: with `novelty`, also report the calibration with this fixed exponent (scale fitted) in
        result["novelty_cross"], from the same val and test predictions.
      plots: write the evaluation PNGs into this folder.
      smooth: score the predictions (val and this split) smoothed as `imupose predict --smooth` does
        (`evaluate.smooth_sequences`; one model, exp-map outputs).

    Returns:
      (result dict as `evaluate.compute_metrics` plus "unscaled", sigma_scale, sigma_scale_source,
      predict_seconds and the settings, the predicted `evaluate.Sequences`).
    """
    first = model[0] if _is_ensemble(model) else model
    cfg = first.config
    # The default pairs convert to the model's rate (outputs converted back); ensembles and a given pairs_fn are
    # fed at the sensors' rate as they are.
    convert = pairs_fn is None and not _is_ensemble(model)
    pairs_fn = pairs_fn or default_pairs(fps=fps, perturb=perturb, seed=seed, convert=convert)
    key = jax.random.key(seed)
    if window is None:
        window = rate.window_frames(rate.ONLINE_WINDOW_S, cfg.data.fps)
    settings = {"mode": mode, "window": tuple(window), "mc_samples": mc_samples,
                "fps": float(fps or bank.fps) if convert else None}
    source, val = "given", None
    vb = val_bank if val_bank is not None else bank
    if (sigma_scale is None and fit_scale or novelty) and vb.split("val"):
        val = _predict(model, pairs_fn(cfg, vb, "val"), key=jax.random.fold_in(key, 1), **settings)
        val = evaluate.smooth_sequences(val, model, float(fps or vb.fps)) if smooth else val
    if sigma_scale is None:
        if fit_scale and val is not None:
            sigma_scale, source = metrics.fit_sigma_scale(*evaluate.sequence_errors(val)), "fitted on val"
        else:
            sigma_scale, source = 1.0, "none"
    t0 = time.perf_counter()
    seqs = _predict(model, pairs_fn(cfg, bank, split), key=jax.random.fold_in(key, 2), **settings)
    seqs = evaluate.smooth_sequences(seqs, model, float(fps or bank.fps)) if smooth else seqs
    seconds = time.perf_counter() - t0
    sensor_fps = float(fps or bank.fps)
    res = evaluate.compute_metrics(seqs, output_kind=cfg.data.output_kind, fps=sensor_fps, sigma_scale=sigma_scale)
    res["unscaled"] = metrics.uncertainty_metrics(*evaluate.sequence_errors(seqs))
    res["sigma_unscaled_mean_deg"] = float(np.degrees(evaluate.sequence_errors(seqs)[1].mean()))
    res.update(split=split, mode=mode, window=list(window) if mode == "online" else None,
               mc_samples=int(mc_samples) if not _is_ensemble(model) else None,
               ensemble_size=len(model) if _is_ensemble(model) else None,
               fps=sensor_fps, perturb=perturb, seed=int(seed), config=cfg.name, sigma_scale=float(sigma_scale),
               sigma_scale_source=source, predict_seconds=seconds, smooth=bool(smooth))
    # The sigma `imupose predict` outputs (the model's stored calibration); ensembles have none.
    res["stored"] = None if _is_ensemble(model) else evaluate.stored_metrics(seqs, model)
    if novelty and val is not None:
        res["novelty"] = evaluate.novelty_metrics(*evaluate.fit_novelty(val, novelty_alpha), seqs)
        if cross_alpha is not None:
            res["novelty_cross"] = evaluate.novelty_metrics(*evaluate.fit_novelty(val, cross_alpha), seqs)
    if plots:
        res["plots"] = [str(p) for p in evaluate.write_plots(plots, seqs, res, output_kind=cfg.data.output_kind,
                                                             fps=sensor_fps, sigma_scale=sigma_scale)]
    return res, seqs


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
    pairs_fn, key = default_pairs(seed=seed), jax.random.key(seed)
    val = _predict(model, pairs_fn(model.config, in_domain, "val"), key=jax.random.fold_in(key, 1), **settings)
    un = _predict(model, pairs_fn(model.config, unseen, "test"), key=jax.random.fold_in(key, 3), **settings)
    stats = novelty.fit_stats(np.concatenate(val.x))
    v, u = evaluate.novelty_triple(val, stats), evaluate.novelty_triple(un, stats)
    alpha = novelty.fit_transfer_alpha(v, u)

    def coverage(a):
        f = np.asarray(novelty.factor_from_distance(u[2], a))[:, None]
        return metrics.coverage(u[0], novelty.scale_for_alpha(*v, a) * u[1] * f)

    return {"alpha": alpha, "val_frames": len(v[2]), "unseen_frames": len(u[2]),
            "unseen_clips": len(un.names), "distance_median_unseen": float(np.median(u[2])),
            "coverage_1sigma_unseen": coverage(alpha), "coverage_1sigma_unseen_plain": coverage(0.0)}
