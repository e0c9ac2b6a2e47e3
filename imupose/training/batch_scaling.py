"""The learning-rate rule for training at another batch size than the recipe's (batch 16, lr 1e-3).

Adam's update size does not grow with the batch, but a larger batch averages out gradient noise, so the
step can grow with it; the square-root rule (Hoffer et al. 2017, Malladi et al. 2022 for Adam) keeps the
noise scale of the updates the same: lr(B) = lr(16) * sqrt(B / 16). The exponential decay is kept per
training sample seen (decay_steps(B) = decay_steps(16) * 16 / B), so a run that sees the same data ends at
the same learning rate whatever its batch size.
"""

from __future__ import annotations

import math

from imupose.core import configs

RULES = ("sqrt", "linear", "none")


def scaled_train_overrides(base: configs.TrainConfig, batch_size: int, rule: str = "sqrt") -> list[str]:
    """`--set`-style overrides (train.batch_size, train.learning_rate, train.decay_steps) for `batch_size`.

    Args:
      base: the recipe's train config; its batch_size, learning_rate and decay_steps are the reference.
      batch_size: the new batch size (sequences per step).
      rule: "sqrt" (lr x sqrt(B / B0), the default), "linear" (lr x B / B0) or "none" (lr unchanged);
        decay_steps x B0 / B in every case but "none".

    Raises:
      ValueError: unknown rule or batch_size < 1.
    """
    if rule not in RULES:
        raise ValueError(f"batch-size rule must be one of {RULES}, got {rule!r}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    k = batch_size / base.batch_size
    if rule == "none":
        return [f"train.batch_size={batch_size}"]
    lr = base.learning_rate * (math.sqrt(k) if rule == "sqrt" else k)
    decay = max(1, round(base.decay_steps / k))
    return [f"train.batch_size={batch_size}", f"train.learning_rate={lr:.6g}", f"train.decay_steps={decay}"]
