"""Host-side (NumPy) rotation resampling for data preparation in worker processes.

`rotations.resample_rotations` is the JAX version; this one exists so that parsing workers stay
NumPy-only (no JAX in forked/spawned processes) and so that float64 is used throughout.
"""

from __future__ import annotations

import numpy as np


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) wxyz unit quaternions, w >= 0 (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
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
    """(..., 4) wxyz -> (..., 3, 3); normalises first."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
    return np.stack(m, axis=-1).reshape(q.shape[:-1] + (3, 3))


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-path slerp between (..., 4) quaternions at (...,) fractions t."""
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


def resample_times(num_frames: int, src_fps: float, dst_fps: float) -> np.ndarray:
    """Fractional source frame indices of the resampled frames (same start, no extrapolation)."""
    duration = (num_frames - 1) / src_fps
    n = int(np.floor(duration * dst_fps + 1e-6)) + 1
    return np.minimum(np.arange(n) * (src_fps / dst_fps), num_frames - 1)


def _neighbours(num_frames: int, src_fps: float, dst_fps: float) -> tuple[np.ndarray, np.ndarray]:
    """For each resampled frame: the source frame before it (i0, < T-1) and the fraction t toward i0+1."""
    s = resample_times(num_frames, src_fps, dst_fps)
    i0 = np.minimum(np.floor(s).astype(np.int64), num_frames - 2)
    return i0, s - i0


def resample_quats(q: np.ndarray, src_fps: float, dst_fps: float) -> np.ndarray:
    """(T, ..., 4) quaternions at src_fps -> (T', ..., 4) at dst_fps by slerp."""
    if q.shape[0] == 1 or abs(src_fps - dst_fps) < 1e-9:
        return q.copy()
    i0, t = _neighbours(q.shape[0], src_fps, dst_fps)
    t = np.broadcast_to(t.reshape((-1,) + (1,) * (q.ndim - 2)), (len(t),) + q.shape[1:-1])
    return quat_slerp(q[i0], q[i0 + 1], t)


def resample_linear(x: np.ndarray, src_fps: float, dst_fps: float) -> np.ndarray:
    """(T, ...) values at src_fps -> (T', ...) by linear interpolation."""
    if x.shape[0] == 1 or abs(src_fps - dst_fps) < 1e-9:
        return x.copy()
    i0, t = _neighbours(x.shape[0], src_fps, dst_fps)
    t = t.reshape((-1,) + (1,) * (x.ndim - 1))
    return (1 - t) * x[i0] + t * x[i0 + 1]
