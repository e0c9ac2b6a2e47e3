"""Test-time body geometry perturbations: other bone lengths and sensors placed elsewhere on their segments."""

from __future__ import annotations

import functools
from collections.abc import Iterator

import jax
import jax.numpy as jnp

from imupose.core import configs
from imupose.geometry import features, skeleton
from imupose.simulation import sensors
from imupose.data.batch import Batch

# Sensors 0-3 sit on a line from their joint to the child joint (forearm: elbow -> wrist, lower leg:
# knee -> ankle) at these fractions of the bone (`sensors.SENSOR_OFFSETS`); head and pelvis are offset.
_ALONG_CHILD = (20, 21, 7, 8)
_ALONG_NOMINAL = (0.75, 0.75, 0.5, 0.5)


def random_geometry(key: jax.Array, bone_std: float, placement: float) -> tuple[jax.Array, jax.Array]:
    """A random body and sensor placement for one sequence.

    Bones: all offsets scale by a body factor 1 + bone_std * N(0, 1) times a per-bone factor
    1 + 0.5 bone_std * N(0, 1) (both clipped to [0.6, 1.4]). Sensors: forearm and lower-leg sensors
    slide along their bone to nominal + U(-placement, placement) of its length (clipped to
    [0.1, 1.0]); the head and pelvis sensors move by U(-0.1 placement, 0.1 placement) metres per axis.

    Args:
      key: PRNG key.
      bone_std: relative std of the bone lengths (0 = SMPL neutral).
      placement: placement jitter (0 = the nominal `sensors.SENSOR_OFFSETS`).

    Returns:
      offsets (24, 3) and sensor offsets (6, 3), metres, for `synthesize_with_geometry`.
    """
    k_body, k_bone, k_along, k_free = jax.random.split(key, 4)
    base = jnp.asarray(skeleton.OFFSETS, jnp.float32)
    body = jnp.clip(1.0 + bone_std * jax.random.normal(k_body, ()), 0.6, 1.4)
    per_bone = jnp.clip(1.0 + 0.5 * bone_std * jax.random.normal(k_bone, (base.shape[0], 1)), 0.6, 1.4)
    offsets = base * body * per_bone
    frac = jnp.asarray(_ALONG_NOMINAL, jnp.float32) + jax.random.uniform(
        k_along, (4,), jnp.float32, -placement, placement)
    frac = jnp.clip(frac, 0.1, 1.0)
    along = frac[:, None] * offsets[jnp.asarray(_ALONG_CHILD)]
    free = jnp.asarray(sensors.SENSOR_OFFSETS[4:], jnp.float32) + jax.random.uniform(
        k_free, (2, 3), jnp.float32, -0.1 * placement, 0.1 * placement)
    return offsets, jnp.concatenate([along, free], axis=0)


def synthesize_with_geometry(local_rot: jax.Array, fps: float, offsets: jax.Array,
                             sensor_offsets: jax.Array, trans=None) -> sensors.SensorData:
    """`sensors.synthesize` on a body with other bone `offsets` (24, 3) and sensor placements (6, 3).

    Orientations do not depend on either (a sensor turns with its segment wherever it sits on it);
    accelerations do.

    Args:
      local_rot: (T, 24, 3, 3) local rotations; fps: Hz; trans: (T, 3) or None.
    """
    grot, gpos = skeleton.forward_kinematics(local_rot, offsets=offsets, root_pos=trans)
    ori = sensors.sensor_orientations(grot)
    joint = jnp.take(gpos, jnp.asarray(skeleton.SENSOR_JOINTS), axis=-2)
    pos = joint + jnp.einsum("...sij,sj->...si", ori, sensor_offsets)
    return sensors.SensorData(ori=ori, acc=sensors.sensor_accelerations(pos, fps, axis=-3))


def batch_with_geometry(key: jax.Array, rot: jax.Array, mask: jax.Array, *, data_cfg: configs.DataConfig,
                        fps: float, bone_std: float, placement: float) -> Batch:
    """Clean model inputs and targets of (B, T, 24, 3, 3) motion windows, each row with its own random body
    and sensor placement (`random_geometry`); targets are the unchanged local rotations."""
    def one(k, r):
        off, soff = random_geometry(k, bone_std, placement)
        return synthesize_with_geometry(r, fps, off, soff)

    sd = jax.vmap(one)(jax.random.split(key, rot.shape[0]), rot)
    x = features.model_inputs(sd.ori, data_cfg, fps, acc=sd.acc if data_cfg.use_acc else None)
    y = features.targets(rot, data_cfg.output_kind)
    aux = features.aux_targets(x, data_cfg) if data_cfg.use_rate else jnp.zeros(x.shape[:-1] + (0,), x.dtype)
    m = mask.astype(x.dtype)[..., None]
    return Batch(x=x * m, y=y * m, mask=mask.astype(x.dtype), aux=aux * m)


@functools.cache
def _batch_fn(data_cfg: configs.DataConfig, fps: float):
    # bone_std and placement stay traced: one compile serves every perturbation strength.
    return jax.jit(functools.partial(batch_with_geometry, data_cfg=data_cfg, fps=fps))


def make_eval_batches(cfg: configs.Config, bank, split: str = "test", *, bone_std: float = 0.0,
                      placement: float = 0.0, seed: int = 0, batch_size: int = 4) -> Iterator[tuple]:
    """`data.make_eval_batches` with a random body and sensor placement per clip (seeded).

    With bone_std = placement = 0 the inputs equal the clean ones of `data.make_eval_batches`.

    Yields:
      (Batch, data.EvalBatch) pairs, rows padded to `batch_size` and frames to `infer.bucket_length`.
    """
    from imupose.data import pipeline as data

    make = _batch_fn(cfg.data, float(bank.fps))
    strength = {"bone_std": jnp.float32(bone_std), "placement": jnp.float32(placement)}
    key = jax.random.key(seed)
    for i, ev in enumerate(data.bucketed_sequence_batches(bank, split, batch_size)):
        yield make(jax.random.fold_in(key, i), ev.rot, ev.mask, **strength), ev
