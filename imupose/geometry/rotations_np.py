"""Host-side rotation maths in NumPy float64, and the one resampling rule.

The readers, the retargeting and the motion-bank workers convert and resample rotations per file: NumPy keeps that
in float64 and free of JAX tracing per file shape (the MVNX fuzz test parses 1,000 files). `imupose.geometry.rotations`
holds the JAX versions used in the model and the training pipeline; `tests/test_rotations.py` checks the two against
each other. This module imports no JAX.

Quaternions are wxyz (scalar first); angles are radians; every function is batch-polymorphic over leading axes.
"""

from __future__ import annotations

import math

import numpy as np

AXES = {"X": 0, "Y": 1, "Z": 2}

# The resampling rule (`resample_times`): output frame k sits at source time k * src_fps / dst_fps (in source frames)
# and T' = floor((T - 1) * dst_fps / src_fps + RESAMPLE_TOL) + 1, so no frame lies past the last source frame. The
# tolerance absorbs the float64 round-off of the frame count ((T - 1) * 0.6 may land 1e-15 below an integer), which
# grows with T: 1e-6 source frames covers any realistic length (1e-9 would not, past ~1e6 frames), and a frame it
# admits past the end lies at most a microframe there and is clamped onto the last source frame.
RESAMPLE_TOL = 1e-6


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions wxyz with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    # Each branch divides by the largest of the four candidate magnitudes (well conditioned).
    s0 = np.sqrt(np.maximum(1.0 + tr, 1e-12)) * 2
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-12)) * 2
    s2 = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-12)) * 2
    s3 = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-12)) * 2
    b0 = np.stack([0.25 * s0, (R[..., 2, 1] - R[..., 1, 2]) / s0, (R[..., 0, 2] - R[..., 2, 0]) / s0,
                   (R[..., 1, 0] - R[..., 0, 1]) / s0], -1)
    b1 = np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s1, 0.25 * s1, (R[..., 0, 1] + R[..., 1, 0]) / s1,
                   (R[..., 0, 2] + R[..., 2, 0]) / s1], -1)
    b2 = np.stack([(R[..., 0, 2] - R[..., 2, 0]) / s2, (R[..., 0, 1] + R[..., 1, 0]) / s2, 0.25 * s2,
                   (R[..., 1, 2] + R[..., 2, 1]) / s2], -1)
    b3 = np.stack([(R[..., 1, 0] - R[..., 0, 1]) / s3, (R[..., 0, 2] + R[..., 2, 0]) / s3,
                   (R[..., 1, 2] + R[..., 2, 1]) / s3, 0.25 * s3], -1)
    q = np.choose(k[..., None], [b0, b1, b2, b3])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions wxyz (any non-zero norm: normalised first) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
    return np.stack(m, axis=-1).reshape(q.shape[:-1] + (3, 3))


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-path slerp between (..., 4) unit quaternions at (...,) fractions t in [0, 1] -> (..., 4)."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[..., None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    st = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / st)
    w1 = np.where(small, t, np.sin(t * theta) / st)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle (rotation vector, radians) -> (..., 3, 3) by Rodrigues."""
    aa = np.asarray(aa, np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    small = theta < 1e-8
    axis = aa / np.where(small, 1.0, theta)
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(aa.shape[:-1] + (3, 3))
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    R = np.eye(3) + s * K + (1 - c) * (K @ K)
    # First order for tiny angles: R = I + [aa]x.
    ax, ay, az = np.moveaxis(aa, -1, 0)
    R1 = np.eye(3) + np.stack([zero, -az, ay, az, zero, -ax, -ay, ax, zero], -1).reshape(R.shape)
    return np.where(small[..., None], R1, R)


def axis_rotation(angle: np.ndarray, axis: int) -> np.ndarray:
    """(...,) radians about axis 0 (x), 1 (y) or 2 (z) -> (..., 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    if axis == 0:
        m = [o, z, z, z, c, -s, z, s, c]
    elif axis == 1:
        m = [c, z, s, z, o, z, -s, z, c]
    else:
        m = [c, -s, z, s, c, z, z, z, o]
    return np.stack(m, axis=-1).reshape(angle.shape + (3, 3))


def euler_to_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """(..., k) radians about the axes named by `order` (e.g. "ZXY") -> (..., 3, 3).

    Intrinsic composition as in BVH: R = R_order[0](a0) @ R_order[1](a1) @ ...
    """
    out = None
    for i, ax in enumerate(order):
        m = axis_rotation(angles[..., i], AXES[ax])
        out = m if out is None else out @ m
    return out


def matrix_to_euler(R: np.ndarray, order: str) -> np.ndarray:
    """Inverse of `euler_to_matrix` for a 3-axis Tait-Bryan `order`; (..., 3, 3) -> (..., 3) rad."""
    i, j, k = (AXES[a] for a in order)
    if len({i, j, k}) != 3:
        raise ValueError(f"order {order!r}: three distinct axes required")
    # sign of the permutation (i, j, k): +1 for cyclic XYZ/YZX/ZXY.
    sgn = 1.0 if (j - i) % 3 == 1 else -1.0
    # For R = R_i(a) R_j(b) R_k(c): R[i,k] = sgn*sin(b); R[j,k], R[k,k] give a; R[i,j], R[i,i] give c.
    sb = np.clip(sgn * R[..., i, k], -1.0, 1.0)
    b = np.arcsin(sb)
    a = np.arctan2(-sgn * R[..., j, k], R[..., k, k])
    c = np.arctan2(-sgn * R[..., i, j], R[..., i, i])
    # Gimbal lock (|sin b| ~ 1): put everything into a; c = 0.
    lock = np.abs(sb) > 1.0 - 1e-9
    if np.any(lock):
        a_l = np.arctan2(sgn * R[..., k, j], R[..., j, j])
        a = np.where(lock, a_l, a)
        c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], axis=-1)


def max_orthonormality_error(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...,) max |R^T R - I| per matrix (no reflection penalty; compare det separately)."""
    R = np.asarray(R, np.float64)
    return np.abs(np.einsum("...ji,...jk->...ik", R, R) - np.eye(3)).max(axis=(-2, -1))


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3, 3) nearest rotation (Frobenius) by SVD, det forced to +1."""
    u, _, vt = np.linalg.svd(np.asarray(M, np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


# ---------------------------------------------------------------------------------------------- resampling


def resample_times(num_frames: int, src_fps: float, dst_fps: float) -> np.ndarray:
    """(T',) fractional source frame indices of the frames resampled to dst_fps (the rule at `RESAMPLE_TOL`)."""
    n = math.floor((num_frames - 1) * dst_fps / src_fps + RESAMPLE_TOL) + 1
    return np.minimum(np.arange(n) * (src_fps / dst_fps), num_frames - 1)


def resample_neighbours(num_frames: int, src_fps: float, dst_fps: float) -> tuple[np.ndarray, np.ndarray] | None:
    """For each resampled frame: the source frame before it (i0 (T',) int, < T-1) and the fraction t (T',) to i0+1.

    None when nothing moves: one frame, or rates so close that no frame time moves by `RESAMPLE_TOL` frames.
    """
    if num_frames == 1 or abs(src_fps / dst_fps - 1.0) * (num_frames - 1) < RESAMPLE_TOL:
        return None
    s = resample_times(num_frames, src_fps, dst_fps)
    i0 = np.minimum(np.floor(s).astype(np.int64), num_frames - 2)
    return i0, s - i0


def resample_quats(q: np.ndarray, src_fps: float, dst_fps: float) -> np.ndarray:
    """(T, ..., 4) unit quaternions at src_fps -> (T', ..., 4) at dst_fps by slerp (`resample_times`)."""
    nb = resample_neighbours(q.shape[0], src_fps, dst_fps)
    if nb is None:
        return q.copy()
    i0, t = nb
    t = np.broadcast_to(t.reshape((-1,) + (1,) * (q.ndim - 2)), (len(t),) + q.shape[1:-1])
    return quat_slerp(q[i0], q[i0 + 1], t)


def resample_linear(x: np.ndarray, src_fps: float, dst_fps: float) -> np.ndarray:
    """(T, ...) values at src_fps -> (T', ...) at dst_fps by linear interpolation (`resample_times`)."""
    nb = resample_neighbours(x.shape[0], src_fps, dst_fps)
    if nb is None:
        return x.copy()
    i0, t = nb
    t = t.reshape((-1,) + (1,) * (x.ndim - 1))
    return (1 - t) * x[i0] + t * x[i0 + 1]
