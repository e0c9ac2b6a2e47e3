"""Online prediction of a whole sequence with the streaming predictor's stride scheme, batched.

`mc_dropout.predict_online` runs one window per frame ([t - past, t + future], keeping frame t). The streaming
predictor (`imupose.inference.stream`) instead runs one window of past + stride + future frames every `stride`
frames and keeps the `stride` frames in its middle, so every pose still has at least `past` frames of history
(except at the start) and `future` frames of look-ahead (except at the end), for about 1/stride of the compute.
`predict_online_strided` applies that scheme to a recorded sequence, `chunk` windows per batched MC-dropout call,
which is what `imupose evaluate --mode online --stride N` uses.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from imupose.core.shapes import bucket_length
from imupose.inference import mc_dropout as mc


@functools.partial(jax.jit, static_argnames=("apply_fn", "num_samples", "stride"))
def _strided_chunk(apply_fn, params, xw, mw, off, key, *, num_samples, stride):
    means, sigmas = mc._sample(apply_fn, params, xw, key, num_samples, mw)  # (M, C, L, O)
    idx = (off[:, None] + jnp.arange(stride)[None, :])[None, :, :, None]  # (1, C, S, 1)
    return jnp.take_along_axis(means, idx, axis=2), jnp.take_along_axis(sigmas, idx, axis=2)  # (M, C, S, O)


def strided_windows(num_frames: int, past: int, future: int, stride: int):
    """The windows of the stride scheme over T = `num_frames` frames.

    Returns:
      idx (W, L) int frame indices of each window (L = past + stride + future, or the `bucket_length` of T when
      that is shorter, so clips of many lengths share few compiled shapes; padding repeats the last frame and is
      masked), valid (W, L) bool, off (W,) position of the window's first kept frame, first (W,) that frame's
      index; window w keeps frames first[w] .. first[w] + stride - 1 (those < T).
    """
    if past < 0 or future < 0 or stride < 1:
        raise ValueError(f"need past >= 0, future >= 0, stride >= 1; got {past}, {future}, {stride}")
    L = min(past + stride + future, bucket_length(max(num_frames, stride)))
    first = np.arange(0, num_frames, stride)
    start = np.maximum(first - past, 0)
    end = np.minimum(first + stride + future, num_frames)  # exclusive
    idx = start[:, None] + np.arange(L)[None, :]
    valid = idx < end[:, None]
    return np.minimum(idx, num_frames - 1), valid, first - start, first


def predict_online_strided(model, x, *, key: jax.Array | None = None, num_samples: int = 20, past: int = 130,
                           future: int = 30, stride: int = 20, chunk: int = 16,
                           sigma_scale: float | None = None, progress=None) -> mc.Prediction:
    """Online mode with the stride scheme: every `stride` frames one window [first - past, first + stride +
    future) (clipped to the sequence), keeping its frames first .. first + stride - 1.

    Args:
      model: as in `mc_dropout.predict_offline`.
      x: (T, D) inputs of one sequence.
      key, num_samples, sigma_scale: as in `mc_dropout.predict_offline`; call c uses fold_in(key, c).
      past, future: window sizes in frames; stride: poses kept per window (frames, >= 1).
      chunk: windows per batched call (memory: chunk x window x M activations).
      progress: optional callable(frames_done) called after each chunk (a progress bar's update).

    Returns:
      `mc_dropout.Prediction` of (T, O) arrays.
    """
    apply_fn, dim, params, cal, _ = mc.resolve(model, sigma_scale)
    mc.check_mc_samples(num_samples, key)
    x = np.asarray(x, np.float32)
    if x.ndim != 2 or x.shape[-1] != (dim or x.shape[-1]) or x.shape[0] == 0:
        raise ValueError(f"expected inputs of shape (time, {dim or 'D'}), got {x.shape}")
    T = x.shape[0]
    stride = int(max(1, min(stride, T)))
    idx, valid, off, _ = strided_windows(T, past, future, stride)
    W = idx.shape[0]
    C = max(1, min(chunk, 1 << (W - 1).bit_length()))  # a power of two up to `chunk`: few compiled shapes
    idx, valid, off = mc.pad_windows(C, idx, valid, off)
    means, sigmas = [], []
    for i, s in enumerate(range(0, idx.shape[0], C)):
        k = None if key is None else jax.random.fold_in(key, i)
        m, sg = _strided_chunk(apply_fn, params, x[idx[s : s + C]], valid[s : s + C], off[s : s + C], k,
                               num_samples=num_samples, stride=stride)
        means.append(m)
        sigmas.append(sg)
        if progress is not None:
            progress(min(stride * C, max(T - s * stride, 0)))
    M = means[0].shape[0]
    means = np.concatenate(means, axis=1).reshape(M, -1, means[0].shape[-1])
    sigmas = np.concatenate(sigmas, axis=1).reshape(M, -1, sigmas[0].shape[-1])
    return mc.calibrated_frames(means, sigmas, cal, x)
