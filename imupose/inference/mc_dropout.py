"""Inference with uncertainty: vmapped MC dropout, eq. 7-8 reductions, offline and sliding-window modes."""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from imupose.core import configs, shapes
from imupose.core.errors import InputError
from imupose.inference import novelty
from imupose.network import model as model_lib

# apply_fn(params, x (B, T, D), *, deterministic, key=None, mask=None) -> object with .mean, .sigma
ApplyFn = Callable[..., Any]


class Prediction(NamedTuple):
    """Per-frame Gaussian pose prediction combined over MC samples.

    mean: (..., O) MC mean of the predicted targets (eq. 7's (1/M) sum_i mu_i).
    sigma: (..., O) total std (eq. 8) times `sigma_scale`: the calibrated uncertainty.
    sigma_epistemic: (..., O) MC-dropout spread (eq. 7) times `sigma_scale`.
    sigma_aleatoric: (..., O) root-mean-square sigma head (eq. 8) times `sigma_scale`.
    sigma_unscaled: (..., O) total std before sigma-scaling.
    sigma_scale: the scalar applied (1.0 when none was fitted).
    input_distance: (...) per-frame normalised Mahalanobis distance of the input from the calibration inputs
      (`imupose.inference.novelty`; 1 = a typical calibration frame, above 2 rare in-domain), or None when
      the model has no novelty calibration or `sigma_scale` was given.

    sigma^2 = sigma_epistemic^2 + sigma_aleatoric^2 holds before and after scaling. With a novelty
    calibration, scaling multiplies by sigma_scale * max(input_distance, 1) ** alpha per frame.
    """

    mean: jax.Array
    sigma: jax.Array
    sigma_epistemic: jax.Array
    sigma_aleatoric: jax.Array
    sigma_unscaled: jax.Array
    sigma_scale: float
    input_distance: jax.Array | None = None


def _sample(apply_fn, params, x, key, num_samples, mask):
    if num_samples == 1:
        # M = 1: dropout off, the aleatoric-only prediction.
        out = apply_fn(params, x, deterministic=True, mask=mask)
        return out.mean[None], out.sigma[None]

    def one(k):
        out = apply_fn(params, x, deterministic=False, key=k, mask=mask)
        return out.mean, out.sigma

    return jax.vmap(one)(jax.random.split(key, num_samples))


@functools.partial(jax.jit, static_argnames=("apply_fn", "num_samples"))
def mc_dropout_sample(
    apply_fn: ApplyFn, params, x: jax.Array, key: jax.Array | None, *, num_samples: int, mask=None
) -> tuple[jax.Array, jax.Array]:
    """M stochastic forward passes as one vmap over dropout keys (MC dropout).

    Args:
      apply_fn: `apply_fn(params, x, *, deterministic, key=None, mask=None)` returning `.mean` and
        `.sigma` (e.g. `model_apply_fn(config)`); static, so pass the same object to avoid retracing.
      params: model parameters.
      x: (B, T, D) inputs.
      key: dropout key, split into `num_samples` keys; unused (may be None) when num_samples == 1.
      num_samples: M (static). M = 1 runs one deterministic pass (dropout off).
      mask: (B, T) valid-frame mask, or None.

    Returns:
      means (M, B, T, O) and sigmas (M, B, T, O); the sample axis leads.

    References:
      Gal & Ghahramani 2016; Butt et al. 2021, sec. "Uncertainty", eq. 7-8.
    """
    check_mc_samples(num_samples, key)
    return _sample(apply_fn, params, x, key, num_samples, mask)


def mc_mean(means: jax.Array) -> jax.Array:
    """(1/M) sum_i mu_i over the leading sample axis."""
    return jnp.mean(means, axis=0)


def epistemic_variance(means: jax.Array) -> jax.Array:
    """Eq. 7: (1/M) sum_i mu_i^2 - ((1/M) sum_i mu_i)^2, computed in the centred (stable) form."""
    return jnp.mean(jnp.square(means - mc_mean(means)[None]), axis=0)


def aleatoric_variance(sigmas: jax.Array) -> jax.Array:
    """Eq. 8's aleatoric term (1/M) sum_i sigma_i^2."""
    return jnp.mean(jnp.square(sigmas), axis=0)


def combine_mc(means: jax.Array, sigmas: jax.Array):
    """Combines MC samples into one Gaussian per component (eq. 7-8).

    Args:
      means, sigmas: (M, ...) per-sample means and sigma-head outputs.

    Returns:
      (mean, sigma_total, sigma_epistemic, sigma_aleatoric), each (...), with
      sigma_total^2 = sigma_epistemic^2 + sigma_aleatoric^2.
    """
    chex.assert_equal_shape([means, sigmas])
    var_e = epistemic_variance(means)
    var_a = aleatoric_variance(sigmas)
    return mc_mean(means), jnp.sqrt(var_e + var_a), jnp.sqrt(var_e), jnp.sqrt(var_a)


def check_mc_samples(num_samples: int, key=None, *, what: str = "num_samples", keyed: bool = True) -> None:
    """The one check of an MC-sample count and its dropout key.

    Raises:
      InputError: num_samples < 1 (the message starts with `what`, e.g. "--mc-samples" for the CLI).
      ValueError: `keyed` and num_samples > 1 without a dropout `key`.
    """
    if num_samples < 1:
        raise InputError(f"{what}: must be >= 1, got {num_samples}")
    if keyed and num_samples > 1 and key is None:
        raise ValueError(f"MC dropout with {what} > 1 needs a dropout `key`")


@functools.lru_cache(maxsize=None)
def model_apply_fn(config: configs.ModelConfig) -> ApplyFn:
    """`model.apply` with the config bound; cached so equal configs give the same (static) object."""
    return functools.partial(model_lib.apply, config=config)


class SigmaCalibration(NamedTuple):
    """Stored sigma calibration of a model: scale, the input-novelty term and per-joint factors (None when absent).

    Calibrated sigma of a component of predicted joint j = scale * joint_scales[j] * max(d, 1) ** alpha * sigma.
    """

    scale: float = 1.0
    novelty: Any = None  # novelty.InputNovelty
    joint_scales: Any = None  # (15,) factors, one per predicted joint


def joint_factor(joint_scales, num_outputs: int):
    """(O,) per-component factors of (15,) per-joint scales (each joint's components share its factor), or 1.0."""
    if joint_scales is None:
        return 1.0
    g = jnp.asarray(joint_scales, jnp.float32)
    return jnp.repeat(g, num_outputs // g.shape[0])


def calibration_of(model) -> SigmaCalibration:
    """The stored calibration of a LoadedModel (meta["sigma_scale"], meta["novelty"]); 1.0 / None otherwise."""
    meta = (getattr(model, "meta", None) or {}) if hasattr(model, "params") else {}
    return SigmaCalibration(float(meta.get("sigma_scale") or 1.0), meta.get("novelty"), meta.get("joint_scales"))


class ResolvedModel(NamedTuple):
    """What inference needs of a model argument (`resolve`)."""

    apply_fn: ApplyFn
    input_dim: int | None  # None for an (apply_fn, params) pair: no input-size check
    params: Any
    calibration: SigmaCalibration
    config: Any  # the config as given (a `configs.Config` carries the data section), None with an apply_fn


def resolve(model, sigma_scale: float | None = None) -> ResolvedModel:
    """The one resolve-and-calibrate step of offline, online and streaming inference.

    Args:
      model: a LoadedModel (its stored calibration: meta["sigma_scale"], meta["novelty"]), a (Config or
        ModelConfig, params) pair, or an (apply_fn, params) pair (tests, custom models).
      sigma_scale: when given, replaces the stored calibration (scale and novelty term; 1.0 = unscaled).
    """
    if hasattr(model, "params") and hasattr(model, "config"):
        cfg, params = model.config, model.params
    else:
        cfg, params = model
    cal = calibration_of(model) if sigma_scale is None else SigmaCalibration(float(sigma_scale), None)
    if callable(cfg) and not hasattr(cfg, "input_dim") and not hasattr(cfg, "model"):
        return ResolvedModel(cfg, None, params, cal, None)
    mcfg = getattr(cfg, "model", cfg)
    return ResolvedModel(model_apply_fn(mcfg), mcfg.input_dim, params, cal, cfg)


def sigma_factor(cal: SigmaCalibration, x, num_outputs: int | None = None) -> tuple[jax.Array, jax.Array | None]:
    """(factor, input distance) of a calibration: calibrated sigma = factor * sigma.

    factor is cal.scale, or with a novelty term cal.scale * max(d, 1) ** alpha of shape (..., 1) for (..., D)
    inputs x, times the (O,) per-component joint factors when the calibration has them (`num_outputs` O is then
    required); the distance d is (...) or None without a novelty term. Works under jit (traced scale/novelty).
    """
    g = 1.0
    if cal.joint_scales is not None:
        if num_outputs is None:
            raise ValueError("sigma_factor: a calibration with joint_scales needs num_outputs")
        g = joint_factor(cal.joint_scales, num_outputs).reshape((1,) * (jnp.ndim(x) - 1) + (num_outputs,))
    if cal.novelty is None:
        return cal.scale * g, None
    dist = novelty.distance(cal.novelty, x)
    return cal.scale * novelty.factor_from_distance(dist, cal.novelty.alpha)[..., None] * g, dist


def calibrated_prediction(means, sigmas, cal: SigmaCalibration, x) -> Prediction:
    """Eq. 7-8 and the calibration (`sigma_factor`)."""
    mean, total, epi, ale = combine_mc(means, sigmas)
    f, dist = sigma_factor(cal, x, mean.shape[-1])
    return Prediction(mean, f * total, f * epi, f * ale, total, cal.scale, dist)


def calibrated_frames(means, sigmas, cal: SigmaCalibration, x) -> Prediction:
    """`calibrated_prediction` of one sequence from chunked windows: (M, L, O) means and sigmas with L >= T
    frames (the first T are the sequence's), x (T, D). Computed at the `bucket_length` of T (rows cut or padded
    by repeating the last frame) and cut back to T numpy frames, so that sequences of every length share the
    compiled ops."""
    T = x.shape[0]
    L = shapes.bucket_length(T, 64)
    means, sigmas = (shapes.pad_frames(np.asarray(a)[:, :L], L, axis=1) for a in (means, sigmas))
    p = calibrated_prediction(means, sigmas, cal, shapes.pad_frames(x, L))
    return Prediction(*(np.asarray(a)[:T] for a in p[:5]), p.sigma_scale,
                      None if p.input_distance is None else np.asarray(p.input_distance)[:T])


def predict_offline(
    model, x, mask=None, *, key: jax.Array | None = None, num_samples: int = 20,
    sigma_scale: float | None = None,
) -> Prediction:
    """Offline mode: whole (padded, masked) sequences in one batched MC-dropout call.

    Args:
      model: a `checkpoint.LoadedModel` (its stored calibration is applied: meta["sigma_scale"] and, when
        present, the input-novelty term meta["novelty"]), a (config, params) pair (config a `Config` or
        `ModelConfig`), or an (apply_fn, params) pair.
      x: (B, T, D) inputs; mask: (B, T) valid frames (padding at the end of rows), or None.
      key: dropout key (needed when num_samples > 1).
      num_samples: MC passes M; 1 = dropout off, aleatoric only.
      sigma_scale: overrides the stored calibration (scale and novelty term; 1.0 = unscaled).

    Returns:
      `Prediction` of (B, T, O) arrays.
    """
    apply_fn, dim, params, cal, _ = resolve(model, sigma_scale)
    check_mc_samples(num_samples, key)
    x = jnp.asarray(x, jnp.float32)
    if x.ndim != 3 or x.shape[-1] != (dim or x.shape[-1]):
        raise ValueError(f"expected inputs of shape (batch, time, {dim or 'D'}), got {x.shape}")
    if mask is not None:
        mask = jnp.asarray(mask, jnp.float32)
    means, sigmas = mc_dropout_sample(apply_fn, params, x, key, num_samples=num_samples, mask=mask)
    return calibrated_prediction(means, sigmas, cal, x)


def pad_windows(chunk: int, idx: np.ndarray, valid: np.ndarray, pos: np.ndarray):
    """Pads the window rows to a multiple of `chunk` by repeating the first window (its outputs are dropped).

    Args: idx (W, L) frame indices, valid (W, L) mask, pos (W,) the output frame's position in its window.
    Returns: (idx, valid float32, pos int32), each with W rounded up to a multiple of `chunk` rows.
    """
    pad = -idx.shape[0] % chunk
    idx = np.concatenate([idx, np.repeat(idx[:1], pad, axis=0)])
    valid = np.concatenate([valid, np.repeat(valid[:1], pad, axis=0)]).astype(np.float32)
    pos = np.concatenate([pos, np.repeat(pos[:1], pad)]).astype(np.int32)
    return idx, valid, pos


def window_indices(num_frames: int, past: int, future: int, length: int | None = None):
    """Left-aligned sliding windows [t - past, t + future], clipped to the sequence.

    Args:
      num_frames: T; past, future: window sizes (>= 0).
      length: window array length L (>= the longest window); default min(past + future + 1, T).

    Returns:
      idx (T, L) int frame indices (padding repeats the last frame), valid (T, L) bool, and
      pos (T,) the position of frame t inside its window.
    """
    if past < 0 or future < 0:
        raise ValueError(f"window sizes must be >= 0, got past={past}, future={future}")
    L = min(past + future + 1, num_frames) if length is None else length
    t = np.arange(num_frames)
    start = np.maximum(t - past, 0)
    end = np.minimum(t + future, num_frames - 1)
    idx = start[:, None] + np.arange(L)[None, :]
    valid = idx <= end[:, None]
    return np.minimum(idx, num_frames - 1), valid, t - start


@functools.partial(jax.jit, static_argnames=("apply_fn", "num_samples"))
def _online_chunk(apply_fn, params, xw, mw, pos, key, *, num_samples):
    means, sigmas = _sample(apply_fn, params, xw, key, num_samples, mw)  # (M, C, L, O)
    rows = jnp.arange(xw.shape[0])
    return means[:, rows, pos], sigmas[:, rows, pos]  # (M, C, O)


def predict_online(
    model, x, *, key: jax.Array | None = None, num_samples: int = 20, past: int = 130,
    future: int = 30, chunk: int = 64, sigma_scale: float | None = None, progress=None,
) -> Prediction:
    """Online mode: frame t from the window [t - past, t + future] (clipped at the edges).

    Windows are gathered on the host, batched `chunk` at a time through one jitted MC-dropout
    call, and each window contributes only its frame t. Window and chunk sizes are padded to
    `bucket_length` sizes (masked), so sequences of many lengths share few compiled shapes.
    Each chunk uses `fold_in(key, chunk_index)`.

    Args:
      model: as in `predict_offline`.
      x: (T, D) inputs of one sequence.
      key, num_samples, sigma_scale: as in `predict_offline`.
      past, future: window sizes in frames (paper: 130, 30).
      chunk: windows per batched call (memory: chunk * window * M activations).
      progress: optional callable(frames) called after each chunk (a progress bar's update).

    Returns:
      `Prediction` of (T, O) arrays.
    """
    apply_fn, dim, params, cal, _ = resolve(model, sigma_scale)
    check_mc_samples(num_samples, key)
    x = np.asarray(x, np.float32)
    if x.ndim != 2 or x.shape[-1] != (dim or x.shape[-1]) or x.shape[0] == 0:
        raise ValueError(f"expected inputs of shape (time, {dim or 'D'}), got {x.shape}")
    T = x.shape[0]
    L = min(past + future + 1, shapes.bucket_length(min(past + future + 1, T)))
    idx, valid, pos = window_indices(T, past, future, length=L)
    C = max(1, min(chunk, shapes.bucket_length(T)))
    idx, valid, pos = pad_windows(C, idx, valid, pos)
    means, sigmas = [], []
    for i, s in enumerate(range(0, idx.shape[0], C)):
        k = None if key is None else jax.random.fold_in(key, i)
        m, sg = _online_chunk(
            apply_fn, params, x[idx[s : s + C]], valid[s : s + C], pos[s : s + C], k,
            num_samples=num_samples,
        )
        means.append(m)
        sigmas.append(sg)
        if progress is not None:
            progress(min(C, T - s))
    return calibrated_frames(np.concatenate(means, axis=1), np.concatenate(sigmas, axis=1), cal, x)
