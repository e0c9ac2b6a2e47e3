"""Model inputs from sensor orientations (eq. 1 + encodings) and pose targets of the 15 joints."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from imupose.core import configs
from imupose.core.configs import NUM_INPUT_SENSORS  # 5: eq. 1 removes the root
from imupose.geometry import encodings, rotations, skeleton

Array = jax.Array

OUTPUT_KINDS = tuple(configs.OUTPUT_DIMS)  # expmap | zhou6 | rotmat9
NUM_JOINTS_OUT = len(skeleton.PREDICTED_JOINTS)  # 15

# Angular rates (rad/s, root frame) are multiplied by RATE_SCALE so that typical limb rates
# (up to ~10 rad/s) land in about [-1, 1] like the orientation encodings. The paper uses no input
# normalisation for the orientations; the rates need one because of their unit.
RATE_SCALE = 0.1
# Accelerations (m/s^2) are divided by ACC_SCALE, as DIP normalises its root-relative inputs.
ACC_SCALE = 30.0


def _check_ori(ori: Array) -> Array:
    ori = jnp.asarray(ori)
    if ori.ndim < 4 or ori.shape[-3:] != (6, 3, 3):
        raise ValueError(f"model_inputs: ori must be (..., T, 6, 3, 3), got {ori.shape}")
    return ori


def _z_up_vec(v: Array) -> Array:
    """(..., 3) vectors from the Y-up to the Z-up basis: (x, y, z) -> (x, -z, y)."""
    return jnp.stack([v[..., 0], -v[..., 2], v[..., 1]], axis=-1)


def rate_slice(data_cfg: configs.DataConfig) -> slice:
    """Columns of `model_inputs` holding the 5 x 3 angular rates (empty if `use_rate` is off)."""
    start = NUM_INPUT_SENSORS * configs.ENCODING_DIMS[data_cfg.input_kind]
    return slice(start, start + (NUM_INPUT_SENSORS * 3 if data_cfg.use_rate else 0))


def acc_slice(data_cfg: configs.DataConfig) -> slice:
    """Columns of `model_inputs` holding the 6 x 3 accelerations (empty if `use_acc` is off)."""
    start = rate_slice(data_cfg).stop
    return slice(start, start + (18 if data_cfg.use_acc else 0))


def root_rates(rel: Array, fps: float) -> Array:
    """(..., T, 5, 3) scaled angular rates of root-relative orientations.

    Args:
      rel: (..., T, 5, 3, 3) R_root_sensor in the Z-up basis (time on axis -4).
      fps: frame rate in Hz.

    Returns:
      (..., T, 5, 3) rate of each sensor relative to the root, in root (Z-up) coordinates,
      rad/s times `RATE_SCALE` (`encodings.angular_rate`: forward difference, last frame
      repeated).
    """
    time_first = jnp.moveaxis(rel, -4, 0)
    rate = encodings.angular_rate(time_first, fps)
    return jnp.moveaxis(rate, 0, -3) * jnp.asarray(RATE_SCALE, rel.dtype)


def root_accelerations(ori: Array, acc: Array) -> Array:
    """(..., T, 6, 3) DIP-style accelerations in the root frame (Z-up basis), / `ACC_SCALE`.

    Sensors 0-4: R_w_root^T (a_i - a_root); the sixth entry is the root's own R_w_root^T a_root
    (gravity included, so it carries the root's tilt).

    Args:
      ori: (..., T, 6, 3, 3) R_world_sensor.
      acc: (..., T, 6, 3) world-frame accelerometer readings in m/s^2.
    """
    root = ori[..., skeleton.ROOT_SENSOR, :, :]  # (..., T, 3, 3)
    a_root = acc[..., skeleton.ROOT_SENSOR, :]
    rel = acc[..., : skeleton.ROOT_SENSOR, :] - jnp.broadcast_to(a_root[..., None, :], acc[..., :5, :].shape)
    both = jnp.concatenate([rel, a_root[..., None, :]], axis=-2)  # (..., T, 6, 3)
    local = jnp.einsum("...ji,...sj->...si", root, both)
    return _z_up_vec(local) / jnp.asarray(ACC_SCALE, ori.dtype)


def model_inputs(
    ori: Array, data_cfg: configs.DataConfig, fps: float, acc: Array | None = None
) -> Array:
    """Per-frame network inputs from the six global sensor orientations.

    Pipeline: eq. 1 `encodings.root_relative` (R_root_si for the five non-root sensors) ->
    `encodings.to_z_up` (the paper's formulas take z as vertical) -> `encodings.encode` with
    `data_cfg.input_kind`, flattened sensor-major (5 x d). Then, if `use_rate`, the 5 x 3
    angular rates of the root-relative orientations (`root_rates`, rad/s x RATE_SCALE); then,
    if `use_acc`, the 6 x 3 DIP-style root-frame accelerations (`root_accelerations`).
    D = `configs.input_dim(data_cfg)`. The result does not depend on the body's heading; the
    orientation and rate parts are invariant to any whole-body rotation. Rates of the last valid
    frame of a padded window look one frame into the padding; callers mask padded frames.

    Args:
      ori: (..., T, 6, 3, 3) R_world_sensor in `skeleton.SENSOR_NAMES` order (root last).
      data_cfg: input_kind, use_rate, use_acc.
      fps: frame rate in Hz (for the rates).
      acc: (..., T, 6, 3) world accelerations in m/s^2; required when `use_acc`.

    Returns:
      (..., T, D) float32 inputs.

    References:
      Butt et al. 2021, eq. 1 and sec. "Input"; Huang et al. 2018 (DIP) for the accelerations.
    """
    ori = _check_ori(ori).astype(jnp.float32)
    rel = encodings.to_z_up(encodings.root_relative(ori))  # (..., T, 5, 3, 3)
    enc = encodings.encode(rel, data_cfg.input_kind)
    parts = [enc.reshape(enc.shape[:-2] + (-1,))]
    if data_cfg.use_rate:
        rate = root_rates(rel, fps)
        parts.append(rate.reshape(rate.shape[:-2] + (-1,)))
    if data_cfg.use_acc:
        if acc is None:
            raise ValueError("model_inputs: data_cfg.use_acc needs acc (..., T, 6, 3)")
        acc = jnp.asarray(acc, jnp.float32)
        if acc.shape != ori.shape[:-2] + (3,):
            raise ValueError(f"model_inputs: acc must be {ori.shape[:-2] + (3,)}, got {acc.shape}")
        a = root_accelerations(ori, acc)
        parts.append(a.reshape(a.shape[:-2] + (-1,)))
    x = jnp.concatenate(parts, axis=-1)
    assert x.shape[-1] == configs.input_dim(data_cfg), (x.shape, data_cfg)
    return x


def aux_targets(x: Array, data_cfg: configs.DataConfig) -> Array:
    """Auxiliary targets of pitchroll3+rate: the rate part of the inputs, (..., T, 15).

    Args:
      x: (..., T, D) output of `model_inputs`.
      data_cfg: the config that made x.
    """
    return x[..., rate_slice(data_cfg)]


def output_dim(output_kind: str) -> int:
    """Target size per frame: 45 (expmap), 90 (zhou6) or 135 (rotmat9)."""
    return NUM_JOINTS_OUT * configs.OUTPUT_DIMS[output_kind]


def _check_kind(output_kind: str) -> None:
    if output_kind not in configs.OUTPUT_DIMS:
        raise ValueError(f"unknown output kind {output_kind!r}; choose one of {', '.join(OUTPUT_KINDS)}")


def targets(local_rot: Array, output_kind: str) -> Array:
    """Pose targets: the 15 `skeleton.PREDICTED_JOINTS`, flattened joint-major.

    Kinds: "expmap" so3_log rotation vectors in radians (45); "zhou6" the first two columns
    (90, `encodings.encode(R, "zhou6")`); "rotmat9" row-major matrices (135). Local rotations
    stay in SMPL's joint frames (no change of basis).

    Args:
      local_rot: (..., T, 24, 3, 3) local rotations.
      output_kind: expmap | zhou6 | rotmat9.

    Returns:
      (..., T, O) float32 with O = `output_dim(output_kind)`.
    """
    _check_kind(output_kind)
    local_rot = jnp.asarray(local_rot, jnp.float32)
    if local_rot.shape[-3:] != (skeleton.NUM_JOINTS, 3, 3):
        raise ValueError(f"targets: local_rot must be (..., 24, 3, 3), got {local_rot.shape}")
    return rotations_to_targets(jnp.take(local_rot, jnp.asarray(skeleton.PREDICTED_JOINTS), axis=-3), output_kind)


def rotations_to_targets(r15: Array, output_kind: str) -> Array:
    """(..., 15, 3, 3) rotations of the predicted joints -> (..., O) targets (as `targets` does for them)."""
    _check_kind(output_kind)
    r15 = jnp.asarray(r15, jnp.float32)
    y = rotations.so3_log(r15) if output_kind == "expmap" else encodings.encode(r15, output_kind)
    return y.reshape(y.shape[:-2] + (-1,))


def targets_to_rotations(y: Array, output_kind: str) -> Array:
    """Inverse of `targets`: (..., O) -> (..., 15, 3, 3) rotation matrices.

    expmap via so3_exp; zhou6 via Gram-Schmidt; rotmat9 via projection to SO(3), so network
    outputs that are not exact still give proper rotations.
    """
    _check_kind(output_kind)
    y = jnp.asarray(y)
    d = configs.OUTPUT_DIMS[output_kind]
    if y.shape[-1] != NUM_JOINTS_OUT * d:
        raise ValueError(
            f"targets_to_rotations: expected (..., {NUM_JOINTS_OUT * d}) for {output_kind}, got {y.shape}"
        )
    y = y.reshape(y.shape[:-1] + (NUM_JOINTS_OUT, d))
    if output_kind == "expmap":
        return rotations.so3_exp(y)
    return encodings.decode(y, output_kind)


def full_pose(r15: Array, root: Array | None = None) -> Array:
    """SMPL-24 local rotations from the 15 predicted joints; the other 9 are identity.

    Args:
      r15: (..., 15, 3, 3) rotations of `skeleton.PREDICTED_JOINTS`.
      root: optional (..., 3, 3) pelvis orientation R_world_pelvis (identity if None).

    Returns:
      (..., 24, 3, 3).
    """
    r15 = jnp.asarray(r15)
    if r15.shape[-3:] != (NUM_JOINTS_OUT, 3, 3):
        raise ValueError(f"full_pose: expected (..., 15, 3, 3), got {r15.shape}")
    out = jnp.broadcast_to(jnp.eye(3, dtype=r15.dtype), r15.shape[:-3] + (skeleton.NUM_JOINTS, 3, 3))
    out = out.at[..., jnp.asarray(skeleton.PREDICTED_JOINTS), :, :].set(r15)
    if root is not None:
        out = out.at[..., 0, :, :].set(jnp.asarray(root, r15.dtype))
    return out


def assemble_pose(y: Array, output_kind: str, root: Array | None = None) -> Array:
    """The pose assembler: SMPL-24 local rotations from model targets (`full_pose` of the decoded 15 joints).

    Args:
      y: (..., O) model targets (`targets`), O = 15 * k for `output_kind`.
      output_kind: the model's output encoding.
      root: optional (..., 3, 3) pelvis orientation R_world_pelvis (identity if None).

    Returns:
      (..., 24, 3, 3); the 9 joints the model does not predict are identity (the root `root` when given).
      `rotations.so3_log` of it gives the axis-angle pose (radians; zero at unpredicted joints).
    """
    return full_pose(targets_to_rotations(y, output_kind), root)
