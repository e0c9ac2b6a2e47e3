"""Test-time body geometry perturbations: other bone lengths and sensors placed elsewhere on their segments."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from imupose.geometry import skeleton
from imupose.simulation import sensors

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


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BodyPerturbation:
    """Other bodies at test time (`random_geometry`): bone_std, the relative std of the bone lengths (0 = SMPL
    neutral), and placement, the sensor placement jitter (0 = the nominal `sensors.SENSOR_OFFSETS`).

    A pytree of two traced float32 scalars, so one compiled batch builder serves every strength.
    """

    bone_std: jax.Array
    placement: jax.Array

    @classmethod
    def of(cls, bone_std: float = 0.0, placement: float = 0.0) -> BodyPerturbation:
        return cls(jnp.float32(bone_std), jnp.float32(placement))


def synthesize_bodies(key: jax.Array, rot: jax.Array, fps: float, body: BodyPerturbation) -> sensors.SensorData:
    """Virtual sensors of (B, T, 24, 3, 3) motion windows, each row on its own random body and sensor placement
    (`random_geometry` with key split(key, B)[row]); the perturbation hook of `data.pipeline.batch_from_motion`.

    Returns:
      `sensors.SensorData` with ori (B, T, 6, 3, 3) and acc (B, T, 6, 3) in m/s^2.
    """
    def one(k, r):
        off, soff = random_geometry(k, body.bone_std, body.placement)
        return synthesize_with_geometry(r, fps, off, soff)

    return jax.vmap(one)(jax.random.split(key, rot.shape[0]), rot)
