"""Virtual IMUs on the SMPL-24 skeleton: sensor orientations, positions and accelerations."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from imupose.core.smpl import GRAVITY, NUM_SENSORS  # noqa: F401 (sensors.GRAVITY, sensors.NUM_SENSORS)
from imupose.geometry import skeleton


# Where each virtual sensor sits, in its segment's frame (metres): p_w = pos_j + R_w_j @ o_j, so
# the sensor moves rigidly with its segment j = SENSOR_JOINTS[s].
#   forearms: 3/4 of the way from elbow to wrist (the paper's "wrist (forearm)" strap);
#   lower legs: mid-shin, halfway from knee to ankle;
#   head: 10 cm above the head joint (top of the head);
#   pelvis: on the lower back, 5 cm up and 10 cm behind the pelvis joint.
SENSOR_OFFSETS = np.stack(
    [
        0.75 * skeleton.OFFSETS[20],
        0.75 * skeleton.OFFSETS[21],
        0.5 * skeleton.OFFSETS[7],
        0.5 * skeleton.OFFSETS[8],
        np.array([0.0, 0.10, 0.0], np.float32),
        np.array([0.0, 0.05, -0.10], np.float32),
    ]
).astype(np.float32)
SENSOR_OFFSETS.setflags(write=False)


class SensorData(NamedTuple):
    """Synthetic IMU readings in the world frame (Y up).

    ori: (..., T, 6, 3, 3) R_world_sensor (sensor frame = segment frame for virtual sensors).
    acc: (..., T, 6, 3) accelerometer readings in m/s^2 in the world frame, gravity included
      (a static sensor reads (0, +9.81, 0)).
    """

    ori: jax.Array
    acc: jax.Array


def sensor_orientations(global_rot: jax.Array) -> jax.Array:
    """Global orientations of the six sensor segments.

    Args:
      global_rot: (..., 24, 3, 3) R_world_joint from `skeleton.forward_kinematics`.

    Returns:
      (..., 6, 3, 3) R_world_sensor in `skeleton.SENSOR_NAMES` order.
    """
    if global_rot.shape[-3:] != (skeleton.NUM_JOINTS, 3, 3):
        raise ValueError(f"global_rot must be (..., 24, 3, 3), got {global_rot.shape}")
    return jnp.take(global_rot, jnp.asarray(skeleton.SENSOR_JOINTS), axis=-3)


def sensor_positions(global_pos: jax.Array, global_rot: jax.Array) -> jax.Array:
    """World positions of the six virtual sensors (placement: `SENSOR_OFFSETS`).

    Args:
      global_pos: (..., 24, 3) joint positions in metres.
      global_rot: (..., 24, 3, 3) R_world_joint.

    Returns:
      (..., 6, 3) sensor positions in metres.
    """
    if global_pos.shape[-2:] != (skeleton.NUM_JOINTS, 3):
        raise ValueError(f"global_pos must be (..., 24, 3), got {global_pos.shape}")
    idx = jnp.asarray(skeleton.SENSOR_JOINTS)
    joint = jnp.take(global_pos, idx, axis=-2)
    rot = sensor_orientations(global_rot)
    off = jnp.asarray(SENSOR_OFFSETS, dtype=joint.dtype)
    return joint + jnp.einsum("...sij,sj->...si", rot, off)


def sensor_accelerations(pos: jax.Array, fps: float, axis: int = 0) -> jax.Array:
    """Accelerometer readings from sensor positions by a second finite difference.

    a_t = (p_{t+1} - 2 p_t + p_{t-1}) * fps^2 for interior frames; the first and last frames
    copy their neighbours' values (edges replicated); sequences shorter than 3 frames have zero
    kinematic acceleration. The reading is a - g with g = (0, -9.81, 0), so a sensor at rest
    reads +9.81 m/s^2 along world +Y, as a real accelerometer does. Readings stay in the world
    frame (rotate by R_world_sensor^T for sensor-frame values).

    Args:
      pos: (T, ..., 3) positions in metres with time on `axis` (default 0, e.g. (T, 6, 3)).
      fps: frame rate in Hz.
      axis: the time axis of `pos` (negative values count from the end).

    Returns:
      Same shape as `pos`: specific force in m/s^2, world frame.
    """
    axis = axis % pos.ndim
    p = jnp.moveaxis(pos, axis, 0)
    num = p.shape[0]
    if num >= 3:
        inner = (p[2:] - 2.0 * p[1:-1] + p[:-2]) * jnp.asarray(fps * fps, dtype=p.dtype)
        acc = jnp.concatenate([inner[:1], inner, inner[-1:]], axis=0)
    else:
        acc = jnp.zeros_like(p)
    up = jnp.zeros((3,), p.dtype).at[1].set(GRAVITY)
    acc = acc + jnp.broadcast_to(up, acc.shape)
    return jnp.moveaxis(acc, 0, axis)


def synthesize(local_rot, fps: float, trans=None) -> SensorData:
    """Virtual IMU readings for a motion.

    Args:
      local_rot: (..., T, 24, 3, 3) local rotations (joint 0 = R_world_pelvis); time is the axis
        right before the joints, any leading batch dims are allowed.
      fps: frame rate in Hz.
      trans: (..., T, 3) root translation in metres (SMPL `trans`), or None for a fixed root
        (then accelerations only reflect the joint rotations, not locomotion).

    Returns:
      SensorData(ori (..., T, 6, 3, 3), acc (..., T, 6, 3)), both in the world frame.
    """
    local_rot = jnp.asarray(local_rot)
    if local_rot.ndim < 4 or local_rot.shape[-3:] != (skeleton.NUM_JOINTS, 3, 3):
        raise ValueError(f"local_rot must be (..., T, 24, 3, 3), got {local_rot.shape}")
    if trans is not None:
        trans = jnp.asarray(trans, dtype=local_rot.dtype)
        if trans.shape != local_rot.shape[:-3] + (3,):
            raise ValueError(
                f"trans must be {local_rot.shape[:-3] + (3,)} to match local_rot, got {trans.shape}"
            )
    grot, gpos = skeleton.forward_kinematics(local_rot, root_pos=trans)
    ori = sensor_orientations(grot)
    acc = sensor_accelerations(sensor_positions(gpos, grot), fps, axis=-3)
    return SensorData(ori=ori, acc=acc)
