"""The resumable training loop: early stopping, evaluation, checkpointing, Ctrl-C handling (`imupose train`)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import pathlib
import shutil
import signal
import sys
import threading
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from imupose.core import configs, limits
from imupose.core.errors import InputError
from imupose.data import pipeline as data_lib
from imupose.training import checkpoint, clip_record, continuation, parallel, workdir_lock
from imupose.training import state as state_lib
from imupose.training import step as step_lib

log = logging.getLogger(__name__)

LOG_EVERY = 100  # steps between "train" lines in metrics.jsonl (evaluations always log)


@dataclasses.dataclass
class _Progress:
    """Loop position and early-stopping state, saved in every checkpoint's meta."""

    epoch: int = 0
    batch_in_epoch: int = 0
    best_val_loss: float = math.inf  # the val loss at best_step
    best_score: float = math.inf  # train.select_on at best_step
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
        "best_score": checkpoint.finite_or_big(p.best_score), "select_on": cfg.train.select_on,
        "bad_evals": p.bad_evals, "evals": p.evals, "config": configs.to_dict(cfg),
        **checkpoint.encoding_info(cfg),
    }


def _progress_from_meta(meta: dict) -> _Progress:
    return _Progress(
        epoch=int(meta["epoch"]), batch_in_epoch=int(meta["batch_in_epoch"]),
        best_val_loss=float(meta["best_val_loss"]), best_step=int(meta["best_step"]),
        best_score=float(meta.get("best_score", meta["best_val_loss"])),
        bad_evals=int(meta["bad_evals"]), evals=int(meta.get("evals", 0)),
    )


def _init_params_from(state: state_lib.TrainState, init_from) -> state_lib.TrainState:
    loaded = checkpoint.load_weights(init_from)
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
    """metrics.jsonl; None: no file (the processes other than 0 of a multi-process run, which log the same)."""

    def __init__(self, path: pathlib.Path | None):
        self.f = None if path is None else open(path, "a")  # noqa: SIM115 - closed in train_and_evaluate

    def write(self, record: dict) -> None:
        if self.f is not None:
            self.f.write(json.dumps(record, sort_keys=True) + "\n")
            self.f.flush()

    def close(self) -> None:
        if self.f is not None:
            self.f.close()


def _progress_bar(total: int | None, initial: int):
    if not sys.stderr.isatty():
        return None
    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, leave=True)


SELECT_ON = {"val_mpjae": "mpjae_deg", "val_loss": "val_loss"}  # train.select_on -> the evaluation's key


def selection_score(metrics: dict, select_on: str) -> float:
    """The value `train.select_on` picks the best step by (lower is better) from one evaluation's metrics."""
    if select_on not in SELECT_ON:
        raise InputError(f"train.select_on: choose {' or '.join(SELECT_ON)}, got {select_on!r}")
    return float(metrics[SELECT_ON[select_on]])


def eval_line(record: dict, best_step: int, max_minutes: float = 0.0, select_on: str = "val_mpjae") -> str:
    """One line of progress per evaluation, e.g. "[train] step 1000 (epoch 5) 12.8 of 95 min, 2.43 steps/s:
    val loss -2.848e+04, val MPJAE 6.80 deg; best step 1000 (on val MPJAE)". time_s counts from this run's start,
    as `train.max_minutes` does."""
    minutes = f"{record['time_s'] / 60:.1f}" + (f" of {max_minutes:g}" if max_minutes else "")
    val = f"val loss {record['val_loss']:.4g}"
    if "val_mpjae_deg" in record:
        val += f", val MPJAE {record['val_mpjae_deg']:.2f} deg"
    return (f"[train] step {record['step']} (epoch {record['epoch']}) {minutes} min, "
            f"{record['steps_per_s']:.2f} steps/s: {val}; best step {best_step} "
            f"(on {select_on.replace('val_mpjae', 'val MPJAE').replace('val_loss', 'val loss')})")


def _report(bar, line: str) -> None:
    """Above the progress bar on a terminal; a plain stderr line in logs and batch jobs (no bar there)."""
    if bar is not None:
        bar.write(line, file=sys.stderr)
    else:
        print(line, file=sys.stderr, flush=True)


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
      init_from: a checkpoint (anything `checkpoint.load_weights` accepts) whose params start a fresh run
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
    state = state_lib.create_train_state(init_key, cfg)
    # Data-parallel over all devices when there are several and the batch divides evenly (imupose.training.parallel;
    # IMUPOSE_DATA_PARALLEL=0 turns it off); the step function itself is the same pure `train_step`.
    step_fn = parallel.train_step_for(tc.batch_size) or step_lib.TRAIN_STEP
    # Evaluation does not depend on the training settings: normalise them so that runs differing only
    # in limits share one compiled eval step.
    eval_cfg = dataclasses.replace(cfg, train=configs.TrainConfig())
    schedule = state_lib.learning_rate_schedule(tc)
    num_batches = source.num_train_batches()
    if num_batches <= 0:
        raise InputError("no training batches: the source's train split is empty")
    val_batches = source.val_batches()
    _check_resumable(workdir, cfg)  # a different model in WORKDIR fails before anything is written there
    workdir.mkdir(parents=True, exist_ok=True)
    primary = jax.process_index() == 0  # multi-process: process 0 alone writes the run's files (Orbax: all)
    mlog = _MetricsLog(workdir / "metrics.jsonl" if primary else None)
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
            c = continuation.continue_state(state, continue_from)
            state = c.state
            p.epoch, p.batch_in_epoch = c.epoch, c.batch_in_epoch
            log.info("continuing %s from step %d (%s)", c.path, c.step, c.kind)
            mlog.write({"type": "continued", "from": c.path, "kind": c.kind, "step": c.step})
        elif init_from is not None:
            state = _init_params_from(state, init_from)
        if primary:
            checkpoint.write_run_files(workdir, cfg)
            ref = continue_from if continue_from is not None else init_from
            clip_record.record_training(workdir, getattr(source, "bank", None),
                                        inherit_from=None if ref is None else checkpoint.resolve(ref))
        step = int(state.step)
        last_saved = latest if latest is not None else -1
        t_start = time.monotonic()
        t_last, step_last = t_start, step
        pending: list[dict] = []
        bar = _progress_bar(tc.max_steps or None, step)

        def do_eval() -> bool:
            """Evaluates, logs, checkpoints; True when early stopping triggers."""
            nonlocal last, last_saved, t_last, step_last
            # Every process validates on the whole val set with its own copy of the (replicated) parameters.
            last = step_lib.evaluate(step_lib.eval_fn(eval_cfg), parallel.host_local(state.params), val_batches, cfg)
            p.evals += 1
            score = selection_score(last, tc.select_on)
            if score < p.best_score:
                p.best_score, p.best_val_loss, p.best_step, p.bad_evals = score, last["val_loss"], step, 0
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
            _report(bar, eval_line(record, p.best_step, tc.max_minutes, tc.select_on))
            checkpoint.save(mngr, step, state, _meta(cfg, step, p, num_batches), last["val_loss"], score,
                            last["mpjae_deg"])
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
                stop = parallel.agreed_stop(stop)  # multi-process: a signal to one stops all at this step
                if stop:
                    break
                for raw in source.train_epoch(p.epoch, start=p.batch_in_epoch):
                    if signals.signum is not None:
                        stop = "interrupted"
                    elif tc.max_steps and step >= tc.max_steps:
                        stop = "max_steps"
                    elif tc.max_minutes and time.monotonic() - t_start > 60.0 * tc.max_minutes:
                        stop = "max_minutes"
                    stop = parallel.agreed_stop(stop)  # multi-process: clocks and signals differ per process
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
                signum = signal.SIGTERM if signals.signum is None else signals.signum  # None: another process's
                mlog.write({"type": "interrupted", "step": step, "signal": signal.Signals(signum).name})
                raise Interrupted(signum, step, workdir)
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
        "best_step": best_step, "best_val_loss": p.best_val_loss, "best_score": p.best_score,
        "select_on": tc.select_on, "workdir": str(workdir), "steps": step,
        "epochs": epochs, "stop_reason": stop, "last": last, "state": state,
    }


def _mean_metrics(ms: list[dict]) -> dict:
    if not ms:
        return {}
    host = jax.device_get(ms)
    return {k: float(np.mean([m[k] for m in host])) for k in host[0]}


def run_training(cfg: configs.Config, workdir, data=None, init_from=None, continue_from=None) -> dict:
    """`imupose train`: builds the data source (a bank path, or None = procedural motion) and trains."""
    parallel.maybe_initialize_distributed()  # multi-host runs (IMUPOSE_DISTRIBUTED=1), before any computation
    if init_from is not None and continue_from is not None:
        raise InputError("--init-from and --continue-from: give one (fine-tune from weights, or continue a run)")
    if not checkpoint.ckpt_dir(workdir).is_dir():  # a bad source fails before anything is written to WORKDIR
        if init_from is not None:
            checkpoint.load_weights(init_from)
        if continue_from is not None:
            continuation.check_source(continue_from)
    source = data_lib.make_source(cfg, data)
    workdir = pathlib.Path(workdir)
    created = not workdir.exists()
    workdir.mkdir(parents=True, exist_ok=True)
    before = set(os.listdir(workdir))
    try:
        # One training per workdir (a second one refuses, naming the first one's process id).
        with workdir_lock.hold(workdir) if jax.process_index() == 0 else contextlib.nullcontext():
            try:
                return train_and_evaluate(cfg, workdir, source, init_from=init_from, continue_from=continue_from)
            except BaseException:
                # Under the lock (process 0's, which alone cleans up): only this run's files are removed (its lock too).
                if jax.process_index() == 0 and not _has_checkpoint(workdir):
                    _remove_new_entries(workdir, before)
                raise
    except BaseException:
        left = [p.name for p in workdir.iterdir()] if created and jax.process_index() == 0 else None
        if left in ([], [workdir_lock.LOCK_NAME]):
            shutil.rmtree(workdir, ignore_errors=True)  # a run that failed before its first checkpoint leaves nothing
        raise


def _remove_new_entries(workdir: pathlib.Path, keep: set[str]) -> None:
    """Removes what a failed run wrote into `workdir` (metrics.jsonl, an empty ckpt/, ...): every entry not in
    `keep`, the names that were there before it started."""
    for name in sorted(set(os.listdir(workdir)) - keep):
        q = workdir / name
        if q.is_dir() and not q.is_symlink():
            shutil.rmtree(q, ignore_errors=True)
        else:
            q.unlink(missing_ok=True)


def _has_checkpoint(workdir: pathlib.Path) -> bool:
    """Whether `workdir` holds a saved checkpoint step (anything in ckpt/ named by a number, or moved aside)."""
    d = checkpoint.ckpt_dir(workdir)
    try:
        return any(c.name.split("-")[-1].isdigit() or c.name.startswith("corrupt-") for c in d.iterdir())
    except OSError:
        return False
