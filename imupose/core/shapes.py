"""Padded lengths: few compiled shapes for sequences of many lengths (numpy only, no JAX)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def bucket_length(n: int, minimum: int = 16) -> int:
    """The smallest of minimum * 2^(k/2) (rounded up to a multiple of 8) that is >= n.

    Padding sequence lengths to these buckets bounds the number of compiled shapes (one per
    bucket) at under 42% extra work.
    """
    k = 0
    while True:
        b = int(np.ceil(minimum * 2.0 ** (k / 2) / 8.0)) * 8
        if b >= n:
            return b
        k += 1


def pad_frames(a, length: int, axis: int = 0) -> np.ndarray:
    """`a` (numpy or JAX, at least one entry along `axis`) padded to `length` entries there by repeating its last
    entry (a repeated rotation is still a rotation); unchanged when it is that long already."""
    a = np.asarray(a)
    n = a.shape[axis]
    if n >= length:
        return a
    last = np.take(a, [n - 1], axis=axis)
    reps = [1] * a.ndim
    reps[axis] = length - n
    return np.concatenate([a, np.tile(last, reps)], axis=axis)


def framewise(fn: Callable, *frames, minimum: int = 64, **settings) -> np.ndarray:
    """fn(*frames, **settings) for a function that maps each frame (entry of axis 0) of its positional arrays on
    its own, evaluated on them padded to `bucket_length(T, minimum)` frames (`pad_frames`; None passes as is)
    and cut back to T: eager JAX code then compiles once per bucket instead of once per sequence length.

    Args:
      fn: the per-frame function; its result has T frames on axis 0.
      frames: arrays with the same T on axis 0, or None.
      minimum: the smallest bucket.
      settings: keyword arguments passed unchanged.

    Returns:
      numpy, (T, ...).
    """
    given = [f for f in frames if f is not None]
    if not given:
        raise ValueError("framewise: no frames given (every positional argument is None)")
    n = np.shape(given[0])[0]
    if n == 0:
        return np.asarray(fn(*frames, **settings))
    length = bucket_length(n, minimum)
    padded = [None if f is None else pad_frames(f, length) for f in frames]
    return np.asarray(fn(*padded, **settings))[:n]
