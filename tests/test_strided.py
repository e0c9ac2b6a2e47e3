"""Online prediction with the streaming predictor's stride scheme (`imupose.inference.strided`)."""

import jax
import numpy as np
import pytest

from helpers.models import write_untrained_model
from imupose.core import configs
from imupose.inference import mc_dropout, strided
from imupose.inference import loading


@pytest.mark.parametrize("T, past, future, stride", [(1, 5, 3, 4), (37, 10, 4, 5), (200, 130, 30, 20), (9, 0, 0, 1)])
def test_every_frame_kept_once_with_its_context(T, past, future, stride):
    idx, valid, off, first = strided.strided_windows(T, past, future, stride)
    kept = np.concatenate([idx[w, off[w]: off[w] + stride] for w in range(len(first))])[:T]
    np.testing.assert_array_equal(kept, np.arange(T))
    for w, f in enumerate(first):
        frames = idx[w][valid[w].astype(bool)]
        for t in range(f, min(f + stride, T)):
            assert frames.min() <= max(t - past, 0) and frames.max() >= min(t + future, T - 1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    return loading.load_model(write_untrained_model(d, configs.get_config("tiny")))


@pytest.mark.slow
def test_stride_one_is_the_per_frame_window(tiny):
    x = np.random.default_rng(0).normal(0, 0.5, (45, tiny.config.model.input_dim)).astype(np.float32)
    a = mc_dropout.predict_online(tiny, x, key=None, num_samples=1, past=12, future=5)
    b = strided.predict_online_strided(tiny, x, key=None, num_samples=1, past=12, future=5, stride=1)
    np.testing.assert_allclose(np.asarray(a.mean), np.asarray(b.mean), atol=1e-5)
    np.testing.assert_allclose(np.asarray(a.sigma), np.asarray(b.sigma), atol=1e-5)
    c = strided.predict_online_strided(tiny, x, key=jax.random.key(0), num_samples=3, past=12, future=5, stride=8)
    assert np.asarray(c.mean).shape == (45, tiny.config.model.output_dim)
    assert np.all(np.isfinite(np.asarray(c.sigma))) and np.all(np.asarray(c.sigma) > 0)
