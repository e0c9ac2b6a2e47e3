"""Training losses: the Gaussian NLL of eq. 6 and the auxiliary rate reconstruction."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def masked_sum(per_component: jax.Array, mask: jax.Array) -> jax.Array:
    """(B,) sum over valid frames and components of a (B, T, C) array."""
    return jnp.sum(jnp.sum(per_component, axis=-1) * mask, axis=-1)


def nll_per_sequence(mean, sigma, y, mask) -> jax.Array:
    """(B,) eq. 6 for each subsequence: sum over valid frames t and components j of
    (y - mu)^2 / sigma^2 + ln sigma^2."""
    z = (y - mean) / sigma
    return masked_sum(z * z + 2.0 * jnp.log(sigma), mask)


def gaussian_nll(mean: jax.Array, sigma: jax.Array, y: jax.Array, mask: jax.Array) -> jax.Array:
    """Gaussian negative log-likelihood with diagonal covariance, as the training loss.

    Per subsequence the sum over its valid frames and all components of (y - mu)^2 / sigma^2 + ln sigma^2
    (the constant ln 2 pi and the factor 1/2 are dropped, as in the paper), then the mean over the batch.
    The scale (sum over frames, not mean) is the paper's; it matters because gradients are clipped to
    global norm 1.

    Args:
      mean, sigma, y: (B, T, O) float32; sigma > 0.
      mask: (B, T) float32, 1 for valid frames.

    Returns:
      () float32 loss.

    References:
      Butt et al. 2021, eq. 6.
    """
    return jnp.mean(nll_per_sequence(mean, sigma, y, mask))


def aux_loss(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Auxiliary rate reconstruction: squared error summed over valid frames and components, mean over
    the batch (the same scale as `gaussian_nll`)."""
    d = pred - target
    return jnp.mean(masked_sum(d * d, mask))
