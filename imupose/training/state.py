"""The train state: the model function with its loss settings, the optimizer and its learning-rate schedule."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import optax
from flax.training import train_state

from imupose.core import configs
from imupose.network import model

TrainState = train_state.TrainState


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
