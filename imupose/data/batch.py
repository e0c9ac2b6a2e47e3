"""The batch records that flow from the data pipeline into training and evaluation."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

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
