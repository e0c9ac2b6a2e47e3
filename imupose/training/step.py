"""The pure train and eval steps (jitted once here) and the exact aggregation of validation sums."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from imupose.core import configs
from imupose.core.errors import InputError
from imupose.data.batch import Batch
from imupose.geometry import features, rotations
from imupose.network import model
from imupose.training import losses
from imupose.training import state as state_lib


def _loss(params, apply_fn: state_lib.ModelFn, batch: Batch, key: jax.Array):
    out = apply_fn(params, batch.x, deterministic=False, key=key, mask=batch.mask)
    nll = losses.gaussian_nll(out.mean, out.sigma, batch.y, batch.mask)
    loss = nll
    metrics = {"nll": nll}
    if out.aux is not None:
        a = losses.aux_loss(out.aux, batch.aux, batch.mask)
        loss = loss + apply_fn.aux_weight * a
        metrics["aux_loss"] = a
    err = (out.mean - batch.y) ** 2
    frames = jnp.maximum(jnp.sum(batch.mask), 1.0)
    metrics["mse"] = jnp.sum(losses.masked_sum(err, batch.mask)) / (frames * err.shape[-1])
    metrics["loss"] = loss
    return loss, metrics


def train_step(state: state_lib.TrainState, batch: Batch, key: jax.Array) -> tuple[state_lib.TrainState, dict]:
    """One optimizer step; pure, so the caller jits it once (`donate_argnums=0`) and may shard the batch.

    Args:
      state: from `create_train_state` (its apply_fn carries the config).
      batch: a training `Batch`.
      key: the run's dropout key; the per-step key is fold_in(key, state.step), so a resumed run
        reproduces the dropout masks of an uninterrupted one.

    Returns:
      (new state, metrics: loss, nll, mse, grad_norm[, aux_loss], scalars on device).
    """
    step_key = jax.random.fold_in(key, state.step)
    grads, metrics = jax.grad(_loss, has_aux=True)(state.params, state.apply_fn, batch, step_key)
    metrics["grad_norm"] = optax.tree.norm(grads)
    # optax (adam's bias correction, schedules) mixes int32 step counts with Python floats, which the
    # tests' strict promotion rejects; the update itself is all float32, so allow standard promotion here.
    with jax.numpy_dtype_promotion("standard"):
        state = state.apply_gradients(grads=grads)
    return state, metrics


def eval_step(params, batch: Batch, config: configs.Config) -> dict:
    """Sums over one validation batch, so that batches aggregate exactly (see `summarize_eval`).

    Args:
      params: model parameters.
      batch: a `Batch` (rows with an all-zero mask are ignored).
      config: the run config (static under jit).

    Returns:
      dict of () float32 sums: nll_sum (eq. 6 per sequence, summed), aux_sum, se_sum (squared error),
      angle_sum_deg (geodesic angle between decoded predicted and true joint rotations, degrees), sequences,
      frames, components (frames x O), joint_frames.
    """
    out = model.apply(params, batch.x, config=config.model, deterministic=True, mask=batch.mask)
    mask = batch.mask
    rows = (jnp.sum(mask, axis=-1) > 0).astype(jnp.float32)
    frames = jnp.sum(mask)
    sums = {
        "nll_sum": jnp.sum(losses.nll_per_sequence(out.mean, out.sigma, batch.y, mask) * rows),
        "se_sum": jnp.sum(losses.masked_sum((out.mean - batch.y) ** 2, mask)),
        "sequences": jnp.sum(rows),
        "frames": frames,
        "components": frames * out.mean.shape[-1],
    }
    if out.aux is not None:
        sums["aux_sum"] = jnp.sum(losses.masked_sum((out.aux - batch.aux) ** 2, mask) * rows)
    kind = config.data.output_kind
    ang = rotations.geodesic_angle(features.targets_to_rotations(out.mean, kind),
                                   features.targets_to_rotations(batch.y, kind))  # (B, T, J)
    sums["angle_sum_deg"] = jnp.sum(losses.masked_sum(jnp.degrees(ang), mask))
    sums["joint_frames"] = frames * ang.shape[-1]
    return sums


def summarize_eval(sums: dict, config: configs.Config) -> dict:
    """Aggregated sums -> val_loss (NLL per sequence + aux weight x aux, the training scale), nll, mse
    (per component), mpjae_deg (mean geodesic joint angle, degrees)."""
    n = max(float(sums["sequences"]), 1.0)
    out = {"nll": float(sums["nll_sum"]) / n, "mse": float(sums["se_sum"]) / max(float(sums["components"]), 1.0)}
    loss = out["nll"]
    if "aux_sum" in sums:
        out["aux_loss"] = float(sums["aux_sum"]) / n
        loss += config.train.aux_weight * out["aux_loss"]
    out["val_loss"] = loss
    out["mpjae_deg"] = float(sums["angle_sum_deg"]) / max(float(sums["joint_frames"]), 1.0)
    return out


def evaluate(eval_fn, params, batches, config: configs.Config) -> dict:
    """Runs the jitted `eval_step` over batches and aggregates exactly."""
    total: dict[str, Any] = {}
    for b in batches:
        s = eval_fn(params, b, config)
        total = s if not total else jax.tree.map(jnp.add, total, s)
    if not total:
        raise InputError("no validation data: the source's val split is empty")
    return summarize_eval(jax.device_get(total), config)


TRAIN_STEP = jax.jit(train_step, donate_argnums=0)
EVAL_STEP = jax.jit(eval_step, static_argnames="config")


def eval_fn(eval_cfg: configs.Config):
    return lambda params, batch, _config: EVAL_STEP(params, batch, eval_cfg)
