"""Seeded, pure sensor and motion augmentations (noise, impulses, drift, mounting, heading, warp)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from imupose.core import configs
from imupose.geometry import rotations, skeleton

Array = jax.Array


def _check_ori(ori: Array, name: str) -> Array:
    ori = jnp.asarray(ori)
    if ori.ndim < 4 or ori.shape[-3:] != (6, 3, 3):
        raise ValueError(f"{name}: ori must be (..., T, 6, 3, 3), got {ori.shape}")
    return ori


def _is_zero(x) -> bool:
    return isinstance(x, (int, float)) and x == 0


def _expand(x: Array, ndim: int, axis: int) -> Array:
    """Inserts singleton axes at `axis` (negative) until x has `ndim` dims."""
    while x.ndim < ndim:
        x = jnp.expand_dims(x, axis)
    return x


def _times(num: int, fps: float, dtype) -> Array:
    return jnp.arange(num, dtype=dtype) / jnp.asarray(fps, dtype=dtype)


def _random_rotation(key: Array, shape: tuple[int, ...], std_rad, dtype) -> Array:
    """(shape..., 3, 3) exp(w), w ~ N(0, std^2) per axis."""
    w = jax.random.normal(key, shape + (3,), dtype) * jnp.asarray(std_rad, dtype=dtype)
    return rotations.so3_exp(w)


def _right(ori: Array, rot: Array) -> Array:
    return jnp.einsum("...ij,...jk->...ik", ori, jnp.broadcast_to(rot, ori.shape))


def _left_yaw(ori: Array, theta: Array) -> Array:
    """Ry(theta) R: a heading change about the world vertical (+Y)."""
    ry = jnp.broadcast_to(rotations.rot_y(theta.astype(ori.dtype)), ori.shape)
    return jnp.einsum("...ij,...jk->...ik", ry, ori)


def orientation_noise(key: Array, ori: Array, std_deg: float) -> Array:
    """White orientation noise: R' = R exp(w), w ~ N(0, std^2) per axis, per frame and sensor.

    The perturbation is in the sensor frame; its angle has RMS sqrt(3) * std.

    Args:
      key: PRNG key.
      ori: (..., T, 6, 3, 3) R_world_sensor.
      std_deg: per-axis standard deviation in degrees.

    Returns:
      (..., T, 6, 3, 3) perturbed orientations.
    """
    ori = _check_ori(ori, "orientation_noise")
    if _is_zero(std_deg):
        return ori
    return _right(ori, _random_rotation(key, ori.shape[:-2], math.radians(1.0) * std_deg, ori.dtype))


def _shift_time(x: Array, k: int) -> Array:
    """x[..., t, s] -> x[..., t - k, s] with zeros shifted in (time axis -2)."""
    if k == 0:
        return x
    pad = [(0, 0)] * x.ndim
    pad[-2] = (k, 0)
    return jnp.pad(x, pad)[..., : x.shape[-2], :]


def impulse_noise(key: Array, ori: Array, prob: float, std_deg: float, max_frames: int = 3) -> Array:
    """Short orientation spikes (outliers): R' = R exp(w) for 1..max_frames frames.

    Each (frame, sensor) starts a spike with probability `prob`; the spike lasts a uniform
    1..max_frames frames and has one rotation vector w ~ N(0, std^2) per axis. Overlapping
    spikes add their rotation vectors.

    Args:
      key: PRNG key.
      ori: (..., T, 6, 3, 3) R_world_sensor.
      prob: start probability per frame and sensor.
      std_deg: per-axis spike magnitude in degrees.
      max_frames: longest spike, frames.

    Returns:
      (..., T, 6, 3, 3) perturbed orientations.
    """
    ori = _check_ori(ori, "impulse_noise")
    if _is_zero(prob) or _is_zero(std_deg):
        return ori
    k_start, k_len, k_dir = jax.random.split(key, 3)
    shape = ori.shape[:-2]  # (..., T, 6)
    start = jax.random.bernoulli(k_start, prob, shape)
    length = jax.random.randint(k_len, shape, 1, max_frames + 1)
    w = jax.random.normal(k_dir, shape + (3,), ori.dtype) * jnp.asarray(
        math.radians(1.0) * std_deg, ori.dtype
    )
    total = jnp.zeros(shape + (3,), ori.dtype)
    for k in range(max_frames):
        active = (start & (length > k)).astype(ori.dtype)
        contrib = w * jnp.broadcast_to(active[..., None], w.shape)
        # Shift along time, which is axis -3 of (..., T, 6, 3).
        contrib = jnp.swapaxes(_shift_time(jnp.swapaxes(contrib, -3, -2), k), -3, -2)
        total = total + contrib
    return _right(ori, rotations.so3_exp(total))


def yaw_drift(key: Array, ori: Array, fps: float, bias_std_deg_per_s: float) -> Array:
    """Heading drift from an integrated gyro bias about world vertical: R' = Ry(theta(t)) R.

    Each sensor draws a constant bias b ~ N(0, std^2) deg/s and a small bias random walk (10 %
    of std per sqrt(s)); theta(t) integrates it from 0 at the first frame (heading aligned at
    start-up, as after calibration). Pitch and roll are untouched.

    Args:
      key: PRNG key.
      ori: (..., T, 6, 3, 3) R_world_sensor.
      fps: frame rate in Hz.
      bias_std_deg_per_s: standard deviation of the bias in deg/s.

    Returns:
      (..., T, 6, 3, 3) drifted orientations.
    """
    ori = _check_ori(ori, "yaw_drift")
    if _is_zero(bias_std_deg_per_s):
        return ori
    k_bias, k_walk = jax.random.split(key)
    dtype = ori.dtype
    lead, num = ori.shape[:-4], ori.shape[-4]
    std = jnp.asarray(math.radians(1.0) * bias_std_deg_per_s, dtype)
    bias = jax.random.normal(k_bias, lead + (1, 6), dtype) * std
    steps = jax.random.normal(k_walk, lead + (num, 6), dtype) * (0.1 * std * math.sqrt(1.0 / fps))
    rate = jnp.broadcast_to(bias, lead + (num, 6)) + jnp.cumsum(steps, axis=-2)
    theta = jnp.cumsum(rate, axis=-2) / jnp.asarray(fps, dtype)
    theta = theta - theta[..., :1, :]  # zero heading error at the first frame
    return _left_yaw(ori, theta)


def mounting_offsets(key: Array, ori: Array, std_deg: float) -> Array:
    """Fixed per-sequence sensor-to-segment misalignment: R' = R R_offset.

    One R_offset = exp(w), w ~ N(0, std^2) per axis, per sensor and sequence (leading dims),
    constant over time.

    Args:
      key: PRNG key.
      ori: (..., T, 6, 3, 3) R_world_segment.
      std_deg: per-axis standard deviation in degrees.

    Returns:
      (..., T, 6, 3, 3) R_world_sensor.
    """
    ori = _check_ori(ori, "mounting_offsets")
    if _is_zero(std_deg):
        return ori
    off = _random_rotation(key, ori.shape[:-4] + (1, 6), math.radians(1.0) * std_deg, ori.dtype)
    return _right(ori, off)


def magnetic_interference(
    key: Array,
    ori: Array,
    fps: float,
    sensors: tuple[int, ...] = (0, 1),
    max_deg: float = 60.0,
    period_s: float = 8.0,
) -> Array:
    """Large, slowly varying heading errors on chosen sensors (paper Table 4's yaw disturbance).

    For each chosen sensor theta(t) = A sin(2 pi t / P + phi) with A uniform in
    [max_deg / 2, max_deg], P uniform in [0.75, 1.25] * period_s and a random phase;
    R' = Ry(theta) R (yaw about world +Y only; pitch and roll, i.e. the vertical axis seen in
    the sensor frame, are unchanged). The other sensors are returned untouched.

    Args:
      key: PRNG key.
      ori: (..., T, 6, 3, 3) R_world_sensor.
      fps: frame rate in Hz.
      sensors: indices (into the six sensors) to disturb; default the two forearms.
      max_deg: largest heading error in degrees.
      period_s: typical period of the error in seconds.

    Returns:
      (..., T, 6, 3, 3) disturbed orientations.
    """
    ori = _check_ori(ori, "magnetic_interference")
    if not sensors or _is_zero(max_deg):
        return ori
    dtype = ori.dtype
    lead, num = ori.shape[:-4], ori.shape[-4]
    k_amp, k_per, k_ph = jax.random.split(key, 3)
    amp = jax.random.uniform(k_amp, lead + (1, 6), dtype, 0.5, 1.0) * jnp.asarray(
        math.radians(1.0) * max_deg, dtype
    )
    period = jax.random.uniform(k_per, lead + (1, 6), dtype, 0.75, 1.25) * jnp.asarray(period_s, dtype)
    phase = jax.random.uniform(k_ph, lead + (1, 6), dtype, 0.0, 2 * math.pi)
    t = jnp.broadcast_to(_times(num, fps, dtype)[:, None], (num, 6))
    t = jnp.broadcast_to(_expand(t, len(lead) + 2, 0), lead + (num, 6))
    shape = lead + (num, 6)
    theta = jnp.broadcast_to(amp, shape) * jnp.sin(
        2 * math.pi * t / jnp.broadcast_to(period, shape) + jnp.broadcast_to(phase, shape)
    )
    chosen = np.zeros(6, bool)
    chosen[list(sensors)] = True
    theta = jnp.where(jnp.broadcast_to(jnp.asarray(chosen), shape), theta, jnp.zeros_like(theta))
    return _left_yaw(ori, theta)


def random_heading(key: Array, local_rot: Array, trans: Array | None = None):
    """Rotates whole motions about world +Y by a uniform random angle in [-pi, pi).

    Only the root orientation changes (R_0' = Ry(h) R_0), once per sequence (leading dims
    before time share nothing: one angle per sequence).

    Args:
      key: PRNG key.
      local_rot: (..., T, 24, 3, 3) local rotations.
      trans: optional (..., T, 3) SMPL root translation, rotated consistently so that the
        pelvis path is rotated about the world origin.

    Returns:
      local_rot' (..., T, 24, 3, 3), or (local_rot', trans') when `trans` is given.
    """
    local_rot = jnp.asarray(local_rot)
    if local_rot.ndim < 4 or local_rot.shape[-3:] != (24, 3, 3):
        raise ValueError(f"random_heading: local_rot must be (..., T, 24, 3, 3), got {local_rot.shape}")
    lead = local_rot.shape[:-4]
    h = jax.random.uniform(key, lead, local_rot.dtype, -math.pi, math.pi)
    ry = rotations.rot_y(h)  # (..., 3, 3)
    root = local_rot[..., 0, :, :]
    ry_t = jnp.broadcast_to(_expand(ry, root.ndim, -3), root.shape)
    new_root = jnp.einsum("...ij,...jk->...ik", ry_t, root)
    out = local_rot.at[..., 0, :, :].set(new_root)
    if trans is None:
        return out
    trans = jnp.asarray(trans, local_rot.dtype)
    j0 = jnp.broadcast_to(jnp.asarray(skeleton.OFFSETS[0], local_rot.dtype), trans.shape)
    ry_p = jnp.broadcast_to(_expand(ry, trans.ndim + 1, -3), trans.shape + (3,))
    new_trans = jnp.einsum("...ij,...j->...i", ry_p, trans + j0) - j0
    return out, new_trans


def posture_offsets(key: Array, local_rot: Array, std_deg: float) -> Array:
    """Another resting posture: every non-root joint's local rotation gets a constant random offset.

    R_j'(t) = exp(w_j) R_j(t) for joints j = 1..23, w_j ~ N(0, std^2) per axis, one draw per sequence and
    joint shared by all its frames (the root, and so the heading, is unchanged). Applied to the motion before
    the virtual sensors are synthesised, the sensors see the offset and the targets carry it, so the model has
    to read the posture from the sensors instead of assuming the training actors' own (issue 18, lever 6).

    Args:
      key: PRNG key.
      local_rot: (T, 24, 3, 3) local rotations of one sequence (vmap over sequences).
      std_deg: offset std per axis, degrees.

    Returns:
      (T, 24, 3, 3) local rotations.
    """
    local_rot = jnp.asarray(local_rot)
    if local_rot.ndim != 4 or local_rot.shape[-3:] != (24, 3, 3):
        raise ValueError(f"posture_offsets: local_rot must be (T, 24, 3, 3), got {local_rot.shape}")
    offs = _random_rotation(key, (23,), math.radians(std_deg), local_rot.dtype)  # (23, 3, 3)
    moved = jnp.einsum("jab,tjbc->tjac", offs, local_rot[:, 1:])
    return local_rot.at[:, 1:].set(moved)


def _is_key(x) -> bool:
    x = jnp.asarray(x) if not isinstance(x, jax.Array) else x
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        return True
    return x.dtype == jnp.uint32 and x.shape[-1:] == (2,)


def time_warp(
    key_or_factor,
    local_rot: Array,
    fps: float,
    max_rel: float = 0.2,
    mask: Array | None = None,
) -> tuple[Array, Array]:
    """Plays a motion faster or slower without changing its length T (jit- and vmap-friendly).

    Output frame k shows source time tau_k = sum_{i<k} s_i (in source frames): with a factor
    s_i = factor (uniform, > 1 is faster); with a key, s_i = s0 (1 + 0.5 max_rel sin(...)):
    s0 uniform in [1 - max_rel, 1 + max_rel] plus a slow speed wobble (period 3-6 s), clipped
    to that range. Rotations are slerped between neighbouring source frames. Frames whose
    tau_k runs past the last valid source frame repeat it and are masked out (mask 0), so a
    faster warp shortens the valid prefix; a slower one shows only the first T / s source
    frames. The frame rate stays `fps`.

    Args:
      key_or_factor: a PRNG key, or a python/array speed factor.
      local_rot: (T, 24, 3, 3) local rotations (leading batch dims are vmapped, one key each).
      fps: frame rate in Hz (sets the wobble period in seconds).
      max_rel: maximum relative speed change for the random warp.
      mask: optional (T,) float validity mask (1 = real frame; a valid prefix is assumed).

    Returns:
      (rot' (T, 24, 3, 3), mask' (T,) float) with rot's dtype.
    """
    local_rot = jnp.asarray(local_rot)
    if local_rot.ndim < 4 or local_rot.shape[-3:] != (24, 3, 3):
        raise ValueError(f"time_warp: local_rot must be (..., T, 24, 3, 3), got {local_rot.shape}")
    dtype = local_rot.dtype
    if local_rot.ndim > 4:
        lead = local_rot.shape[0]
        m = jnp.ones(local_rot.shape[:-3], dtype) if mask is None else jnp.asarray(mask, dtype)
        if _is_key(key_or_factor):
            keys = jax.random.split(key_or_factor, lead)
            return jax.vmap(lambda k, r, mm: time_warp(k, r, fps, max_rel, mm))(keys, local_rot, m)
        fac = jnp.broadcast_to(jnp.asarray(key_or_factor, dtype), (lead,))
        return jax.vmap(lambda f, r, mm: time_warp(f, r, fps, max_rel, mm))(fac, local_rot, m)
    num = local_rot.shape[0]
    m = jnp.ones((num,), dtype) if mask is None else jnp.asarray(mask, dtype)
    if _is_key(key_or_factor):
        k_s, k_per, k_ph = jax.random.split(key_or_factor, 3)
        s0 = jax.random.uniform(k_s, (), dtype, 1.0 - max_rel, 1.0 + max_rel)
        period = jax.random.uniform(k_per, (), dtype, 3.0, 6.0)
        phase = jax.random.uniform(k_ph, (), dtype, 0.0, 2 * math.pi)
        t = _times(num, fps, dtype)
        wobble = 0.5 * max_rel * jnp.sin(2 * math.pi * t / period + phase)
        speed = jnp.clip(s0 * (1.0 + wobble), 1.0 - max_rel, 1.0 + max_rel)
    else:
        speed = jnp.broadcast_to(jnp.asarray(key_or_factor, dtype), (num,))
    tau = jnp.concatenate([jnp.zeros((1,), dtype), jnp.cumsum(speed[:-1])])
    last = jnp.maximum(jnp.sum(m) - 1.0, 0.0)
    tau_c = jnp.clip(tau, 0.0, last)
    i0 = jnp.clip(jnp.floor(tau_c).astype(jnp.int32), 0, max(num - 2, 0))
    i1 = jnp.minimum(i0 + 1, num - 1)
    frac = jnp.clip(tau_c - i0.astype(dtype), 0.0, 1.0)
    r0, r1 = local_rot[i0], local_rot[i1]
    out = rotations.slerp_matrix(r0, r1, jnp.broadcast_to(frac[:, None], (num, 24)))
    valid = (tau <= last + 1e-4).astype(dtype) * m
    return out, valid


def apply_sensor_noise(key: Array, ori: Array, fps: float, cfg: configs.AugmentConfig) -> Array:
    """All sensor-side augmentations of an `AugmentConfig`, in physical order.

    mounting offsets (R R_off) -> yaw drift (Ry(theta) R) -> white noise -> impulses; a zero
    parameter skips its step (all zero = identity). The key is split into named keys once.

    Args:
      key: PRNG key.
      ori: (..., T, 6, 3, 3) R_world_segment of the six sensors.
      fps: frame rate in Hz.
      cfg: noise_deg, impulse_prob, impulse_deg, drift_deg_per_s, mounting_deg are used
        (mirror_prob, heading and time_warp are motion-side).

    Returns:
      (..., T, 6, 3, 3) augmented orientations.
    """
    ori = _check_ori(ori, "apply_sensor_noise")
    k_mount, k_drift, k_noise, k_impulse = jax.random.split(key, 4)
    ori = mounting_offsets(k_mount, ori, cfg.mounting_deg)
    ori = yaw_drift(k_drift, ori, fps, cfg.drift_deg_per_s)
    ori = orientation_noise(k_noise, ori, cfg.noise_deg)
    return impulse_noise(k_impulse, ori, cfg.impulse_prob, cfg.impulse_deg)


apply = apply_sensor_noise  # the older short name, kept for callers outside the package
