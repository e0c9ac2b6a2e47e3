"""Frame-rate conversion: rotation sequences by slerp, per-frame values (sigma) linearly, windows in seconds."""

from __future__ import annotations

import math

import jax
import numpy as np

from imupose.core import shapes
from imupose.geometry import rotations, rotations_np

# The online window of the paper, [130, 30] frames at 60 Hz, in seconds: every model rate gets the same
# context and the same latency (`window_frames`).
ONLINE_WINDOW_S = (130 / 60.0, 30 / 60.0)
# Frame rate of the models that do not record one (the shipped weights and checkpoints before rates were
# recorded all have data.fps = 60 in their config).
DEFAULT_MODEL_FPS = 60.0


def same_rate(a: float, b: float) -> bool:
    """True when two frame rates (Hz) are equal to within 1e-6 relative."""
    return abs(float(a) - float(b)) <= 1e-6 * max(abs(float(a)), abs(float(b)), 1e-12)


def seconds_to_frames(seconds: float, fps: float) -> int:
    """round(seconds * fps), at least 0: a duration in seconds as a number of frames at `fps` (Hz)."""
    if not (math.isfinite(seconds) and seconds >= 0 and fps > 0):
        raise ValueError(f"need seconds >= 0 and fps > 0, got {seconds}, {fps}")
    return int(round(seconds * fps + 1e-9))


def window_frames(window_s: tuple[float, float], fps: float) -> tuple[int, int]:
    """(past, future) frames at `fps` of a (past, future) window in seconds (ONLINE_WINDOW_S at 60 Hz = 130, 30)."""
    return seconds_to_frames(window_s[0], fps), seconds_to_frames(window_s[1], fps)


def num_frames_at(num_frames: int, src_fps: float, dst_fps: float) -> int:
    """Frames of a `num_frames` sequence at `src_fps` resampled to `dst_fps` without extrapolating:
    floor((T - 1) * dst / src + RESAMPLE_TOL) + 1, the one rule of `rotations_np.resample_times`."""
    if num_frames <= 1:
        return int(num_frames)
    return math.floor((num_frames - 1) * dst_fps / src_fps + rotations_np.RESAMPLE_TOL) + 1


def frame_times(num_frames: int, fps: float) -> np.ndarray:
    """(T,) float64 time of each frame in seconds, frame 0 at 0."""
    return np.arange(num_frames, dtype=np.float64) / float(fps)


def _positions(num_src: int, src_fps: float, times_s) -> tuple[np.ndarray, np.ndarray]:
    """For each time: the source frame i0 before it (<= T - 2) and the fraction toward i0 + 1, clamped to
    [0, (T - 1) / src_fps] (times past the last source frame hold it: no extrapolation)."""
    s = np.clip(np.asarray(times_s, np.float64) * float(src_fps), 0.0, num_src - 1)
    i0 = np.clip(np.floor(s + 1e-9).astype(np.int64), 0, max(num_src - 2, 0))
    return i0, np.clip(s - i0, 0.0, 1.0)


def rotations_at(R, src_fps: float, times_s) -> np.ndarray:
    """Rotations of a sequence at arbitrary times, by slerp between the neighbouring frames.

    Args:
      R: (T, ..., 3, 3) rotations at `src_fps` (Hz), time axis first.
      src_fps: frame rate of R.
      times_s: (N,) times in seconds (frame 0 at 0); clamped to the sequence, so an end is held.

    Returns:
      (N, ..., 3, 3) numpy rotations, R's dtype.
    """
    R = np.asarray(R)
    if R.ndim < 3 or R.shape[-2:] != (3, 3):
        raise ValueError(f"rotations_at: expected (T, ..., 3, 3), got {R.shape}")
    n = len(np.asarray(times_s))
    if R.shape[0] == 1:
        return np.broadcast_to(R[:1], (n,) + R.shape[1:]).copy()
    i0, frac = _positions(R.shape[0], src_fps, times_s)
    # The neighbours are gathered on the host and the count padded to a `bucket_length`: sequences of every
    # length share a few compiled slerps, instead of each eager op compiling anew for each clip's length.
    n_pad = shapes.bucket_length(n, 64)
    i0, frac = shapes.pad_frames(i0, n_pad), shapes.pad_frames(frac, n_pad)
    frac = frac.reshape((n_pad,) + (1,) * (R.ndim - 3)).astype(R.dtype)
    f = np.broadcast_to(frac, (n_pad,) + R.shape[1:-2])
    return np.asarray(_slerp(R[i0], R[i0 + 1], f))[:n]


_slerp = jax.jit(rotations.slerp_matrix)


def linear_at(x, src_fps: float, times_s) -> np.ndarray:
    """(T, ...) values at `src_fps` -> (N, ...) at `times_s` (seconds, clamped) by linear interpolation."""
    x = np.asarray(x)
    n = len(np.asarray(times_s))
    if x.shape[0] == 1:
        return np.broadcast_to(x[:1], (n,) + x.shape[1:]).copy()
    i0, frac = _positions(x.shape[0], src_fps, times_s)
    frac = frac.reshape((n,) + (1,) * (x.ndim - 1)).astype(x.dtype if x.dtype.kind == "f" else np.float64)
    return ((1 - frac) * x[i0] + frac * x[i0 + 1]).astype(x.dtype if x.dtype.kind == "f" else np.float64)


def to_rate(R, src_fps: float, dst_fps: float) -> np.ndarray:
    """(T, ..., 3, 3) rotations at `src_fps` -> (`num_frames_at(T, src, dst)`, ..., 3, 3) at `dst_fps` (slerp)."""
    return rotations_at(R, src_fps, frame_times(num_frames_at(np.shape(R)[0], src_fps, dst_fps), dst_fps))


def linear_to_rate(x, src_fps: float, dst_fps: float) -> np.ndarray:
    """(T, ...) values at `src_fps` -> (`num_frames_at(T, src, dst)`, ...) at `dst_fps` (linear)."""
    return linear_at(x, src_fps, frame_times(num_frames_at(np.shape(x)[0], src_fps, dst_fps), dst_fps))


def rotations_to_frames(R, src_fps: float, num_frames: int, dst_fps: float) -> np.ndarray:
    """(T', ..., 3, 3) rotations at `src_fps` -> exactly `num_frames` frames at `dst_fps` (slerp; the frames past
    the last source frame hold it). The way back of `to_rate`: one output per frame of the original sequence."""
    return rotations_at(R, src_fps, frame_times(num_frames, dst_fps))


def linear_to_frames(x, src_fps: float, num_frames: int, dst_fps: float) -> np.ndarray:
    """(T', ...) values at `src_fps` -> exactly `num_frames` frames at `dst_fps` (linear; the end is held)."""
    return linear_at(x, src_fps, frame_times(num_frames, dst_fps))
