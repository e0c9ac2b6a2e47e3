"""The one evaluation pipeline (`evaluate_model`, behind `imupose evaluate`, the demo and the experiments): predictions
over a bank split, accuracy and uncertainty metrics, sigma-scaling and the input-novelty calibration."""

from __future__ import annotations

import math
import pathlib
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import numpy as np

from imupose.core import fileio, progress
from imupose.core.errors import InputError
from imupose.data import bank as bank_lib, pipeline as data_lib, subsets
from imupose.data import splits as splits_lib
from imupose.evaluation import metrics
from imupose.evaluation import plots as viz
from imupose.geometry import features, rate, rotations, skeleton
from imupose.inference import loading, novelty, rates, smoothing, strided
from imupose.inference import mc_dropout as infer
from imupose.training import checkpoint as ckpt_lib
from imupose.training import clip_record, parallel

# Joints shown in the sigma-band plot (paper, Figs. 7-10 show limbs and head).
PLOT_JOINTS = ("left_shoulder", "right_elbow", "left_knee", "head")
PLOT_SECONDS = 10.0


class Sequences(NamedTuple):
    """Per-sequence predictions of one split (lists of (T_i, ...) numpy arrays)."""

    names: list
    mean: list  # (T, O) predicted targets
    sigma: list  # (T, O) unscaled total sigma
    sigma_epistemic: list  # (T, O) unscaled
    sigma_aleatoric: list  # (T, O) unscaled
    y: list  # (T, O) true targets
    rot: list  # (T, 24, 3, 3) true local rotations
    x: list  # (T, D) model inputs (for the input-novelty calibration, `imupose.inference.novelty`)


# pairs_fn(config, bank, split) -> iterable of (Batch, pipeline.EvalBatch)
PairsFn = Callable


def default_pairs(*, fps: float | None = None, perturb: str = "none", seed: int = 0,
                  convert: bool = True) -> PairsFn:
    """Clean (or `perturb`ed) whole clips at `fps` via `pipeline.make_eval_batches`; with `convert`, the inputs
    at the model's rate (`config.data.fps`) when it differs (`predict_split(fps=)` converts the outputs back)."""
    return lambda cfg, bank, split: data_lib.make_eval_batches(cfg, bank, split, fps=fps, perturb=perturb, seed=seed,
                                                               model_fps=cfg.data.fps if convert else None)


def is_ensemble(model) -> bool:
    """A list of models (a deep ensemble); a LoadedModel is a NamedTuple, a tuple, but one model."""
    return isinstance(model, (list, tuple)) and not hasattr(model, "config")


def _ensemble_prediction(models: Sequence, x, mask) -> infer.Prediction:
    """Deep ensemble: each member deterministic (dropout off), combined like MC samples (`infer.combine_mc`:
    eq. 7-8 with members in place of dropout masks; the epistemic part is the spread of the members' means,
    Lakshminarayanan et al. 2017). (B, T, O) arrays, unscaled."""
    preds = [infer.predict_offline(m, x, mask, num_samples=1, sigma_scale=1.0) for m in models]
    means = np.stack([np.asarray(p.mean) for p in preds])
    sigmas = np.stack([np.asarray(p.sigma) for p in preds])
    mean, total, epi, ale = (np.asarray(a) for a in infer.combine_mc(means, sigmas))
    return infer.Prediction(mean, total, epi, ale, total, 1.0)


def predict_split(model, pairs, *, mode: str = "offline", window=(130, 30), mc_samples: int = 20,
                  key: jax.Array | None = None, fps: float | None = None, stride: int | None = None,
                  bar=None) -> Sequences:
    """Predictions (unscaled sigma) over (Batch, EvalBatch) pairs: offline or online MC dropout of one model, or
    a deep ensemble (a list of LoadedModels with equal data configs; offline, no key).

    Batch i uses fold_in(key, i) (online: row b of it fold_in(fold_in(key, i), b)). Only the first
    len(ev.names) rows of each batch and the first mask.sum() frames of a row are kept.
    With `fps` (the sensors' rate) other than the model's (`pipeline.make_eval_batches(model_fps=)` then gives
    x at the model's rate), each row's predictions are converted back to the truth's frames at `fps`
    (`rates.prediction_to_frames`); `Sequences.x` is then the model inputs interpolated linearly to those
    frames (for the per-frame input-novelty term).

    Online mode runs one window per frame (`mc_dropout.predict_online`), or with `stride` the streaming
    predictor's scheme (`imupose.inference.strided`: one window of past + stride + future frames every `stride`
    frames, about 1/stride of the compute). `bar` (a `core.progress.bar`, or None) advances by one per sequence.
    """
    ensemble = is_ensemble(model)
    if ensemble and mode != "offline":
        raise ValueError("ensembles are evaluated offline only")
    first = model[0] if ensemble else model
    out = Sequences([], [], [], [], [], [], [], [])
    past, future = window
    kind, m_fps = first.config.data.output_kind, rates.model_fps(first)
    convert = fps is not None and not rate.same_rate(fps, m_fps)
    for i, (batch, ev) in enumerate(pairs):
        x, y, mask = (np.asarray(a) for a in (batch.x, batch.y, batch.mask))
        lengths = mask.sum(axis=1).astype(int)[: len(ev.names)]
        truth = np.asarray(ev.mask).sum(axis=1).astype(int)[: len(ev.names)] if convert else lengths
        if ensemble or mode == "offline":
            p = (_ensemble_prediction(model, x, mask) if ensemble else
                 infer.predict_offline(model, x, mask, key=jax.random.fold_in(key, i), num_samples=mc_samples,
                                       sigma_scale=1.0))
            rows = [infer.Prediction(*(np.asarray(a)[b, :n] for a in p[:5]), 1.0) for b, n in enumerate(lengths)]
            progress.tick(bar, len(rows))
        elif mode == "online":
            k = jax.random.fold_in(key, i)
            rows = []
            for b, n in enumerate(lengths):
                if stride is not None:
                    rows.append(strided.predict_online_strided(
                        model, x[b, :n], key=jax.random.fold_in(k, b), num_samples=mc_samples, past=past,
                        future=future, stride=stride, sigma_scale=1.0))
                else:
                    rows.append(infer.predict_online(model, x[b, :n], key=jax.random.fold_in(k, b),
                                                     num_samples=mc_samples, past=past, future=future,
                                                     sigma_scale=1.0))
                progress.tick(bar)
        else:
            raise InputError(f"--mode: expected offline|online, got {mode!r}")
        for b, (n, r) in enumerate(zip(truth, rows)):
            xb = x[b, : lengths[b]]
            if convert:
                r = rates.prediction_to_frames(r, kind, m_fps, int(n), float(fps))
                xb = rate.linear_to_frames(xb, m_fps, int(n), float(fps))
            out.names.append(ev.names[b])
            for lst, a in zip(out[1:5], r[:4]):
                lst.append(np.asarray(a))
            out.y.append(y[b, :n])
            out.rot.append(np.asarray(ev.rot)[b, :n])
            out.x.append(xb)
    return out


def _cat(arrs) -> np.ndarray:
    return np.concatenate(arrs, axis=0)


def sequence_errors(seqs: Sequences) -> tuple[np.ndarray, np.ndarray]:
    """(err, unscaled sigma), both (N, O) over all frames of all sequences."""
    return _cat(seqs.mean) - _cat(seqs.y), _cat(seqs.sigma)


def fit_novelty(val: Sequences, alpha: float | None = None,
                objective: str = "coverage") -> tuple[float, novelty.InputNovelty]:
    """The input-novelty calibration (scale, `novelty.InputNovelty`) fitted on val predictions.

    alpha: a fixed exponent (e.g. from cross-content calibration); None fits it jointly with the scale.
    objective: how the scale is fitted (`novelty.OBJECTIVES`: the 1-sigma coverage quantile, or Gaussian NLL).
    """
    return novelty.calibrate(_cat(val.x), *sequence_errors(val), alpha=alpha, objective=objective)


def novelty_triple(seqs: Sequences, nov: novelty.InputNovelty) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(err, unscaled sigma, normalised input distance) of all frames, for `novelty.fit_transfer_alpha`."""
    return (*sequence_errors(seqs), np.asarray(novelty.distance(nov, _cat(seqs.x))))


def novelty_metrics(scale: float, nov: novelty.InputNovelty, seqs: Sequences) -> dict:
    """Uncertainty metrics of `seqs` under an input-novelty calibration (`imupose.inference.novelty`).

    Returns:
      {"scale", "alpha", "distance_median", "distance_p90" (of these frames; 1 = a median calibration
      frame), "sigma_mean_deg", "model" (the `InputNovelty` as a dict)} plus `metrics.uncertainty_metrics`.
    """
    err, sigma, d = novelty_triple(seqs, nov)
    sig = scale * sigma * np.asarray(novelty.factor_from_distance(d, nov.alpha))[:, None]
    return {"scale": float(scale), "alpha": float(nov.alpha), "distance_median": float(np.median(d)),
            "distance_p90": float(np.percentile(d, 90)), "sigma_mean_deg": float(np.degrees(sig.mean())),
            **metrics.uncertainty_metrics(err, sig), "model": nov.to_dict()}


def _stored_factor(cal, x, num_outputs: int | None = None) -> np.ndarray:
    """(T, 1) per-frame factor of the stored calibration (scale times the novelty term) for inputs x (T, D), or
    (T, O) with per-joint factors (`num_outputs` O is then needed)."""
    g = 1.0 if cal.joint_scales is None else np.asarray(infer.joint_factor(cal.joint_scales, num_outputs), np.float64)
    if cal.novelty is None:
        return np.full((len(x), 1), float(cal.scale)) * g
    d = np.asarray(novelty.distance(cal.novelty, np.asarray(x)), np.float64)
    return float(cal.scale) * np.asarray(novelty.factor_from_distance(d, cal.novelty.alpha), np.float64)[:, None] * g


def smooth_sequences(seqs: Sequences, model, fps: float, accel_psd: float | None = None) -> Sequences:
    """Each sequence smoothed as `imupose predict --smooth` does (`smoothing.rts_smooth` with the sigma predict
    outputs, i.e. the stored calibration, as measurement noise); the sigmas (unscaled, as `Sequences` keeps them)
    are scaled by the smoother's posterior / prior ratio, so that sigma-scaling and the `stored` block see
    the smoothed sigma. Exp-map models only."""
    cal, psd = infer.calibration_of(model), smoothing.DEFAULT_ACCEL_PSD if accel_psd is None else accel_psd
    out = Sequences(list(seqs.names), [], [], [], [], list(seqs.y), list(seqs.rot), list(seqs.x))
    for mean, sig, epi, ale, x in zip(seqs.mean, seqs.sigma, seqs.sigma_epistemic, seqs.sigma_aleatoric, seqs.x):
        stored = _stored_factor(cal, x, np.shape(sig)[-1]) * np.asarray(sig, np.float64)
        m, post = smoothing.rts_smooth(mean, stored, fps, accel_psd=psd)
        parts = smoothing.smooth_parts(stored, post, sig, epi, ale)
        out.mean.append(m.astype(np.float32))
        for lst, a in zip(out[2:5], parts):
            lst.append(a)
    return out


def stored_metrics(seqs: Sequences, model) -> dict:
    """Uncertainty metrics of sigma exactly as `imupose predict` outputs it: the model's stored calibration
    (`mc_dropout.calibration_of`: calibration.json's scale and, when present, its input-novelty term).

    Returns:
      {"scale", "alpha" (None without a novelty term), "novelty" (bool), "distance_median", "distance_p90"
      (None without one), "sigma_mean_deg"} plus `metrics.uncertainty_metrics`.
    """
    cal = infer.calibration_of(model)
    err, sigma = sequence_errors(seqs)
    out = {"scale": float(cal.scale), "novelty": cal.novelty is not None, "alpha": None,
           "joint_scales": None if cal.joint_scales is None else [float(v) for v in cal.joint_scales],
           "distance_median": None, "distance_p90": None}
    f = _stored_factor(cal, _cat(seqs.x), sigma.shape[-1])
    if cal.novelty is not None:
        d = np.asarray(novelty.distance(cal.novelty, _cat(seqs.x)), np.float64)
        out.update(alpha=float(cal.novelty.alpha), distance_median=float(np.median(d)),
                   distance_p90=float(np.percentile(d, 90)))
    sig = (f * sigma).astype(np.float32)
    return {**out, "sigma_mean_deg": float(np.degrees(sig.mean())), **metrics.uncertainty_metrics(err, sig),
            "coverage_1sigma_per_joint": per_joint(metrics.coverage_per_joint(err, sig))}


def per_joint(values) -> dict:
    """{SMPL joint name: value} of (15,) values in the order of the predicted joints."""
    return {skeleton.JOINT_NAMES[j]: float(v) for j, v in zip(skeleton.PREDICTED_JOINTS, values)}


# Why a value of an evaluation result can be null (JSON has no NaN): by the key's name, else the generic reason.
_NULL_REASONS = {
    "spearman_sigma_error": "undefined: sigma or the error is constant over these frames",
    "distance_median": "the model has no input-novelty calibration",
    "distance_p90": "the model has no input-novelty calibration",
    "alpha": "the model has no input-novelty calibration",
}


def select(seqs: Sequences, keep) -> Sequences:
    """The sequences at indices `keep` (a list), in that order."""
    return Sequences(*([lst[i] for i in keep] for lst in seqs))


def _metrics_by(seqs: Sequences, model, labels: list[str], order: list[str], *, output_kind: str, fps: float,
                sigma_scale: float, unscaled: bool, stored: bool) -> dict:
    """{label: metrics} of the sequences carrying each label of `order` (`labels`: one per sequence), each as
    `compute_metrics` with `sigma_scale`, plus "stored" (`stored_metrics`, or None when not `stored`) and, with
    `unscaled`, the uncertainty metrics of the unscaled sigma."""
    out = {}
    for lab in order:
        sub = select(seqs, [i for i, x in enumerate(labels) if x == lab])
        res = compute_metrics(sub, output_kind=output_kind, fps=fps, sigma_scale=sigma_scale)
        if unscaled:
            res["unscaled"] = metrics.uncertainty_metrics(*sequence_errors(sub))
        res["stored"] = stored_metrics(sub, model) if stored else None
        out[lab] = res
    return out


def per_dataset_metrics(seqs: Sequences, model, *, output_kind: str, fps: float, sigma_scale: float = 1.0) -> dict:
    """{Bandai set: metrics} of predictions on a bank of several sets (`subsets.datasets_in`, ds2 first), each
    as `compute_metrics` with `sigma_scale`, plus "unscaled" and "stored" (`stored_metrics`: sigma as
    `imupose predict` outputs it); {} when the names carry no set."""
    return _metrics_by(seqs, model, [subsets.dataset_of(n) for n in seqs.names], subsets.datasets_in(seqs.names),
                       output_kind=output_kind, fps=fps, sigma_scale=sigma_scale, unscaled=True, stored=True)


def per_source_metrics(seqs: Sequences, model, *, output_kind: str, fps: float, sigma_scale: float = 1.0) -> dict:
    """{source: metrics} of predictions on a bank built from several sources (its archives or folders,
    `bank.source_label`), each as `compute_metrics` with `sigma_scale` plus "stored" (sigma as `imupose predict`
    outputs it, with each joint's own coverage); {} when there is one source."""
    labels = [bank_lib.source_label(n) for n in seqs.names]
    if len(set(labels)) < 2:
        return {}
    return _metrics_by(seqs, model, labels, sorted(set(labels)), output_kind=output_kind, fps=fps,
                       sigma_scale=sigma_scale, unscaled=False, stored=not is_ensemble(model))


def null_reasons(res, path: str = "") -> dict:
    """{"a.b.c": reason} for every NaN, infinite or None value of a result (each becomes JSON null)."""
    out = {}
    items = res.items() if isinstance(res, dict) else enumerate(res) if isinstance(res, (list, tuple)) else ()
    for k, v in items:
        p = f"{path}.{k}" if path else str(k)
        if isinstance(v, (dict, list, tuple)):
            out.update(null_reasons(v, p))
        elif v is None or (isinstance(v, (float, np.floating)) and not math.isfinite(float(v))):
            if v is None and str(k) not in _NULL_REASONS:
                continue  # an intended None (e.g. "sigma_scale_saved_to"), not a missing number
            out[p] = _NULL_REASONS.get(str(k), "not a finite number for these frames (NaN or infinite)")
    return out


def _angles(targets: np.ndarray, output_kind: str) -> np.ndarray:
    """(T, 45) exp-map joint angles (radians) of (T, O) targets."""
    if output_kind == "expmap":
        return targets
    R = features.targets_to_rotations(targets, output_kind)
    return np.asarray(rotations.so3_log(R)).reshape(targets.shape[0], -1)


def posture_split(seqs: Sequences, output_kind: str) -> dict:
    """The exp-map component error split into each clip's constant part and the residual (issue 18, lever 6).

    Per clip, e = predicted - true exp-map components (T, 15, 3); its mean over the clip's frames is the constant
    offset (a posture the model assumes), e minus it the residual. Mean absolute values in degrees, frame-weighted
    over all clips, per joint group as `metrics.mpjae_component_deg`: "component_deg" (of e itself, the
    exp-map column of the headline), "offset_deg" (of the per-clip constant) and "residual_deg". A residual much
    smaller than the component error says the error is mostly posture, not motion.
    """
    errs = [_angles(m, output_kind).reshape(-1, 15, 3) - _angles(y, output_kind).reshape(-1, 15, 3)
            for m, y in zip(seqs.mean, seqs.y)]
    e = np.concatenate(errs)
    off = np.concatenate([np.broadcast_to(x.mean(axis=0), x.shape) for x in errs])
    zero = np.zeros_like(e)
    groups = ("distal", "tracking", "other", "all")
    pick = lambda d: {k: float(d[k]) for k in groups}  # noqa: E731
    return {"component_deg": pick(metrics.mpjae_component_deg(e, zero)),
            "offset_deg": pick(metrics.mpjae_component_deg(off, zero)),
            "residual_deg": pick(metrics.mpjae_component_deg(e - off, zero)), "clips": len(errs)}


def compute_metrics(seqs: Sequences, *, output_kind: str, fps: float, sigma_scale: float) -> dict:
    """All accuracy and (scaled) uncertainty metrics of predicted sequences."""
    mean, y, rot = _cat(seqs.mean), _cat(seqs.y), _cat(seqs.rot)
    pred15 = np.asarray(features.targets_to_rotations(mean, output_kind))
    true15 = rot[:, list(skeleton.PREDICTED_JOINTS)]
    pred24 = np.asarray(features.full_pose(pred15))
    acc = metrics.mpjae(pred15, true15)
    if output_kind == "expmap":
        comp = metrics.mpjae_component_deg(mean.reshape(-1, 15, 3), y.reshape(-1, 15, 3))
    else:
        comp = metrics.mpjae_component_deg(pred15, true15)
    glob = metrics.global_angle_deg(pred24, rot)
    # Jerk per sequence, weighted by its number of third differences.
    w = np.array([max(len(m) - 3, 0) for m in seqs.mean], np.float64)
    jerks = [metrics.jerk(_angles(m, output_kind), fps) for m in seqs.mean]
    jerks_true = [metrics.jerk(_angles(t, output_kind), fps) for t in seqs.y]
    wsum = max(w.sum(), 1.0)
    err, sigma = mean - y, _cat(seqs.sigma)
    unc = metrics.uncertainty_metrics(err, sigma_scale * sigma)
    unc["coverage_1sigma_per_joint"] = per_joint(metrics.coverage_per_joint(err, sigma_scale * sigma))
    return {
        "mpjae_deg": {k: acc[k] for k in ("distal", "tracking", "other", "all")},
        "per_joint_deg": acc["per_joint"],
        "mpjae_component_deg": {k: comp[k] for k in ("distal", "tracking", "other", "all")},
        "global_angle_deg": glob["global_angle"],
        "sip_deg": glob["sip"],
        "jerk": float(np.dot(w, jerks) / wsum),
        "jerk_truth": float(np.dot(w, jerks_true) / wsum),
        "posture_split": posture_split(seqs, output_kind),
        **unc,
        "sigma_mean_deg": float(np.degrees(sigma_scale * sigma.mean())),
        "sigma_epistemic_mean_deg": float(np.degrees(sigma_scale * _cat(seqs.sigma_epistemic).mean())),
        "sigma_aleatoric_mean_deg": float(np.degrees(sigma_scale * _cat(seqs.sigma_aleatoric).mean())),
        "frames": int(mean.shape[0]),
        "sequences": len(seqs.mean),
    }


_UNC_KEYS = ("coverage_1sigma", "coverage_2sigma", "nll", "ece", "spearman_sigma_error", "ause")


def _cell(v) -> str:
    """A 10-wide table cell: the number, or '-' where there is none (e.g. no novelty term was fitted)."""
    return f"{'-':>10}" if v is None or not np.isfinite(v) else f"{float(v):>10.4f}"


def format_table(res: dict) -> str:
    """A plain-text summary of an evaluation result."""
    m, c = res["mpjae_deg"], res["mpjae_component_deg"]
    before = res.get("unscaled", {})
    lines = [
        f"imupose evaluate: {res['checkpoint']} on {res['split']} ({res['sequences']} sequences, "
        f"{res['frames']} frames @ {res['fps']:g} Hz), mode {res['mode']}"
        + (f" window {res['window'][0]},{res['window'][1]}" if res["mode"] == "online" else "")
        + f", MC samples {res['mc_samples']}, perturb {res['perturb']}"
        + (f", {res['precision']} matmuls" if res.get("precision", "float32") != "float32" else "")
        + (f", predicted in {res['predict_seconds']:.0f} s" if res.get("predict_seconds") else ""),
        "",
        f"{'MPJAE (deg)':<28}{'distal':>9}{'tracking':>10}{'other':>9}{'all':>9}",
        f"{'  geodesic':<28}{m['distal']:>9.2f}{m['tracking']:>10.2f}{m['other']:>9.2f}{m['all']:>9.2f}",
        f"{'  exp-map component':<28}{c['distal']:>9.2f}{c['tracking']:>10.2f}{c['other']:>9.2f}{c['all']:>9.2f}",
        f"{'global angle (deg)':<28}{res['global_angle_deg']:>9.2f}   SIP {res['sip_deg']:.2f}",
        f"{'jerk (deg/s^3)':<28}{res['jerk']:>9.4g}   truth {res['jerk_truth']:.4g}",
        "",
        f"{'uncertainty':<28}{'unscaled':>10}{'scaled':>10}{'novelty':>10}{'stored':>10}   (sigma scale "
        f"{res['sigma_scale']:.3f}"
        + (f"; novelty: scale {nov['scale']:.3f}, alpha {nov['alpha']:.2f}" if (nov := res.get("novelty")) else "")
        + "; stored: what `imupose predict` outputs)",
    ]
    st = res.get("stored") or {}
    for k in _UNC_KEYS:
        cells = "".join(_cell(d.get(k)) for d in (before, res, nov or {}, st))
        lines.append(f"{'  ' + k:<28}{cells}")
    if res.get("uncertainty_headline", "").startswith("stored"):
        lines.append(f"  ('scaled' is the {res['uncertainty_headline']})")
    if nov:
        lines.append(f"{'  input distance':<28}median {nov['distance_median']:.2f}, p90 {nov['distance_p90']:.2f} "
                     "(1 = a typical val frame)")
    lines += _joint_and_source_lines(res)
    return "\n".join(lines)


def _joint_and_source_lines(res: dict) -> list[str]:
    """The table's per-joint 1-sigma coverage (stored calibration where there is one) and per-source rows."""
    st = res.get("stored") or {}
    which, per = ("stored", st["coverage_1sigma_per_joint"]) if st.get("coverage_1sigma_per_joint") else (
        "scaled", res.get("coverage_1sigma_per_joint"))
    lines = []
    if per:
        cells = [f"{n} {v:.2f}" for n, v in per.items()]
        lines += ["", f"1-sigma coverage per joint ({which}):"]
        lines += ["  " + ", ".join(cells[i:i + 5]) for i in range(0, len(cells), 5)]
    srcs = res.get("per_source") or {}
    if srcs:
        lines += ["", f"{'per source':<28}{'clips':>6}{'distal':>9}{'tracking':>10}{'other':>9}{'1σ stored':>11}"
                      f"{'worst joint':>24}"]
        for name, r in srcs.items():
            m, st = r["mpjae_deg"], r.get("stored") or {}
            pj = st.get("coverage_1sigma_per_joint") or {}
            worst = min(pj.items(), key=lambda kv: kv[1]) if pj else None
            lines.append(f"{'  ' + name[:26]:<28}{r['sequences']:>6}{m['distal']:>9.2f}{m['tracking']:>10.2f}"
                         f"{m['other']:>9.2f}{_cell(st.get('coverage_1sigma'))[-9:]:>11}"
                         + (f"{worst[0] + ' ' + format(worst[1], '.2f'):>24}" if worst else ""))
    return lines


def _pick_components(seqs: Sequences, output_kind: str, fps: float):
    """Sigma-band plot data in degrees: the longest sequence, each joint's largest-range exp-map axis."""
    if output_kind != "expmap":
        return None
    i = int(np.argmax([len(m) for m in seqs.mean]))
    n = min(len(seqs.mean[i]), max(int(PLOT_SECONDS * fps), 1))
    y = seqs.y[i][:n].reshape(n, 15, 3)
    mu = seqs.mean[i][:n].reshape(n, 15, 3)
    sg = seqs.sigma[i][:n].reshape(n, 15, 3)
    names, cols = [], []
    pos = {skeleton.JOINT_NAMES[j]: p for p, j in enumerate(skeleton.PREDICTED_JOINTS)}
    for jn in PLOT_JOINTS:
        p = pos[jn]
        a = int(np.argmax(np.ptp(y[:, p], axis=0)))
        names.append(f"{jn.replace('_', ' ')} ({'xyz'[a]})")
        cols.append((p, a))
    pick = lambda arr: np.degrees(np.stack([arr[:, p, a] for p, a in cols], axis=1))  # noqa: E731
    return seqs.names[i], names, pick(y), pick(mu), pick(sg), n


def stored_sigmas(seqs: Sequences, model) -> list[np.ndarray]:
    """Each sequence's sigma as `imupose predict` outputs it: the model's stored calibration (scale and, when
    stored, the per-frame input-novelty factor) applied to the unscaled sigma that `Sequences` keeps."""
    cal = infer.calibration_of(model)
    return [(_stored_factor(cal, x, np.shape(sig)[-1]) * np.asarray(sig, np.float64)).astype(np.float32)
            for sig, x in zip(seqs.sigma, seqs.x)]


def write_plots(out_dir, seqs: Sequences, res: dict, *, output_kind: str, fps: float, sigma_scale: float,
                model=None) -> list:
    """The evaluation PNGs: sigma bands, reliability, sigma vs error, per-joint error.

    The sigma they show: `sigma_scale` x the unscaled sigma, or with `model` the model's stored calibration
    (`stored_sigmas`: what `imupose predict` outputs, and what `stored_metrics` scores); the reliability title
    says which. res["plot_sigma"] records it with the 1-sigma coverage of exactly the plotted sigma.
    """
    d = pathlib.Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    written = []
    if model is not None:
        cal = infer.calibration_of(model)
        shown = seqs._replace(sigma=stored_sigmas(seqs, model))
        what = (f"predict's σ: {cal.scale:.2f}"  # short: the title is 5 inches wide
                + (f" × novelty d^{cal.novelty.alpha:.2f}" if cal.novelty is not None else " (stored)")
                + (" × joints" if cal.joint_scales is not None else ""))
        factor = 1.0
    else:
        shown, factor = seqs, float(sigma_scale)
        what = f"σ × {sigma_scale:.2f} ({res.get('sigma_scale_source', 'given')})"
    picked = _pick_components(shown, output_kind, fps)
    if picked is not None:
        name, names, y, mu, sg, n = picked
        written.append(viz.plot_sigma_bands(np.arange(n) / fps, y, mu, factor * sg, names,
                                            d / "sigma_bands.png", title=f"{name}: prediction ±1σ vs truth"))
    err, sigma = sequence_errors(shown)
    sigma = factor * sigma
    levels, observed = metrics.reliability(err, sigma)
    cov = float(np.mean(np.abs(err) <= sigma))
    written.append(viz.plot_reliability(levels, observed, d / "reliability.png",
                                        title=f"calibration: 1σ coverage {cov:.2f}, ECE "
                                              f"{metrics.ece(err, sigma):.3f}\n{what}"))
    written.append(viz.plot_sigma_vs_error(np.degrees(sigma), np.degrees(err), d / "sigma_vs_error.png"))
    written.append(viz.plot_per_joint_error(
        res["per_joint_deg"], d / "per_joint_error.png", ylabel="MPJAE, geodesic (deg)",
        title=f"per-joint error: {res.get('split', '')} split, {len(seqs.mean)} sequences, "
              f"mean {res['mpjae_deg']['all']:.2f} deg"))
    res["plot_sigma"] = {"what": what, "coverage_1sigma": cov}
    return written


def _is_workdir(ckpt) -> bool:
    """A user's model directory (not a shipped model), where a fitted sigma scale may be stored."""
    try:
        d = ckpt_lib.resolve(ckpt).resolve()
    except InputError:
        return False
    return ckpt_lib.WEIGHTS_DIR.resolve() not in (d, *d.parents)


def _pipeline(model, bank, split: str = "test", *, val_bank=None, mode: str = "offline", window=None,
              mc_samples: int = 20, fps: float | None = None, perturb: str = "none", seed: int = 0,
              pairs_fn: PairsFn | None = None, sigma_scale: float | None = None, fit_scale: bool = True,
              fallback: tuple[float, str] = (1.0, "none"), novelty: bool = False,
              novelty_alpha: float | None = None, cross_alpha: float | None = None, plots=None,
              stride: int | None = None, bar_label=None, smooth: bool = False, scale_objective: str = "coverage",
              plot_sigma: str = "scaled"):
    """`evaluate_model`, plus the fitted input-novelty calibration (scale, InputNovelty) or None.

    stride: online mode only, the streaming predictor's stride scheme (`predict_split`). bar_label(split) -> (total
    clips or None, label) of the progress bar of each split's prediction (None: a bar without a total).
    """
    first = model[0] if is_ensemble(model) else model
    cfg = first.config
    # The default pairs convert to the model's rate (outputs converted back); ensembles and a given pairs_fn are
    # fed at the sensors' rate as they are.
    convert = pairs_fn is None and not is_ensemble(model)
    pairs_fn = pairs_fn or default_pairs(fps=fps, perturb=perturb, seed=seed, convert=convert)
    key = jax.random.key(seed)
    if window is None:
        window = rate.window_frames(rate.ONLINE_WINDOW_S, cfg.data.fps)
    sensor_fps = float(fps or bank.fps)
    settings = {"mode": mode, "window": tuple(window), "mc_samples": mc_samples,
                "fps": sensor_fps if convert else None}
    if stride is not None:
        settings["stride"] = int(stride)

    def predict(b, name, k):
        total, label = bar_label(b, name) if bar_label else (None, f"{mode} prediction")
        bar = progress.bar(total, label, unit="clip")  # a terminal only
        try:
            return predict_split(model, pairs_fn(cfg, b, name), key=k, bar=bar, **settings)
        finally:
            progress.close(bar)

    source, val = "given", None
    vb = val_bank if val_bank is not None else bank
    reuse = split == "val" and vb is bank  # the evaluated split is the val split: predict it once
    t0 = time.perf_counter()
    seqs = predict(bank, split, jax.random.fold_in(key, 2))
    seconds = time.perf_counter() - t0
    seqs = smooth_sequences(seqs, model, sensor_fps) if smooth else seqs
    if (sigma_scale is None and fit_scale or novelty) and vb.split("val"):
        val = seqs if reuse else predict(vb, "val", jax.random.fold_in(key, 1))
        if smooth and not reuse:
            val = smooth_sequences(val, model, float(fps or vb.fps))
    if sigma_scale is None:
        if fit_scale and val is not None:
            sigma_scale = metrics.fit_sigma_scale(*sequence_errors(val), objective=scale_objective)
            source = "fitted on val"
        else:
            sigma_scale, source = fallback
    kind = cfg.data.output_kind
    res = compute_metrics(seqs, output_kind=kind, fps=sensor_fps, sigma_scale=sigma_scale)
    err, sigma = sequence_errors(seqs)
    res["unscaled"] = metrics.uncertainty_metrics(err, sigma)
    res["sigma_unscaled_mean_deg"] = float(np.degrees(sigma.mean()))
    res.update(split=split, mode=mode, window=list(window) if mode == "online" else None,
               mc_samples=int(mc_samples) if not is_ensemble(model) else None,
               ensemble_size=len(model) if is_ensemble(model) else None,
               fps=sensor_fps, perturb=perturb, seed=int(seed), config=cfg.name, sigma_scale=float(sigma_scale),
               sigma_scale_source=source, sigma_scale_objective=scale_objective, predict_seconds=seconds,
               smooth=bool(smooth))
    # The sigma `imupose predict` outputs (the model's stored calibration); ensembles have none.
    res["stored"] = None if is_ensemble(model) else stored_metrics(seqs, model)
    res["per_source"] = per_source_metrics(seqs, model, output_kind=kind, fps=sensor_fps, sigma_scale=sigma_scale)
    fit = None
    if novelty and val is not None:
        fit = fit_novelty(val, novelty_alpha, scale_objective)
        res["novelty"] = novelty_metrics(*fit, seqs)
        if cross_alpha is not None:
            res["novelty_cross"] = novelty_metrics(*fit_novelty(val, cross_alpha, scale_objective), seqs)
    if plots:
        res["plots"] = [str(p) for p in write_plots(plots, seqs, res, output_kind=kind, fps=sensor_fps,
                                                    sigma_scale=sigma_scale,
                                                    model=model if plot_sigma == "stored" else None)]
    return res, seqs, fit


def evaluate_model(model, bank, split: str = "test", *, val_bank=None, mode: str = "offline",
                   window=None, mc_samples: int = 20, fps: float | None = None, perturb: str = "none",
                   seed: int = 0, pairs_fn: PairsFn | None = None, sigma_scale: float | None = None,
                   fit_scale: bool = True, novelty: bool = False, novelty_alpha: float | None = None,
                   cross_alpha: float | None = None, plots=None, smooth: bool = False,
                   scale_objective: str = "coverage", plot_sigma: str = "scaled") -> tuple[dict, Sequences]:
    """The one evaluation pipeline (`imupose evaluate`, the demo, experiments, notebooks): metrics of a model (or
    an ensemble) on one split of a bank object.

    Keys: the split is predicted with fold_in(key(seed), 2), the val split with fold_in(key(seed), 1) (when the
    evaluated split is `bank`'s val split itself, its predictions serve as the val predictions). The sigma scale
    is `sigma_scale` when given, else fitted (`metrics.fit_sigma_scale`) on the val split of `val_bank`
    (default `bank`) with the same settings, else 1.0 (`fit_scale=False` or no val).

    Args:
      model: a `checkpoint.LoadedModel`, or a list of them (a deep ensemble, offline only).
      bank: a `Bank`, `MemoryBank` or `subsets.BankView`.
      split: the split to evaluate.
      val_bank: where the val split for the sigma scale comes from.
      mode: "offline" | "online"; window: (past, future) frames at the model's rate for online mode (None =
        `rate.ONLINE_WINDOW_S`).
      mc_samples: MC-dropout passes (1 = dropout off).
      fps: the sensors' rate: the motion and truth are resampled to it and the sensors synthesised at it (None =
        the bank's rate); with the default pairs, a model trained at another rate gets its inputs converted to
        its rate and its predictions converted back, so the metrics are at `fps`.
      perturb: "none" | "noise" | "magnetic" test-time sensor perturbation (seeded).
      seed: dropout and perturbation seed.
      pairs_fn: builds the (Batch, EvalBatch) pairs (default: `default_pairs(fps, perturb, seed)`), e.g.
        `pipeline.make_eval_batches(..., body=perturb.BodyPerturbation.of(...))` for other bodies.
      novelty: also fit the input-novelty calibration (`novelty.calibrate`: input statistics and the
        joint (s, alpha) fit) on the same val predictions and report the test uncertainty under it in
        result["novelty"] (accuracy is unchanged by it).
      novelty_alpha: fix the novelty exponent (e.g. a cross-content `novelty.fit_transfer_alpha`) and fit
        only the scale.
      cross_alpha: with `novelty`, also report the calibration with this fixed exponent (scale fitted) in
        result["novelty_cross"], from the same val and test predictions.
      plots: write the evaluation PNGs into this folder.
      smooth: score the predictions (val and this split) smoothed as `imupose predict --smooth` does
        (`smooth_sequences`; one model, exp-map outputs).
      scale_objective: how fitted scales are chosen (`novelty.OBJECTIVES`): "coverage" (default: 68.27% of the
        val errors within 1 sigma) or "nll" (Gaussian NLL; over-covers with heavy-tailed errors).
      plot_sigma: the sigma the plots show: "scaled" (the scale above) or "stored" (the model's stored
        calibration, as `imupose predict` outputs it; the demo's).

    Returns:
      (result dict as `compute_metrics` plus "unscaled", sigma_scale, sigma_scale_source, predict_seconds and
      the settings, the predicted `Sequences`).
    """
    res, seqs, _ = _pipeline(model, bank, split, val_bank=val_bank, mode=mode, window=window,
                             mc_samples=mc_samples, fps=fps, perturb=perturb, seed=seed, pairs_fn=pairs_fn,
                             sigma_scale=sigma_scale, fit_scale=fit_scale, novelty=novelty,
                             novelty_alpha=novelty_alpha, cross_alpha=cross_alpha, plots=plots, smooth=smooth,
                             scale_objective=scale_objective, plot_sigma=plot_sigma)
    return res, seqs


SIGMA_CALIBRATIONS = ("val", "stored")


def check_contamination(loaded, bank, split: str, *, strict: bool = False, data=None) -> dict:
    """Compares the clips of a bank split with those the model trained and selected on (`clip_record`); warns, or
    with `strict` raises an `InputError`, when any is among them (or, with `strict`, when the model has no record).

    Returns:
      {"checked" (bool: the model has a record), "fingerprint", "clips", "overlap" (count), "examples" (up to 5)}.
    """
    rec = clip_record.read(loaded.meta.get("path", "")) if loaded.meta.get("path") else None
    names = [bank.names[i] for i in bank.split(split)]
    leaked = clip_record.overlap(rec, names)
    where = f"{data or 'the bank'} {split} split"
    if rec is None:
        msg = (f"{loaded.meta.get('path', 'the model')}: no {clip_record.RECORD} (the clips it trained on), so the "
               f"{where} cannot be checked for clips it saw")
        if strict:
            raise InputError(msg + "; --strict refuses")
    elif leaked:
        msg = (f"{len(leaked)} of the {len(names)} clips of the {where} are among those this model trained or "
               f"selected on (e.g. {', '.join(splits_lib.split_key(n) for n in leaked[:3])}): its scores there are "
               "optimistic")
        if strict:
            raise InputError(msg + "; --strict refuses")
        warnings.warn(msg, stacklevel=2)
    return {"checked": rec is not None, "fingerprint": (rec or {}).get("fingerprint"), "clips": len(names),
            "overlap": len(leaked), "examples": [splits_lib.split_key(n) for n in leaked[:5]]}


def run_evaluate(checkpoint=None, data=None, split="test", mode="offline", window=None, mc_samples=20,
                 fps=None, perturb="none", json_out=None, plots=None, seed=0, *, novelty_alpha=None,
                 store_scale: bool = True, quiet: bool = False, window_seconds=None, stride=None,
                 smooth: bool = False, sigma_calibration: str = "val", precision: str | None = None,
                 scale_objective: str = "coverage", recalibrate: bool = False, strict: bool = False) -> dict:
    """`imupose evaluate`: `evaluate_model` of a checkpoint on a bank split; prints a table, writes JSON and
    plots, and with `recalibrate` stores the calibration; returns the result.

    The sigma scale is fitted on the val split with the same mode, window, MC samples, fps and
    perturbation (`metrics.fit_sigma_scale`); uncertainty metrics are reported unscaled
    (`result["unscaled"]`), scaled (top level) and under the input-novelty calibration fitted on the same
    val predictions (`result["novelty"]`, `imupose.inference.novelty`). Nothing is written into the model folder
    unless `recalibrate` is set: then, for a user's checkpoint directory evaluated with clean inputs at the bank's
    rate, the novelty calibration (its scale and exponent, which inference then applies) is stored with it
    (`checkpoint.save_sigma_scale`), read back from the file, and what was read (scale, exponent, the split's
    1-sigma coverage under it: what `imupose predict` then outputs) is printed and kept in
    result["recalibrated"]. Without a val split the stored sigma scale is used.

    Args:
      checkpoint: checkpoint directory or shipped model name.
      data: motion bank directory.
      split: "train" | "val" | "test".
      mode: "offline" | "online"; window: (past, future) frames at the model's rate for online mode (None:
        `window_seconds`, default `rate.ONLINE_WINDOW_S`, converted at the model's rate).
      mc_samples, fps, perturb, seed, novelty_alpha: as in `evaluate_model`.
      json_out: write the result here; plots: write PNGs into this folder.
      recalibrate: store the calibration fitted on val in the model folder (`--recalibrate`); refused (InputError)
        where it cannot be stored: a shipped model, --perturb, another --fps, --smooth, --sigma-calibration stored.
      store_scale: False vetoes storing even with `recalibrate`; quiet: do not print the table.
      stride: online mode only: the streaming predictor's stride scheme (frames at the model's rate; see
        `predict_split`); None = one window per frame.
      smooth: smooth every predicted sequence as `imupose predict --smooth` does (`smooth_sequences`) before
        any metric (sigma-scaling, `stored`, jerk); offline exp-map models only; nothing is stored then.
      sigma_calibration: "val" (fit the sigma scale and the input-novelty term on the bank's val split, which is
        predicted too with the same settings) or "stored" (no val pass, about 1/3 of the time on a 70/20/10
        bank: the headline uncertainty is the model's stored calibration, sigma as `imupose predict` outputs
        it; nothing is stored).
      precision: inference matmul precision (`loading.load_model`); None = the model's own.
      scale_objective: how the fitted scales are chosen, as in `evaluate_model`.
      strict: refuse (`InputError`) when a clip of the evaluated split is among those the model trained or selected
        on (its `clips.json`, `training.clip_record`), or when the model has no such record; without it, warn.

    Several processes (IMUPOSE_DISTRIBUTED=1, docs/scale.md): each evaluates the whole split with the same keys,
    so all get the one-process metrics; process 0 alone prints them and writes files (calibration, JSON, plots).
    """
    parallel.maybe_initialize_distributed()
    primary = jax.process_index() == 0
    ckpt_name = checkpoint
    if data is None:
        raise InputError("--data: a motion bank is required")
    infer.check_mc_samples(mc_samples, what="--mc-samples", keyed=False)
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise InputError(f"--fps: must be a positive number, got {fps}")
    if json_out:  # before any work: a regular file or a new path, never a device node or a FIFO
        fileio.check_output(json_out, what="--json")
    if sigma_calibration not in SIGMA_CALIBRATIONS:
        raise InputError(f"--sigma-calibration: expected one of {', '.join(SIGMA_CALIBRATIONS)}, "
                         f"got {sigma_calibration!r}")
    if mode not in ("offline", "online"):
        raise InputError(f"--mode: expected offline|online, got {mode!r}")
    if scale_objective not in novelty.OBJECTIVES:
        raise InputError(f"--scale-objective: expected one of {', '.join(novelty.OBJECTIVES)}, "
                         f"got {scale_objective!r}")
    if stride is not None and mode != "online":
        warnings.warn("--stride ignored: it applies to --mode online")
        stride = None
    if stride is not None and not 1 <= stride <= 100_000:
        raise InputError(f"--stride: must be >= 1 and <= 100000, got {stride}")
    if recalibrate:
        why = ("a shipped model (copy its folder and recalibrate the copy)" if not _is_workdir(ckpt_name) else
               f"--perturb {perturb}" if perturb != "none" else "--smooth" if smooth else
               "--sigma-calibration stored (no val pass)" if sigma_calibration != "val" else None)
        if why:
            raise InputError(f"--recalibrate: the calibration is stored only for your own model, evaluated with "
                             f"clean inputs; not with {why}")
    loaded = loading.load_model(ckpt_name, precision=precision)
    cfg = loaded.config
    bank = data_lib.open_bank(data)
    if recalibrate and fps is not None and abs(fps - float(bank.fps)) > 1e-6:
        raise InputError(f"--recalibrate: the calibration is fitted at the bank's rate ({bank.fps:g} Hz); leave out "
                         f"--fps {fps:g}")
    if recalibrate and not bank.split("val"):
        raise InputError(f"--recalibrate: {data} has no val split to fit the calibration on")
    if not bank.split(split):
        raise InputError(f"{data}: the {split} split is empty")
    contamination = check_contamination(loaded, bank, split, strict=strict, data=data)
    if smooth and (mode != "offline" or cfg.data.output_kind != "expmap"):
        raise InputError("--smooth: offline mode and an exp-map model only")
    m_fps = rates.model_fps(loaded)
    if window is None:
        window = rate.window_frames(rate.ONLINE_WINDOW_S if window_seconds is None else window_seconds, m_fps)
    stored = float(loaded.meta.get("sigma_scale", 1.0))
    use_val = sigma_calibration == "val" and bool(bank.split("val"))
    if sigma_calibration == "val" and not use_val:
        warnings.warn(f"{data}: no val split; the uncertainty metrics are those of the stored calibration "
                      "(sigma as `imupose predict` outputs it)")
    res, seqs, fit = _pipeline(loaded, bank, split, mode=mode, window=window, mc_samples=mc_samples, fps=fps,
                               perturb=perturb, seed=seed, fallback=(stored, "stored"), novelty=use_val,
                               fit_scale=use_val,
                               novelty_alpha=novelty_alpha, stride=stride,
                               bar_label=lambda b, name: (len(b.split(name)), f"{name} ({mode})"), smooth=smooth,
                               scale_objective=scale_objective)
    scale = res["sigma_scale"]
    saved = None
    clean = perturb == "none" and (fps is None or abs(fps - float(bank.fps)) < 1e-6)
    if (recalibrate and primary and store_scale and fit is not None and clean and not smooth
            and _is_workdir(ckpt_name)):
        try:  # inference applies the stored calibration: the novelty term with its own jointly fitted scale
            saved = str(ckpt_lib.save_sigma_scale(ckpt_name, fit[0], novelty=fit[1]))
        except OSError as e:
            raise InputError(f"--recalibrate: could not store the calibration in {ckpt_name} ({e})") from None
        # What was stored, as inference will read it: the file loaded back, and this split under it.
        back = loading.load_model(ckpt_name, precision=precision)
        after = stored_metrics(seqs, back)
        res["recalibrated"] = {"file": saved, "sigma_scale": after["scale"], "novelty_alpha": after["alpha"],
                               "coverage_1sigma": after["coverage_1sigma"], "sigma_mean_deg": after["sigma_mean_deg"]}
    headline = "fitted on val"
    if fit is None:  # no val pass: the headline is the sigma users get (`stored`, as loaded before any saving)
        res.update({k: res["stored"][k] for k in (*_UNC_KEYS, "sigma_mean_deg")})
        why = "--sigma-calibration stored" if sigma_calibration == "stored" else "no val split"
        headline = f"stored calibration ({why}): sigma as `imupose predict` outputs it"
    res["uncertainty_headline"] = headline
    res.update(
        checkpoint=str(ckpt_name), data=str(data), window=list(window),
        **({"stride": int(stride)} if stride is not None else {}), mc_samples=int(mc_samples),
        bank_fps=float(bank.fps), model_fps=m_fps, window_seconds=[w / m_fps for w in window],
        output_kind=cfg.data.output_kind, sigma_scale_previous=stored, sigma_scale_saved_to=saved,
        sigma_calibration=sigma_calibration, precision=cfg.model.matmul_dtype, contamination=contamination,
        units={"mpjae": "deg", "jerk": "deg/s^3 (exp-map components)", "nll": "nats per component (radians)",
               "ause": "deg", "sigma": "deg"},
    )
    if plots and primary:
        res["plots"] = [str(p) for p in write_plots(plots, seqs, res, output_kind=cfg.data.output_kind,
                                                    fps=res["fps"], sigma_scale=scale)]
    nulls = null_reasons(res)
    if nulls:
        res["nulls"] = nulls
    if json_out and primary:
        fileio.write_text_atomic(json_out, fileio.dumps_json(res, indent=2, sort_keys=True))
    if not quiet and primary:
        print(format_table(res))
        if (rc := res.get("recalibrated")) is not None:
            alpha = "none" if rc["novelty_alpha"] is None else f"{rc['novelty_alpha']:.3f}"
            print(f"calibration stored in {rc['file']} (read back): sigma scale {rc['sigma_scale']:.4f}, novelty "
                  f"exponent {alpha}; under it {split} has 1-sigma coverage {rc['coverage_1sigma']:.3f}, mean sigma "
                  f"{rc['sigma_mean_deg']:.2f} deg (what `imupose predict` now outputs)")
        elif fit is not None and _is_workdir(ckpt_name):
            print(f"(nothing written to {ckpt_name}: --recalibrate stores the calibration fitted on val there)")
        sys.stdout.flush()
    return res
