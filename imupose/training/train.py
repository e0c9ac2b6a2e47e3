"""Training: Gaussian NLL (eq. 6), the jitted train/eval steps and the resumable training loop."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import math
import pathlib
import shutil
import signal
import sys
import threading
import time
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax.training import train_state
from tqdm import tqdm

from imupose.training import checkpoint, workdir_lock
from imupose.core import configs, limits
from imupose.geometry import features, rotations
from imupose.network import model
from imupose.data.batch import Batch
from imupose.core.errors import InputError

log = logging.getLogger(__name__)

TrainState = train_state.TrainState
LOG_EVERY = 100  # steps between "train" lines in metrics.jsonl (evaluations always log)


# ----------------------------------------------------------------------------- losses


def _masked_sum(per_component: jax.Array, mask: jax.Array) -> jax.Array:
    """(B,) sum over valid frames and components of a (B, T, C) array."""
    return jnp.sum(jnp.sum(per_component, axis=-1) * mask, axis=-1)


def nll_per_sequence(mean, sigma, y, mask) -> jax.Array:
    """(B,) eq. 6 for each subsequence: sum over valid frames t and components j of
    (y - mu)^2 / sigma^2 + ln sigma^2."""
    z = (y - mean) / sigma
    return _masked_sum(z * z + 2.0 * jnp.log(sigma), mask)


def gaussian_nll(mean: jax.Array, sigma: jax.Array, y: jax.Array, mask: jax.Array) -> jax.Array:
    """Gaussian negative log-likelihood with diagonal covariance, as the training loss.

    Per subsequence the sum over its valid frames and all components of (y - mu)^2 / sigma^2 + ln sigma^2
    (the constant ln 2 pi and the factor 1/2 are dropped, as in the paper), then the mean over the batch.
    The scale (sum over frames, not mean) is the paper's; it matters because gradients are clipped to
    global norm 1.

    Args:
      mean, sigma, y: (B, T, O) float32; sigma > 0.
      mask: (B, T) float32, 1 for valid frames.

    Returns:
      () float32 loss.

    References:
      Butt et al. 2021, eq. 6.
    """
    return jnp.mean(nll_per_sequence(mean, sigma, y, mask))


def aux_loss(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Auxiliary rate reconstruction: squared error summed over valid frames and components, mean over
    the batch (the same scale as `gaussian_nll`)."""
    d = pred - target
    return jnp.mean(_masked_sum(d * d, mask))


# ----------------------------------------------------------------------------- state and steps


@dataclasses.dataclass(frozen=True)
class ModelFn:
    """`TrainState.apply_fn`: model.apply bound to the model config, plus the loss settings.

    A frozen dataclass (hashable, equal by value) rather than a closure, so the static part of the state
    compares equal across restores and runs and the jitted step is traced once; the step reads the aux
    weight from it, which keeps `train_step(state, batch, key)` a pure function of its arguments.
    """

    model: configs.ModelConfig
    aux_weight: float = 1.0

    def __call__(self, params, x, **kwargs) -> model.ModelOutput:
        return model.apply(params, x, config=self.model, **kwargs)


def make_optimizer(tc: configs.TrainConfig) -> optax.GradientTransformation:
    """clip_by_global_norm(clip_norm) then Adam with a staircase exponential learning-rate decay."""
    return _optimizer(tc.learning_rate, tc.decay_rate, tc.decay_steps, tc.clip_norm)


@functools.cache
def _optimizer(lr: float, decay_rate: float, decay_steps: int, clip_norm: float) -> optax.GradientTransformation:
    # One object per setting: `tx` is static in the TrainState, so runs with equal optimizer settings
    # (a resumed run, tests) share the jitted step instead of recompiling it.
    tc = configs.TrainConfig(learning_rate=lr, decay_rate=decay_rate, decay_steps=decay_steps, clip_norm=clip_norm)
    return optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(learning_rate_schedule(tc)))


def learning_rate_schedule(tc: configs.TrainConfig) -> optax.Schedule:
    """lr * decay_rate ** floor(step / decay_steps) (paper: 1e-3, 0.9 every 5000 steps)."""
    base = optax.exponential_decay(
        init_value=tc.learning_rate, transition_steps=tc.decay_steps, decay_rate=tc.decay_rate, staircase=True
    )
    # optax mixes the int32 count with Python floats, which strict dtype promotion rejects.
    return lambda count: base(jnp.asarray(count, jnp.float32))


def create_train_state(key: jax.Array, cfg: configs.Config) -> TrainState:
    """Fresh parameters (`model.init`) and optimizer state for `cfg`."""
    params = model.init(key, cfg.model)
    fn = ModelFn(cfg.model, float(cfg.train.aux_weight))
    return TrainState.create(apply_fn=fn, params=params, tx=make_optimizer(cfg.train))


def _loss(params, apply_fn: ModelFn, batch: Batch, key: jax.Array):
    out = apply_fn(params, batch.x, deterministic=False, key=key, mask=batch.mask)
    nll = gaussian_nll(out.mean, out.sigma, batch.y, batch.mask)
    loss = nll
    metrics = {"nll": nll}
    if out.aux is not None:
        a = aux_loss(out.aux, batch.aux, batch.mask)
        loss = loss + apply_fn.aux_weight * a
        metrics["aux_loss"] = a
    err = (out.mean - batch.y) ** 2
    frames = jnp.maximum(jnp.sum(batch.mask), 1.0)
    metrics["mse"] = jnp.sum(_masked_sum(err, batch.mask)) / (frames * err.shape[-1])
    metrics["loss"] = loss
    return loss, metrics


def train_step(state: TrainState, batch: Batch, key: jax.Array) -> tuple[TrainState, dict]:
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
        "nll_sum": jnp.sum(nll_per_sequence(out.mean, out.sigma, batch.y, mask) * rows),
        "se_sum": jnp.sum(_masked_sum((out.mean - batch.y) ** 2, mask)),
        "sequences": jnp.sum(rows),
        "frames": frames,
        "components": frames * out.mean.shape[-1],
    }
    if out.aux is not None:
        sums["aux_sum"] = jnp.sum(_masked_sum((out.aux - batch.aux) ** 2, mask) * rows)
    kind = config.data.output_kind
    ang = rotations.geodesic_angle(features.targets_to_rotations(out.mean, kind),
                                   features.targets_to_rotations(batch.y, kind))  # (B, T, J)
    sums["angle_sum_deg"] = jnp.sum(_masked_sum(jnp.degrees(ang), mask))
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


# ----------------------------------------------------------------------------- the loop


@dataclasses.dataclass
class _Progress:
    """Loop position and early-stopping state, saved in every checkpoint's meta."""

    epoch: int = 0
    batch_in_epoch: int = 0
    best_val_loss: float = math.inf
    best_step: int = -1
    bad_evals: int = 0
    evals: int = 0


def _meta(cfg: configs.Config, step: int, p: _Progress, num_batches: int) -> dict:
    epoch, b = p.epoch, p.batch_in_epoch
    if b >= num_batches:  # an epoch that just ended: resume at the start of the next one
        epoch, b = epoch + 1, 0
    return {
        "step": step, "epoch": epoch, "batch_in_epoch": b,
        "best_val_loss": checkpoint.finite_or_big(p.best_val_loss), "best_step": p.best_step,
        "bad_evals": p.bad_evals, "evals": p.evals, "config": configs.to_dict(cfg),
        **checkpoint.encoding_info(cfg),
    }


def _progress_from_meta(meta: dict) -> _Progress:
    return _Progress(
        epoch=int(meta["epoch"]), batch_in_epoch=int(meta["batch_in_epoch"]),
        best_val_loss=float(meta["best_val_loss"]), best_step=int(meta["best_step"]),
        bad_evals=int(meta["bad_evals"]), evals=int(meta.get("evals", 0)),
    )


def _init_params_from(state: TrainState, init_from) -> TrainState:
    loaded = checkpoint.load_model(init_from)
    want = jax.tree.map(jnp.shape, state.params)
    got = jax.tree.map(jnp.shape, loaded.params)
    if jax.tree.structure(want) != jax.tree.structure(got) or want != got:
        raise InputError(f"--init-from {init_from}: its model ({loaded.config.name}) has different layer sizes")
    params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), loaded.params)
    return state.replace(params=params)


def _check_resumable(workdir: pathlib.Path, cfg: configs.Config) -> None:
    saved = checkpoint.ckpt_dir(workdir) / "config.json"
    if not saved.is_file():
        return
    try:
        old = configs.from_dict(limits.loads_json(saved.read_text(), str(saved)))
    except (ValueError, KeyError, TypeError, OSError):
        return
    if old.model != cfg.model:
        raise InputError(
            f"{workdir}: has checkpoints of a different model ({old.name}: {old.model}); use a new --workdir "
            f"(or --init-from {workdir} in a new workdir to fine-tune)"
        )


class Interrupted(KeyboardInterrupt):
    """Training stopped by SIGINT (Ctrl-C) or SIGTERM, after the current step was checkpointed.

    Attributes: signum (the signal), step (the checkpointed step), workdir. Running the same command again
    resumes from that step exactly (the data position is in the checkpoint's meta).
    """

    def __init__(self, signum: int, step: int, workdir):
        self.signum, self.step, self.workdir = int(signum), int(step), str(workdir)
        super().__init__(f"{signal.Signals(self.signum).name} at step {self.step}; checkpoint saved in "
                         f"{checkpoint.ckpt_dir(workdir)}; run the same command again to resume")


class _StopSignals:
    """While active (main thread only), SIGINT and SIGTERM set `signum` instead of stopping the process, so the
    loop can finish its step and checkpoint; a second signal raises KeyboardInterrupt at once."""

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                try:
                    self._old[s] = signal.signal(s, self._handle)
                except (ValueError, OSError):  # e.g. an embedded interpreter
                    pass
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False


class _MetricsLog:
    def __init__(self, path: pathlib.Path):
        self.f = open(path, "a")  # noqa: SIM115 - kept open for the run, closed in train_and_evaluate

    def write(self, record: dict) -> None:
        self.f.write(json.dumps(record, sort_keys=True) + "\n")
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def _progress_bar(total: int | None, initial: int):
    if not sys.stderr.isatty():
        return None
    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, leave=True)


def train_and_evaluate(cfg: configs.Config, workdir, source, *, init_from=None, continue_from=None) -> dict:
    """Trains with early stopping, evaluating and checkpointing; resumes from WORKDIR's latest checkpoint.

    Keys: init_key, data_key, dropout_key split once from jax.random.key(cfg.train.seed); batch i uses
    fold_in(data_key, i) for augmentation and fold_in(dropout_key, i) for dropout. With the data position
    (epoch, batch in epoch) stored in each checkpoint, a resumed run follows the uninterrupted one exactly.

    Args:
      cfg: the run config (cfg.train: limits, evaluation interval, patience).
      workdir: output directory (see `imupose.training.checkpoint` for the layout).
      source: data source with train_epoch(epoch, start), num_train_batches(), make_batch(key, raw, augment),
        val_batches().
      init_from: a checkpoint (anything `checkpoint.load_model` accepts) whose params start a fresh run
        (fine-tuning: fresh Adam state, step 0, the learning rate from its start); ignored with a warning when
        WORKDIR already has checkpoints to resume from.
      continue_from: a training workdir or exported weights this run continues (`continuation.continue_state`:
        the whole float32 state of a workdir, else the weights with the step and schedule resumed at the
        recorded step); the step counter, `train.max_steps` (an absolute step) and the schedule continue from
        there, and the data position with a workdir's state (on the same bank the run then equals the
        uninterrupted one); early stopping starts anew. Ignored with a warning when WORKDIR has checkpoints to resume from.

    Returns:
      dict: best_step, best_val_loss, workdir, steps (final step), epochs (completed), stop_reason, last
      (the last evaluation's metrics), state (final TrainState).
    """
    tc = cfg.train
    workdir = pathlib.Path(workdir)
    key = jax.random.key(tc.seed)
    init_key, data_key, dropout_key = jax.random.split(key, 3)
    del key
    state = create_train_state(init_key, cfg)
    # Data-parallel over all devices when there are several and the batch divides evenly (imupose.training.parallel;
    # IMUPOSE_DATA_PARALLEL=0 turns it off); the step function itself is the same pure `train_step`.
    from imupose.training import parallel  # lazy: parallel imports this module

    step_fn = parallel.train_step_for(tc.batch_size) or _TRAIN_STEP
    # Evaluation does not depend on the training settings: normalise them so that runs differing only
    # in limits share one compiled eval step.
    eval_cfg = dataclasses.replace(cfg, train=configs.TrainConfig())
    schedule = learning_rate_schedule(tc)
    num_batches = source.num_train_batches()
    if num_batches <= 0:
        raise InputError("no training batches: the source's train split is empty")
    val_batches = source.val_batches()
    _check_resumable(workdir, cfg)  # a different model in WORKDIR fails before anything is written there
    workdir.mkdir(parents=True, exist_ok=True)
    mlog = _MetricsLog(workdir / "metrics.jsonl")
    p = _Progress()
    last = {}
    with checkpoint.open_manager(workdir) as mngr:
        latest = mngr.latest_step()
        if latest is not None:
            _check_resumable(workdir, cfg)
            # The newest readable step; damaged newer ones are moved aside with a warning, never used.
            state, meta, latest = checkpoint.restore_latest(mngr, state)
            p = _progress_from_meta(meta)
            if init_from is not None or continue_from is not None:
                warnings.warn(f"{workdir}: resuming from step {latest}; --init-from/--continue-from "
                              f"{init_from or continue_from} ignored", stacklevel=2)
            log.info("resuming from %s at step %d (epoch %d, batch %d)", workdir, latest, p.epoch, p.batch_in_epoch)
        elif continue_from is not None:
            from imupose.training import continuation

            c = continuation.continue_state(state, continue_from)
            state = c.state
            p.epoch, p.batch_in_epoch = c.epoch, c.batch_in_epoch
            log.info("continuing %s from step %d (%s)", c.path, c.step, c.kind)
            mlog.write({"type": "continued", "from": c.path, "kind": c.kind, "step": c.step})
        elif init_from is not None:
            state = _init_params_from(state, init_from)
        checkpoint.write_run_files(workdir, cfg)
        step = int(state.step)
        last_saved = latest if latest is not None else -1
        t_start = time.monotonic()
        t_last, step_last = t_start, step
        pending: list[dict] = []
        bar = _progress_bar(tc.max_steps or None, step)

        def do_eval() -> bool:
            """Evaluates, logs, checkpoints; True when early stopping triggers."""
            nonlocal last, last_saved, t_last, step_last
            last = evaluate(_eval_fn(eval_cfg), state.params, val_batches, cfg)
            p.evals += 1
            if last["val_loss"] < p.best_val_loss:
                p.best_val_loss, p.best_step, p.bad_evals = last["val_loss"], step, 0
            else:
                p.bad_evals += 1
            now = time.monotonic()
            train_avg = _mean_metrics(pending)
            pending.clear()
            record = {
                "type": "eval", "step": step, "epoch": p.epoch, "lr": float(schedule(step)),
                "steps_per_s": (step - step_last) / max(now - t_last, 1e-9), "time_s": now - t_start,
                **{f"val_{k}" if k != "val_loss" else k: v for k, v in last.items()},
                **{f"train_{k}": v for k, v in train_avg.items()},
            }
            t_last, step_last = now, step
            mlog.write(record)
            checkpoint.save(mngr, step, state, _meta(cfg, step, p, num_batches), last["val_loss"])
            last_saved = step
            return p.bad_evals >= tc.patience

        stop = None
        signals = _StopSignals()
        try:
            signals.__enter__()
            while stop is None:
                if signals.signum is not None:
                    stop = "interrupted"
                elif p.bad_evals >= tc.patience and p.evals > 0:
                    stop = "early_stopping"
                elif p.epoch >= tc.max_epochs:
                    stop = "max_epochs"
                if stop:
                    break
                for raw in source.train_epoch(p.epoch, start=p.batch_in_epoch):
                    if signals.signum is not None:
                        stop = "interrupted"
                    elif tc.max_steps and step >= tc.max_steps:
                        stop = "max_steps"
                    elif tc.max_minutes and time.monotonic() - t_start > 60.0 * tc.max_minutes:
                        stop = "max_minutes"
                    if stop:
                        break
                    batch = source.make_batch(jax.random.fold_in(data_key, step), raw, augment=True)
                    state, m = step_fn(state, batch, dropout_key)
                    step += 1
                    p.batch_in_epoch += 1
                    pending.append(m)
                    if bar is not None and step % 10 == 0:
                        bar.update(10)
                        bar.set_postfix(loss=f"{float(m['loss']):.3f}")
                    if step % LOG_EVERY == 0 and (not tc.eval_every or step % tc.eval_every):
                        mlog.write({"type": "train", "step": step, "epoch": p.epoch,
                                    **{f"train_{k}": v for k, v in _mean_metrics(pending[-LOG_EVERY:]).items()}})
                    if tc.eval_every and step % tc.eval_every == 0 and do_eval():
                        stop = "early_stopping"
                        break
                else:
                    p.epoch += 1
                    p.batch_in_epoch = 0
                    if not tc.eval_every and do_eval():
                        stop = "early_stopping"
            if stop == "interrupted":
                # Checkpoint the current step without evaluating (an extra evaluation would change the
                # early-stopping state, and a resumed run must follow the uninterrupted one exactly); its
                # val_loss is "unknown" (big), so it is kept as the latest checkpoint but never the best.
                if last_saved != step:
                    checkpoint.save(mngr, step, state, _meta(cfg, step, p, num_batches), math.inf)
                mngr.wait_until_finished()
                mlog.write({"type": "interrupted", "step": step, "signal": signal.Signals(signals.signum).name})
                raise Interrupted(signals.signum, step, workdir)
            if last_saved != step:
                do_eval()
            mngr.wait_until_finished()
            best_step = mngr.best_step()
        finally:
            signals.__exit__(None, None, None)
            if bar is not None:
                bar.close()
            mlog.close()
    if not last and best_step is not None:  # resumed a finished run: nothing new was evaluated
        last = {"val_loss": p.best_val_loss}
    epochs = p.epoch + (1 if p.batch_in_epoch >= num_batches else 0)
    return {
        "best_step": best_step, "best_val_loss": p.best_val_loss, "workdir": str(workdir), "steps": step,
        "epochs": epochs, "stop_reason": stop, "last": last, "state": state,
    }


_TRAIN_STEP = jax.jit(train_step, donate_argnums=0)
_EVAL_STEP = jax.jit(eval_step, static_argnames="config")


def _eval_fn(eval_cfg: configs.Config):
    return lambda params, batch, _config: _EVAL_STEP(params, batch, eval_cfg)


def _mean_metrics(ms: list[dict]) -> dict:
    if not ms:
        return {}
    host = jax.device_get(ms)
    return {k: float(np.mean([m[k] for m in host])) for k in host[0]}


def run_training(cfg: configs.Config, workdir, data=None, init_from=None, continue_from=None) -> dict:
    """`imupose train`: builds the data source (a bank path, or None = procedural motion) and trains."""
    # Lazy: the data pipeline pulls in the synthesis modules.
    from imupose.data import pipeline as data_lib
    from imupose.training import parallel

    parallel.maybe_initialize_distributed()  # multi-host runs (IMUPOSE_DISTRIBUTED=1), before any computation
    if init_from is not None and continue_from is not None:
        raise InputError("--init-from and --continue-from: give one (fine-tune from weights, or continue a run)")
    for given in (init_from, continue_from):
        if given is not None and not checkpoint.ckpt_dir(workdir).is_dir():
            checkpoint.resolve(given)  # a bad source fails before anything is written to WORKDIR
    source = data_lib.make_source(cfg, data)
    workdir = pathlib.Path(workdir)
    created = not workdir.exists()
    workdir.mkdir(parents=True, exist_ok=True)
    try:
        # One training per workdir (a second one refuses, naming the first one's process id).
        with workdir_lock.hold(workdir) if jax.process_index() == 0 else contextlib.nullcontext():
            return train_and_evaluate(cfg, workdir, source, init_from=init_from, continue_from=continue_from)
    except BaseException:
        if created and [p.name for p in workdir.iterdir()] in ([], [workdir_lock.LOCK_NAME]):
            shutil.rmtree(workdir, ignore_errors=True)  # a run that failed before writing leaves nothing
        raise
