"""MC dropout sampling, eq. 7-8 reductions, offline and sliding-window inference."""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imupose.core import configs
from imupose.inference import mc_dropout as infer


class _Out(NamedTuple):
    mean: jax.Array
    sigma: jax.Array
    aux: None


def fake_apply(params, x, *, deterministic, key=None, mask=None):
    """A stand-in model: per-frame linear map + a masked whole-window context term + dropout."""
    h = jnp.einsum("btd,do->bto", x, params["w"])
    m = jnp.ones(x.shape[:2], x.dtype) if mask is None else mask
    ctx = jnp.sum(h * m[..., None], axis=1, keepdims=True) / jnp.sum(m, axis=1)[:, None, None]
    mean = h + ctx
    if not deterministic:
        mean = mean * jax.random.bernoulli(key, 0.8, mean.shape).astype(mean.dtype) / 0.8
    return _Out(mean, jax.nn.softplus(h) + 1e-3, None)


@pytest.fixture(scope="module")
def fake():
    w = jax.random.normal(jax.random.key(0), (4, 6))
    x = jax.random.normal(jax.random.key(1), (2, 9, 4))
    return {"w": w}, x


def test_mc_keys_and_deterministic(fake):
    params, x = fake
    k1, k2 = jax.random.key(3), jax.random.key(4)
    m1, s1 = infer.mc_dropout_sample(fake_apply, params, x, k1, num_samples=5)
    assert m1.shape == (5, 2, 9, 6) and s1.shape == (5, 2, 9, 6)
    m1b, _ = infer.mc_dropout_sample(fake_apply, params, x, k1, num_samples=5)
    m2, _ = infer.mc_dropout_sample(fake_apply, params, x, k2, num_samples=5)
    np.testing.assert_array_equal(m1, m1b)
    assert not np.allclose(m1, m2)
    assert not np.allclose(m1[0], m1[1])  # samples differ from each other
    md, sd = infer.mc_dropout_sample(fake_apply, params, x, None, num_samples=1)
    assert md.shape == (1, 2, 9, 6)
    mean, total, epi, ale = infer.combine_mc(md, sd)
    np.testing.assert_array_equal(epi, 0.0)
    np.testing.assert_allclose(total, sd[0], rtol=1e-6)
    with pytest.raises(ValueError, match="key"):
        infer.mc_dropout_sample(fake_apply, params, x, None, num_samples=3)


def test_combine_mc_by_hand():
    means = jnp.array([[1.0, 0.0], [3.0, 0.0]])  # M = 2
    sigmas = jnp.array([[1.0, 2.0], [1.0, 0.0]])
    mean, total, epi, ale = infer.combine_mc(means, sigmas)
    np.testing.assert_allclose(mean, [2.0, 0.0])
    np.testing.assert_allclose(epi, [1.0, 0.0])  # var = (1 + 9) / 2 - 4 = 1
    np.testing.assert_allclose(ale, [1.0, np.sqrt(2.0)])  # mean sigma^2 = 1 and 2
    np.testing.assert_allclose(total, [np.sqrt(2.0), np.sqrt(2.0)])


def test_offline_sigma_scale(fake):
    params, x = fake

    @dataclasses.dataclass
    class Loaded:
        config: object
        params: dict
        meta: dict

    base = infer.predict_offline((fake_apply, params), x, num_samples=1)
    scaled = infer.predict_offline(Loaded(fake_apply, params, {"sigma_scale": 2.0}), x, num_samples=1)
    assert scaled.sigma_scale == 2.0 and base.sigma_scale == 1.0
    np.testing.assert_allclose(scaled.sigma, 2 * base.sigma, rtol=1e-6)
    np.testing.assert_allclose(scaled.sigma_unscaled, base.sigma, rtol=1e-6)
    np.testing.assert_allclose(scaled.mean, base.mean)


def test_window_indices():
    idx, valid, pos = infer.window_indices(6, past=2, future=1)
    assert idx.shape == (6, 4)
    np.testing.assert_array_equal(pos, [0, 1, 2, 2, 2, 2])
    np.testing.assert_array_equal(idx[0][valid[0]], [0, 1])
    np.testing.assert_array_equal(idx[3][valid[3]], [1, 2, 3, 4])
    np.testing.assert_array_equal(idx[5][valid[5]], [3, 4, 5])


def test_online_long_window_equals_offline(fake):
    params, x = fake
    off = infer.predict_offline((fake_apply, params), x[:1], num_samples=1)
    on = infer.predict_online((fake_apply, params), x[0], num_samples=1, past=20, future=20, chunk=4)
    np.testing.assert_allclose(on.mean, off.mean[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(on.sigma, off.sigma[0], rtol=1e-5, atol=1e-6)


def test_online_window_equals_direct_call(fake):
    params, x = fake
    past, future = 3, 2
    on = infer.predict_online((fake_apply, params), x[0], num_samples=1, past=past, future=future, chunk=4)
    for t in (0, 1, 4, 8):
        s, e = max(0, t - past), min(x.shape[1], t + future + 1)
        direct, _ = infer.mc_dropout_sample(fake_apply, params, x[:1, s:e], None, num_samples=1)
        np.testing.assert_allclose(on.mean[t], direct[0, 0, t - s], rtol=1e-5, atol=1e-6)
    mc = infer.predict_online(
        (fake_apply, params), x[0], key=jax.random.key(0), num_samples=4, past=past, future=future, chunk=4
    )
    assert mc.mean.shape == (9, 6) and float(jnp.max(mc.sigma_epistemic)) > 0


@pytest.mark.slow
def test_real_model_online_matches_window():
    model = pytest.importorskip("imupose.network.model")
    cfg = configs.get_config("tiny").model
    cfg = dataclasses.replace(cfg, dense=8, hidden=4)
    params = model.init(jax.random.key(0), cfg)
    x = jax.random.normal(jax.random.key(1), (12, cfg.input_dim))
    on = infer.predict_online((cfg, params), x, num_samples=1, past=4, future=2, chunk=8)
    t, s, e = 7, 3, 10
    direct = infer.predict_offline((cfg, params), x[None, s:e], num_samples=1)
    np.testing.assert_allclose(on.mean[t], direct.mean[0, t - s], rtol=1e-4, atol=1e-5)
    off = infer.predict_offline((cfg, params), x[None], num_samples=1)
    full = infer.predict_online((cfg, params), x, num_samples=1, past=20, future=20)
    np.testing.assert_allclose(full.mean, off.mean[0], rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_no_retrace_for_same_config(fake):
    cfg = dataclasses.replace(configs.get_config("tiny").model, dense=8, hidden=4)
    params = pytest.importorskip("imupose.network.model").init(jax.random.key(0), cfg)
    x = jnp.zeros((1, 5, cfg.input_dim))
    infer.predict_offline((cfg, params), x, key=jax.random.key(1), num_samples=2)
    n = infer.mc_dropout_sample._cache_size()
    infer.predict_offline((dataclasses.replace(cfg), params), x + 1.0, key=jax.random.key(2), num_samples=2)
    assert infer.mc_dropout_sample._cache_size() == n


def _novelty_for(x, alpha=1.0):
    from imupose.inference import novelty

    stats = novelty.fit_stats(np.random.default_rng(0).normal(size=(200, x.shape[-1])))
    return dataclasses.replace(stats, alpha=np.float32(alpha))


def test_stored_novelty_widens_sigma_per_frame(fake):
    """A stored input-novelty calibration multiplies sigma by scale * max(d, 1)^alpha per frame; an explicit
    sigma_scale replaces the whole stored calibration."""
    from imupose.inference import novelty

    params, x = fake
    x = x.at[1, 4:].multiply(5.0)  # some frames far from the calibration inputs

    @dataclasses.dataclass
    class Loaded:
        config: object
        params: dict
        meta: dict

    nov = _novelty_for(x)
    loaded = Loaded(fake_apply, params, {"sigma_scale": 2.0, "novelty": nov})
    base = infer.predict_offline((fake_apply, params), x, num_samples=1)
    got = infer.predict_offline(loaded, x, num_samples=1)
    d = np.asarray(novelty.distance(nov, x))
    assert got.input_distance.shape == x.shape[:2]
    np.testing.assert_allclose(got.input_distance, d, rtol=1e-6)
    assert d[1, 4:].min() > 3 > d[0].max() / 2  # the scaled frames are far
    f = 2.0 * np.maximum(d, 1.0)
    np.testing.assert_allclose(got.sigma, f[..., None] * base.sigma, rtol=1e-5)
    np.testing.assert_allclose(got.sigma_aleatoric, f[..., None] * base.sigma_aleatoric, rtol=1e-5)
    override = infer.predict_offline(loaded, x, num_samples=1, sigma_scale=1.0)
    assert override.input_distance is None
    np.testing.assert_allclose(override.sigma, base.sigma, rtol=1e-6)
    online = infer.predict_online(loaded, x[1], num_samples=1, past=3, future=2)
    np.testing.assert_allclose(online.input_distance, d[1], rtol=1e-6)
    np.testing.assert_allclose(online.sigma / online.sigma_unscaled, np.broadcast_to(f[1][:, None], online.sigma.shape),
                               rtol=1e-5)
