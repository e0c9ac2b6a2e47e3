"""Continuing a training in a new run without restarting the optimisation (full float32 state, or the schedule)."""

from __future__ import annotations

import math
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from imupose.core import fileio
from imupose.core.errors import InputError
from imupose.training import checkpoint


class Continued(NamedTuple):
    """Where a continued run starts.

    state: the TrainState to train on from.
    kind: "state" (parameters, Adam moments, step and schedule position restored from a training workdir's
      float32 checkpoint) or "weights" (parameters from exported weights or a workdir whose optimiser state
      cannot be read; fresh Adam moments, step and learning-rate schedule resumed at the recorded step).
    step: the step the run continues from.
    path: the directory it came from.
    epoch, batch_in_epoch: the data position there ("state"; 0, 0 for "weights"): on the same bank the continued
      run then sees the data the uninterrupted one would have.
    """

    state: object
    kind: str
    step: int
    path: str
    epoch: int = 0
    batch_in_epoch: int = 0


def _state_from_workdir(root: pathlib.Path, state_like):
    """(state, step, meta) of the newest readable checkpoint of a training workdir (read only), or None."""
    try:
        with checkpoint.open_manager(root, read_only=True) as mngr:
            for s in sorted(mngr.all_steps(), reverse=True):
                if checkpoint.verify_step(checkpoint.step_dir(mngr, s)) is not None:
                    continue
                try:
                    state, meta = checkpoint.restore(mngr, s, state_like)
                except Exception:  # noqa: BLE001 - an unreadable step (or other shapes): try the next
                    continue
                return state, int(s), meta
    except InputError:
        return None
    return None


def with_schedule_step(opt_state, step: int):
    """`opt_state` with the learning-rate schedule's count set to `step` (`optax.ScaleByScheduleState`); Adam's
    own count stays as it is (0 for fresh moments, so its bias correction starts over with them)."""
    def set_count(s):
        if isinstance(s, optax.ScaleByScheduleState):
            return s._replace(count=jnp.asarray(step, s.count.dtype))
        return s

    return jax.tree.map(set_count, opt_state, is_leaf=lambda s: isinstance(s, optax.ScaleByScheduleState))


STEP_MAX = 2**31 - 1  # the step counter is a 32-bit JAX integer


def recorded_step(value, where) -> int:
    """The step recorded in exported weights' meta.json (None: 0), checked: a whole number 0 to 2^31-1.

    Raises:
      InputError: naming `where` and the value (a string, a fraction, a negative or huge number, NaN).
    """
    if value is None:
        return 0
    ok = isinstance(value, int) and not isinstance(value, bool)
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        ok, value = True, int(value)
    if not ok or not 0 <= value <= STEP_MAX:
        shown = repr(value)
        raise InputError(f"{where}: \"step\" must be a whole number from 0 to {STEP_MAX}, got "
                         f"{shown[:40] + '...' if len(shown) > 40 else shown}")
    return int(value)


def check_source(source) -> pathlib.Path:
    """The model directory of `source` (`checkpoint.resolve`), with the step recorded in exported weights'
    meta.json checked (`recorded_step`): what can be refused before anything is written to the new workdir."""
    p = checkpoint.resolve(source)
    meta = p / "meta.json"
    if (p / "params.npz").is_file() and meta.is_file():
        recorded_step(fileio.read_json(meta, "a model metadata JSON file", expect=dict).get("step"), meta)
    return p


def continue_state(state_like, source) -> Continued:
    """The TrainState a run continues from, `state_like` (a fresh state of the same model) filled from `source`.

    A training workdir (`runs/...`, kept outside git) gives its newest readable float32 checkpoint whole: the
    parameters, the optimiser state (Adam moments and the schedule's count) and the step, so the optimisation
    goes on as if never stopped. Exported weights (float16 `params.npz`, e.g. `imupose/weights/paper6`, which a
    fresh machine may have when the workdir is gone) or a workdir whose optimiser state cannot be read give the
    parameters (as float32) and the recorded step (`meta["step"]`, 0 when absent): the step counter and the
    learning-rate schedule resume there, with fresh Adam moments.

    Raises:
      InputError: `source` is not a model, its layer sizes differ from `state_like`'s, or its recorded step is
        not a whole number from 0 to 2^31-1 (`recorded_step`).
    """
    p = checkpoint.resolve(source)
    root = p.parent if p.name == checkpoint.CKPT_SUBDIR else p
    if checkpoint.ckpt_dir(root).is_dir():
        got = _state_from_workdir(root, state_like)
        if got is not None:
            state, step, meta = got
            return Continued(state, "state", step, str(root), int(meta.get("epoch", 0)),
                             int(meta.get("batch_in_epoch", 0)))
    loaded = checkpoint.load_weights(source)
    want = jax.tree.map(jnp.shape, state_like.params)
    have = jax.tree.map(jnp.shape, loaded.params)
    if jax.tree.structure(want) != jax.tree.structure(have) or want != have:
        raise InputError(f"--continue-from {source}: its model ({loaded.config.name}) has different layer sizes")
    step = recorded_step(loaded.meta.get("step"), pathlib.Path(loaded.meta.get("path", p)) / "meta.json")
    params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), loaded.params)
    state = state_like.replace(params=params, step=jnp.asarray(step, jnp.asarray(state_like.step).dtype),
                               opt_state=with_schedule_step(state_like.opt_state, step))
    return Continued(state, "weights", step, str(loaded.meta.get("path", p)))
