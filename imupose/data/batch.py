"""The batch records that flow from the data pipeline into training and evaluation, and the padded lengths."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:  # annotations only: the bank's worker processes import this module and stay free of JAX
    import jax


class RawBatch(NamedTuple):
    """Motion windows before sensor synthesis, as the bank's samplers yield them (numpy).

    rot: (B, T, 24, 3, 3) float32 SMPL-24 local rotations (joint 0 = global pelvis orientation).
    mask: (B, T) float32, 1 for real frames, 0 for padding.
    """

    rot: jax.Array
    mask: jax.Array


class Batch(NamedTuple):
    """Model-ready arrays.

    x: (B, T, D) float32 model inputs (see `features.model_inputs`).
    y: (B, T, O) float32 targets (O = 45 for exp maps of the 15 predicted joints).
    mask: (B, T) float32, 1 for real frames, 0 for padding.
    aux: (B, T, A) float32 auxiliary targets (pitchroll3+rate: the rate inputs), or (B, T, 0).
    """

    x: jax.Array
    y: jax.Array
    mask: jax.Array
    aux: jax.Array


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
