"""Padded lengths (`core.shapes`): per-frame conversions of sequences of many lengths compile a few shapes."""

import numpy as np
import pytest

from imupose.core import shapes
from imupose.geometry import rate, rotations_np


def test_bucket_length_bounds_padding():
    for n in range(1, 5000, 7):
        b = shapes.bucket_length(n, 64)
        assert b >= max(n, 64) and b % 8 == 0 and (n <= 64 or b < 1.42 * n)


def test_pad_frames_repeats_the_last_entry():
    a = np.arange(6.0).reshape(3, 2)
    p = shapes.pad_frames(a, 5)
    np.testing.assert_array_equal(p, [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]])
    assert shapes.pad_frames(a, 2) is a
    np.testing.assert_array_equal(shapes.pad_frames(a, 4, axis=1), [[0, 1, 1, 1], [2, 3, 3, 3], [4, 5, 5, 5]])


def test_framewise_is_the_function_on_each_frame():
    x = np.random.default_rng(0).normal(size=(37, 3))
    calls = []

    def f(a, b, *, k):
        calls.append((a.shape, b))
        return a * k

    np.testing.assert_allclose(shapes.framewise(f, x, None, k=2.0), 2 * x)
    assert calls == [((64, 3), None)]
    with pytest.raises(ValueError, match="no frames"):
        shapes.framewise(f, None, None, k=1.0)


def test_rate_conversion_compiles_per_bucket_not_per_length():
    """60 -> 30 Hz conversions of 60 sequences of different lengths reuse a few compiled slerps; before the
    padding, each length compiled its own (one per clip of an evaluation)."""
    rng = np.random.default_rng(1)
    rate._slerp.clear_cache()
    for T in range(200, 260):
        R = rotations_np.axis_angle_to_matrix(rng.normal(0, 0.5, (T, 6, 3))).astype(np.float32)
        out = rate.to_rate(R, 60.0, 30.0)
        assert out.shape == (rate.num_frames_at(T, 60.0, 30.0), 6, 3, 3)
        np.testing.assert_allclose(out[:5], R[::2][:5], atol=1e-5)  # 30 Hz frames sit on every other one
    assert rate._slerp._cache_size() <= 2
