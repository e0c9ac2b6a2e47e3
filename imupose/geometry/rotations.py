"""Rotation representations and conversions (pure JAX, batch-polymorphic)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from imupose.geometry import rotations_np

Array = jax.Array

__all__ = [
    "axis_angle_to_matrix",
    "geodesic_angle",
    "matrix_to_axis_angle",
    "matrix_to_quat",
    "matrix_to_yaw_pitch_roll",
    "orthonormality_error",
    "project_to_so3",
    "quat_inv",
    "quat_mul",
    "quat_normalize",
    "quat_slerp",
    "quat_to_matrix",
    "resample_rotations",
    "rot_x",
    "rot_y",
    "rot_z",
    "slerp_matrix",
    "so3_exp",
    "so3_log",
    "yaw_pitch_roll_to_matrix",
]

# Added to the orthonormality error of matrices with det < 0 (reflections), so that a
# threshold test such as `err < 1e-6` can never accept them (see `orthonormality_error`).
REFLECTION_PENALTY = 1e6


# Public functions are jitted: eager callers (data pipelines, tests) then run one compiled
# kernel per shape instead of ~100 op-by-op dispatches; shape checks run at trace time.

# ----------------------------------------------------------------------------- helpers


def _as_float(x) -> Array:
    """numpy/jax/python input -> jax floating array (integers become the default float)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _eps(dtype) -> float:
    """Taylor-branch threshold on squared angles (jaxlie `get_epsilon`)."""
    return {np.dtype(np.float64): 1e-10, np.dtype(np.float32): 1e-5}.get(
        np.dtype(dtype), 1e-3
    )


def _check_trailing(x: Array, trailing: tuple[int, ...], name: str, what: str) -> None:
    n = len(trailing)
    if x.ndim < n or tuple(x.shape[x.ndim - n :]) != trailing:
        spec = ", ".join(str(d) for d in trailing)
        raise ValueError(
            f"{name}: expected {what} of shape (..., {spec}), got {tuple(x.shape)}"
        )


def _mat(x, name: str) -> Array:
    x = _as_float(x)
    _check_trailing(x, (3, 3), name, "matrices")
    return x


def _vec(x, d: int, name: str) -> Array:
    x = _as_float(x)
    _check_trailing(x, (d,), name, f"{d}-vectors")
    return x


def _matmul(a: Array, b: Array) -> Array:
    return jnp.einsum("...ij,...jk->...ik", a, b)


def _transpose(a: Array) -> Array:
    return jnp.swapaxes(a, -1, -2)


def _skew(w: Array) -> Array:
    """(..., 3) -> (..., 3, 3) cross-product matrix [w]_x."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([o, -z, y], -1),
            jnp.stack([z, o, -x], -1),
            jnp.stack([-y, x, o], -1),
        ],
        -2,
    )


def _safe_norm(v: Array) -> Array:
    """Euclidean norm over the last axis with a finite gradient (zero) at v = 0."""
    sq = jnp.sum(v * v, axis=-1)
    # Shim to avoid NaNs in jnp.where branches: sqrt'(0) is infinite, so the
    # untaken branch must never see 0 (jaxlie `_SO3.log`).
    pos = sq > 0
    sq_safe = jnp.where(pos, sq, 1.0)
    return jnp.where(pos, jnp.sqrt(sq_safe), 0.0)


def _safe_normalize(v: Array) -> Array:
    """v / |v| over the last axis; returns 0 for v = 0 with finite gradients."""
    n = _safe_norm(v)
    pos = n > 0
    return v / jnp.where(pos, n, 1.0)[..., None]


def _safe_atan2(y: Array, x: Array) -> Array:
    """atan2 with value 0 and a finite (zero) gradient at (0, 0)."""
    # Shim to avoid NaNs in jnp.where branches: d atan2 = (x dy - y dx) / (x^2 + y^2).
    zero = (x == 0) & (y == 0)
    return jnp.where(
        zero, 0.0, jnp.arctan2(jnp.where(zero, 0.0, y), jnp.where(zero, 1.0, x))
    )


def _bcast_param(t, batch_shape: tuple[int, ...], dtype) -> Array:
    """Interpolation parameter -> array of exactly `batch_shape` (explicit broadcast)."""
    t = jnp.asarray(t, dtype=dtype)
    shape = jnp.broadcast_shapes(t.shape, batch_shape)
    return jnp.broadcast_to(t.reshape((1,) * (len(shape) - t.ndim) + t.shape), shape)


# ----------------------------------------------------------------------------- SO(3) exp/log


@jax.jit
def so3_exp(w) -> Array:
    """Rotation vector (axis * angle) to rotation matrix (Rodrigues' formula).

    Args:
      w: (..., 3) float rotation vectors, angle in radians.

    Returns:
      (..., 3, 3) rotation matrices.

    References:
      Sophus `SO3::exp`; jaxlie `SO3.exp` (Taylor branch and NaN shim).
    """
    w = _vec(w, 3, "so3_exp")
    theta2 = jnp.sum(w * w, axis=-1)
    use_taylor = theta2 < _eps(w.dtype)
    # Shim to avoid NaNs in jnp.where branches: the closed form divides by theta.
    theta2_safe = jnp.where(use_taylor, 1.0, theta2)
    theta = jnp.sqrt(theta2_safe)
    half_sin = jnp.sin(0.5 * theta)
    a = jnp.where(use_taylor, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    # (1 - cos t) / t^2 written as 2 sin^2(t/2) / t^2: no cancellation for small t.
    b = jnp.where(
        use_taylor, 0.5 - theta2 / 24.0, 2.0 * half_sin * half_sin / theta2_safe
    )
    k = _skew(w)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=w.dtype), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * _matmul(k, k)


@jax.jit
def so3_log(R) -> Array:
    """Rotation matrix to rotation vector with angle in [0, pi].

    Goes through the canonical quaternion (Shepperd's method) and
    `2 atan2(|v|, w)`, which stays accurate at 0 and near pi, unlike `arccos`
    of the trace. At exactly pi the sign of the axis is arbitrary.

    Args:
      R: (..., 3, 3) rotation matrices.

    Returns:
      (..., 3) rotation vectors.

    References:
      Sophus `SO3::logAndTheta`; jaxlie `SO3.log`; Shepperd (1978).
    """
    R = _mat(R, "so3_log")
    return _quat_log(matrix_to_quat(R))


def axis_angle_to_matrix(axis_angle) -> Array:
    """Alias of `so3_exp`: (..., 3) axis * angle -> (..., 3, 3)."""
    return so3_exp(axis_angle)


def matrix_to_axis_angle(R) -> Array:
    """Alias of `so3_log`: (..., 3, 3) -> (..., 3) axis * angle, angle in [0, pi]."""
    return so3_log(R)


# ----------------------------------------------------------------------------- quaternions


def _quat_log(q: Array) -> Array:
    """Quaternion (wxyz, any sign) -> rotation vector with angle in [0, pi]."""
    q = jnp.where((q[..., :1] < 0), -q, q)
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    use_taylor = n2 < _eps(q.dtype)
    # Shim to avoid NaNs in jnp.where branches: atan2(|v|, w) / |v| at v = 0.
    n2_safe = jnp.where(use_taylor, 1.0, n2)
    n = jnp.sqrt(n2_safe)
    w_safe = jnp.where(use_taylor, w, 1.0)
    scale = jnp.where(
        use_taylor,
        2.0 / w_safe - (2.0 / 3.0) * n2 / (w_safe * w_safe * w_safe),
        2.0 * jnp.arctan2(n, w) / n,
    )
    return scale[..., None] * v


def _quat_exp(w: Array) -> Array:
    """Rotation vector -> unit quaternion (wxyz)."""
    theta2 = jnp.sum(w * w, axis=-1)
    use_taylor = theta2 < _eps(w.dtype)
    # Shim to avoid NaNs in jnp.where branches: sin(theta / 2) / theta at 0.
    theta2_safe = jnp.where(use_taylor, 1.0, theta2)
    theta = jnp.sqrt(theta2_safe)
    real = jnp.where(use_taylor, 1.0 - theta2 / 8.0, jnp.cos(0.5 * theta))
    imag = jnp.where(use_taylor, 0.5 - theta2 / 48.0, jnp.sin(0.5 * theta) / theta)
    return jnp.concatenate([real[..., None], imag[..., None] * w], axis=-1)


@jax.jit
def quat_normalize(q) -> Array:
    """Scale quaternions to unit norm (a zero quaternion stays zero).

    Args:
      q: (..., 4) quaternions, wxyz.

    Returns:
      (..., 4) unit quaternions (sign unchanged).
    """
    q = _vec(q, 4, "quat_normalize")
    return _safe_normalize(q)


@jax.jit
def quat_mul(q1, q2) -> Array:
    """Hamilton product q1 * q2 (apply q2 first, then q1).

    Args:
      q1: (..., 4) quaternions, wxyz.
      q2: (..., 4) quaternions, wxyz.

    Returns:
      (..., 4) product, wxyz; `quat_to_matrix(q1*q2) == quat_to_matrix(q1) @ quat_to_matrix(q2)`.

    References:
      jaxlie `SO3.multiply`.
    """
    q1 = _vec(q1, 4, "quat_mul")
    q2 = _vec(q2, 4, "quat_mul")
    w1, x1, y1, z1 = (q1[..., i] for i in range(4))
    w2, x2, y2, z2 = (q2[..., i] for i in range(4))
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


@jax.jit
def quat_inv(q) -> Array:
    """Quaternion inverse conj(q) / |q|^2 (the conjugate for unit quaternions).

    Args:
      q: (..., 4) quaternions, wxyz.

    Returns:
      (..., 4) inverses, wxyz (zero for a zero quaternion).
    """
    q = _vec(q, 4, "quat_inv")
    n2 = jnp.sum(q * q, axis=-1)
    conj = jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)
    return conj / jnp.where(n2 > 0, n2, 1.0)[..., None]


@jax.jit
def quat_to_matrix(q) -> Array:
    """Quaternion (wxyz, need not be unit) to rotation matrix.

    Args:
      q: (..., 4) quaternions, wxyz; normalised internally.

    Returns:
      (..., 3, 3) rotation matrices.

    References:
      Shoemake (1985); jaxlie `SO3.as_matrix`.
    """
    q = _vec(q, 4, "quat_to_matrix")
    n2 = jnp.sum(q * q, axis=-1)
    s = 2.0 / jnp.where(n2 > 0, n2, 1.0)
    w, x, y, z = (q[..., i] for i in range(4))
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    return jnp.stack(
        [
            jnp.stack([1.0 - yy - zz, xy - wz, xz + wy], axis=-1),
            jnp.stack([xy + wz, 1.0 - xx - zz, yz - wx], axis=-1),
            jnp.stack([xz - wy, yz + wx, 1.0 - xx - yy], axis=-1),
        ],
        axis=-2,
    )


@jax.jit
def matrix_to_quat(R) -> Array:
    """Rotation matrix to unit quaternion, wxyz, canonical sign w >= 0.

    Shepperd's method: of the four candidates 4w^2, 4x^2, 4y^2, 4z^2 (from the
    trace and the diagonal) the largest is used as the divisor, so the result is
    accurate for every rotation (including 180 degrees). Slightly non-orthonormal
    input gives the quaternion of a nearby rotation.

    Args:
      R: (..., 3, 3) rotation matrices.

    Returns:
      (..., 4) unit quaternions, wxyz, with w >= 0.

    References:
      Shepperd, "Quaternion from rotation matrix", J. Guidance and Control (1978).
    """
    R = _mat(R, "matrix_to_quat")
    r = [[R[..., i, j] for j in range(3)] for i in range(3)]
    tr = r[0][0] + r[1][1] + r[2][2]
    t = jnp.stack(
        [
            1.0 + tr,
            1.0 + r[0][0] - r[1][1] - r[2][2],
            1.0 - r[0][0] + r[1][1] - r[2][2],
            1.0 - r[0][0] - r[1][1] + r[2][2],
        ],
        axis=-1,
    )
    k = jnp.argmax(t, axis=-1)
    d32, d13, d21 = r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]
    s12, s13, s23 = r[0][1] + r[1][0], r[0][2] + r[2][0], r[1][2] + r[2][1]
    cands = [
        jnp.stack([t[..., 0], d32, d13, d21], axis=-1),
        jnp.stack([d32, t[..., 1], s12, s13], axis=-1),
        jnp.stack([d13, s12, t[..., 2], s23], axis=-1),
        jnp.stack([d21, s13, s23, t[..., 3]], axis=-1),
    ]
    t_sel = jnp.take_along_axis(t, k[..., None], axis=-1)[..., 0]
    # Shim to avoid NaNs in jnp.where branches: the selected t is >= 1 for a
    # rotation, but keep sqrt away from <= 0 for arbitrary input.
    ok = t_sel > 0
    denom = 2.0 * jnp.sqrt(jnp.where(ok, t_sel, 1.0))
    q = jnp.select([(k == i)[..., None] for i in range(3)], cands[:3], cands[3])
    q = q / denom[..., None]
    identity = jnp.broadcast_to(
        jnp.asarray([1.0, 0.0, 0.0, 0.0], dtype=R.dtype), q.shape
    )
    q = jnp.where(ok[..., None], q, identity)
    q = jnp.where(q[..., :1] < 0, -q, q)
    return _safe_normalize(q)


@jax.jit
def quat_slerp(q0, q1, t) -> Array:
    """Spherical linear interpolation along the shortest path (q1 ~ -q1).

    Args:
      q0: (..., 4) unit quaternions, wxyz (value at t = 0).
      q1: (..., 4) unit quaternions, wxyz (value at t = 1).
      t: (...) or scalar interpolation parameter, broadcast against the batch.

    Returns:
      (..., 4) unit quaternions, wxyz.

    References:
      Shoemake (1985); computed as q0 * exp(t log(q0^-1 q1)) (jaxlie `SO3.interpolate`).
    """
    q0 = _vec(q0, 4, "quat_slerp")
    q1 = _vec(q1, 4, "quat_slerp")
    rel = quat_mul(quat_inv(q0), q1)  # _quat_log picks the w >= 0 (shortest) branch
    shape = jnp.broadcast_shapes(q0.shape[:-1], q1.shape[:-1])
    t = _bcast_param(t, shape, q0.dtype)
    return quat_mul(q0, _quat_exp(t[..., None] * _quat_log(rel)))


# ----------------------------------------------------------------------------- Euler angles


def _rot_axis(angle, axis: int) -> Array:
    angle = _as_float(angle)
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, one = jnp.zeros_like(angle), jnp.ones_like(angle)
    if axis == 0:
        rows = [[one, o, o], [o, c, -s], [o, s, c]]
    elif axis == 1:
        rows = [[c, o, s], [o, one, o], [-s, o, c]]
    else:
        rows = [[c, -s, o], [s, c, o], [o, o, one]]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


@jax.jit
def rot_x(angle) -> Array:
    """Rotation about x by `angle` (...) radians -> (..., 3, 3)."""
    return _rot_axis(angle, 0)


@jax.jit
def rot_y(angle) -> Array:
    """Rotation about y by `angle` (...) radians -> (..., 3, 3)."""
    return _rot_axis(angle, 1)


@jax.jit
def rot_z(angle) -> Array:
    """Rotation about z by `angle` (...) radians -> (..., 3, 3)."""
    return _rot_axis(angle, 2)


@jax.jit
def yaw_pitch_roll_to_matrix(ypr) -> Array:
    """R = Rz(yaw) Ry(pitch) Rx(roll), the rotation the paper's eq. 3 inverts.

    The paper calls this "ZXY order"; its formulas are those of Rz Ry Rx
    (scipy `Rotation.from_euler("ZYX", [yaw, pitch, roll])`, intrinsic).

    Args:
      ypr: (..., 3) [yaw, pitch, roll] radians.

    Returns:
      (..., 3, 3) rotation matrices.

    References:
      Butt et al. 2021, eq. 3.
    """
    ypr = _vec(ypr, 3, "yaw_pitch_roll_to_matrix")
    return _matmul(_matmul(rot_z(ypr[..., 0]), rot_y(ypr[..., 1])), rot_x(ypr[..., 2]))


@jax.jit
def matrix_to_yaw_pitch_roll(R) -> Array:
    """Paper eq. 3: yaw = atan2(r21, r11), pitch = atan2(-r31, sqrt(r32^2 + r33^2)), roll = atan2(r32, r33).

    Indices are 1-based as in the paper. Yaw, roll in (-pi, pi], pitch in
    [-pi/2, pi/2]. At gimbal lock (r11^2 + r21^2 below machine epsilon, i.e.
    pitch within ~1e-8 rad of +-90 deg in float64) the formulas are 0/0; there
    roll is set to 0 and yaw = atan2(-r12, r22), which reproduces R for both
    pitch signs. The threshold balances the two errors (rounding / cos(pitch)
    versus cos(pitch)), so the round trip matrix -> ypr -> matrix is accurate
    to ~sqrt(eps) in the worst case and to ~eps away from gimbal lock.

    Args:
      R: (..., 3, 3) rotation matrices (z is the vertical axis of the formulas).

    Returns:
      (..., 3) [yaw, pitch, roll] radians.

    References:
      Butt et al. 2021, eq. 3.
    """
    R = _mat(R, "matrix_to_yaw_pitch_roll")
    r11, r21, r31 = R[..., 0, 0], R[..., 1, 0], R[..., 2, 0]
    r32, r33 = R[..., 2, 1], R[..., 2, 2]
    r12, r22 = R[..., 0, 1], R[..., 1, 1]
    gimbal = (r11 * r11 + r21 * r21) < float(jnp.finfo(R.dtype).eps)
    yaw_regular = _safe_atan2(jnp.where(gimbal, 0.0, r21), jnp.where(gimbal, 1.0, r11))
    roll_regular = _safe_atan2(jnp.where(gimbal, 0.0, r32), jnp.where(gimbal, 1.0, r33))
    yaw = jnp.where(gimbal, _safe_atan2(-r12, r22), yaw_regular)
    roll = jnp.where(gimbal, 0.0, roll_regular)
    pitch = _safe_atan2(-r31, _safe_norm(jnp.stack([r32, r33], axis=-1)))
    return jnp.stack([yaw, pitch, roll], axis=-1)


# ----------------------------------------------------------------------------- distances, interpolation


@jax.jit
def geodesic_angle(R_a, R_b) -> Array:
    """Angle of the relative rotation R_a^T R_b, in [0, pi] radians.

    Uses atan2(|skew part|, (trace - 1) / 2) = atan2(sin t, cos t) instead of
    arccos, which loses precision (and has infinite slope) at 0 and pi.

    Args:
      R_a: (..., 3, 3) rotation matrices.
      R_b: (..., 3, 3) rotation matrices (broadcast against R_a).

    Returns:
      (...) angles in radians.

    References:
      Huynh, "Metrics for 3D rotations", JMIV 2009 (Phi_6); Sophus `SO3::logAndTheta`.
    """
    R_a = _mat(R_a, "geodesic_angle")
    R_b = _mat(R_b, "geodesic_angle")
    rel = jnp.einsum("...ji,...jk->...ik", R_a, R_b)
    skew = 0.5 * jnp.stack(
        [
            rel[..., 2, 1] - rel[..., 1, 2],
            rel[..., 0, 2] - rel[..., 2, 0],
            rel[..., 1, 0] - rel[..., 0, 1],
        ],
        axis=-1,
    )
    cos = 0.5 * (rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2] - 1.0)
    return _safe_atan2(_safe_norm(skew), cos)


@jax.jit
def slerp_matrix(R0, R1, t) -> Array:
    """Geodesic interpolation R0 exp(t log(R0^T R1)) (shortest path).

    Args:
      R0: (..., 3, 3) rotations at t = 0.
      R1: (..., 3, 3) rotations at t = 1.
      t: (...) or scalar interpolation parameter, broadcast against the batch.

    Returns:
      (..., 3, 3) rotation matrices.

    References:
      Shoemake (1985).
    """
    R0 = _mat(R0, "slerp_matrix")
    R1 = _mat(R1, "slerp_matrix")
    rel = jnp.einsum("...ji,...jk->...ik", R0, R1)
    w = so3_log(rel)
    t = _bcast_param(t, w.shape[:-1], w.dtype)
    return _matmul(R0, so3_exp(t[..., None] * w))


def resample_rotations(R, src_fps: float, dst_fps: float) -> Array:
    """Resample a rotation sequence in time by slerp between neighbouring frames.

    Output frame k sits at source time k * src_fps / dst_fps (in source frames);
    T' = floor((T - 1) * dst_fps / src_fps + 1e-6) + 1, so the output never
    extrapolates past the last source frame (the rule of
    `rotations_np.resample_times`, shared with the host-side resampling).
    Works for up- and downsampling. Frame times are computed with numpy on the
    host (static shapes), then a gather and one batched slerp.

    Args:
      R: (T, ..., 3, 3) rotations, time axis first.
      src_fps: source frame rate (Hz, > 0).
      dst_fps: target frame rate (Hz, > 0).

    Returns:
      (T', ..., 3, 3) rotations.
    """
    R = _mat(R, "resample_rotations")
    if R.ndim < 3:
        raise ValueError(
            f"resample_rotations: expected (T, ..., 3, 3), got {tuple(R.shape)}"
        )
    if not (src_fps > 0 and dst_fps > 0):
        raise ValueError(
            f"resample_rotations: fps must be > 0, got src={src_fps} dst={dst_fps}"
        )
    nb = rotations_np.resample_neighbours(R.shape[0], float(src_fps), float(dst_fps))
    if nb is None:
        return R
    i0, frac = nb
    frac = jnp.asarray(frac.reshape((len(i0),) + (1,) * (R.ndim - 3)), dtype=R.dtype)
    R0, R1 = R[jnp.asarray(i0)], R[jnp.asarray(i0 + 1)]
    return slerp_matrix(R0, R1, jnp.broadcast_to(frac, R0.shape[:-2]))


# ----------------------------------------------------------------------------- projection, checks


@jax.jit
def project_to_so3(M) -> Array:
    """Nearest rotation (Frobenius) to each 3x3 matrix: U diag(1, 1, det(U V^T)) V^T.

    Differentiable at rotations too: the SVD's own gradient is NaN there (repeated
    singular values), so a custom JVP uses the polar-factor derivative
    dR = U' Omega V^T, Omega_ij = (X_ij - X_ji) / (s_i + s_j), X = U'^T dM V, which only
    needs s_i + s_j > 0 (s with the sign flip of the det correction folded in).

    Args:
      M: (..., 3, 3) arbitrary matrices.

    Returns:
      (..., 3, 3) rotation matrices (det = +1 even for reflections).

    References:
      Horn, Hilden, Negahdaripour (1988); Umeyama (1991) det correction; Higham,
      "Functions of Matrices" (2008), polar decomposition derivative.
    """
    M = _mat(M, "project_to_so3")
    return _project(M)


def _signed_svd(M: Array) -> tuple[Array, Array, Array]:
    """M = U' diag(s') V^T with det(U' V^T) = +1 (last singular pair sign-folded)."""
    U, S, Vt = jnp.linalg.svd(M, full_matrices=False)
    d = jnp.linalg.det(_matmul(U, Vt))
    flip = jnp.where(d < 0, -1.0, 1.0)
    ones = jnp.ones_like(flip)
    D = jnp.stack([ones, ones, flip], axis=-1)
    return U * D[..., None, :], S * D, Vt


@jax.custom_jvp
def _project(M: Array) -> Array:
    U, _, Vt = _signed_svd(M)
    return _matmul(U, Vt)


@_project.defjvp
def _project_jvp(primals, tangents):
    (M,), (dM,) = primals, tangents
    U, S, Vt = _signed_svd(M)
    R = _matmul(U, Vt)
    X = jnp.einsum("...ji,...jk,...lk->...il", U, dM, Vt)  # U^T dM V
    denom = S[..., :, None] + S[..., None, :]
    # Shim to avoid NaNs in jnp.where branches: s_i + s_j = 0 only for rank-deficient input.
    ok = jnp.abs(denom) > float(jnp.finfo(M.dtype).tiny)
    omega = jnp.where(ok, (X - _transpose(X)) / jnp.where(ok, denom, 1.0), 0.0)
    return R, _matmul(_matmul(U, omega), Vt)


@jax.jit
def orthonormality_error(M) -> Array:
    """Frobenius norm of M^T M - I, plus `REFLECTION_PENALTY` (1e6) when det(M) < 0.

    A matrix is a rotation iff this is ~0; the penalty keeps reflections (which
    are orthonormal) from passing a threshold test.

    Args:
      M: (..., 3, 3) matrices.

    Returns:
      (...) non-negative errors.
    """
    M = _mat(M, "orthonormality_error")
    MtM = jnp.einsum("...ji,...jk->...ik", M, M)
    E = MtM - jnp.broadcast_to(jnp.eye(3, dtype=M.dtype), MtM.shape)
    err = jnp.sqrt(jnp.sum(E * E, axis=(-2, -1)))
    return jnp.where(jnp.linalg.det(M) < 0, err + REFLECTION_PENALTY, err)
