"""Tests for the BiRAE model: shapes, parameter count, fast scan vs references, masking, dropout."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imupose.core import configs
from imupose.network import model


@pytest.fixture(scope="module")
def cfg():
    return configs.get_config("tiny").model


@pytest.fixture(scope="module")
def params(cfg):
    return model.init(jax.random.key(0), cfg)


def _x(cfg, b=3, t=7, seed=1):
    return jax.random.normal(jax.random.key(seed), (b, t, cfg.input_dim))


def test_shapes(cfg, params):
    dims = chex.Dimensions(B=3, T=7, O=cfg.output_dim)
    out = model.apply(params, _x(cfg), config=cfg, deterministic=True)
    chex.assert_shape(out.mean, dims["BTO"])
    chex.assert_shape(out.sigma, dims["BTO"])
    assert out.aux is None
    assert float(jnp.min(out.sigma)) > cfg.sigma_floor * 0.999


@pytest.mark.slow
def test_aux_head_shape():
    cfg = configs.get_config("tiny", ["data.input_kind=pitchroll3", "data.use_rate=true"]).model
    assert cfg.aux_dim == 15
    p = model.init(jax.random.key(0), cfg)
    out = model.apply(p, _x(cfg, 2, 5), config=cfg, deterministic=True)
    chex.assert_shape(out.aux, (2, 5, 15))


def test_param_count_paper():
    """Pin: one bias per gate (Flax OptimizedLSTMCell convention), dense and heads with bias."""
    cfg = configs.get_config("paper6").model
    d, h, o = 30, 512, 45
    dense = d * 512 + 512
    layer1 = 2 * 4 * (512 * h + h * h + h)  # two directions, input 512
    layer2 = 2 * 4 * (2 * h * h + h * h + h)  # input = concat of both directions (1024)
    heads = 2 * (2 * h * o + o)
    expected = dense + layer1 + layer2 + heads
    assert expected == 10_602_074  # ~10.6 M, as the paper notes say
    shapes = jax.eval_shape(lambda k: model.init(k, cfg), jax.random.key(0))
    assert model.num_params(shapes) == expected
    ref_shapes = jax.eval_shape(lambda k: model.init(k, cfg, impl="reference"), jax.random.key(0))
    assert model.num_params(ref_shapes) == expected


@pytest.mark.slow
def test_fast_matches_flax_reference(cfg, params):
    ref = model.fast_to_reference(params)
    x = _x(cfg)
    a = model.apply(params, x, config=cfg, deterministic=True)
    b = model.apply(ref, x, config=cfg, deterministic=True)
    np.testing.assert_allclose(a.mean, b.mean, atol=1e-5)
    np.testing.assert_allclose(a.sigma, b.sigma, atol=1e-5)


def _np_lstm(x, w_ih, w_hh, b):
    """Per-step float64 reference of one direction; x (T, F), gate order i f g o."""
    sig = lambda z: 1.0 / (1.0 + np.exp(-z))
    hdim = w_hh.shape[0]
    h, c, out = np.zeros(hdim), np.zeros(hdim), []
    for t in range(x.shape[0]):
        z = x[t] @ w_ih + h @ w_hh + b
        i, f, g, o = np.split(z, 4)
        c = sig(f) * c + sig(i) * np.tanh(g)
        h = sig(o) * np.tanh(c)
        out.append(h)
    return np.stack(out)


def test_bilstm_scan_matches_per_step_numpy(params):
    layer = jax.tree.map(lambda a: np.asarray(a, np.float64), params["bilstm_0"])
    hdim = layer["w_hh"].shape[1]
    x = np.asarray(jax.random.normal(jax.random.key(3), (6, 2, layer["w_ih"].shape[0])))  # (T, B, F)
    got = model.bilstm_scan(jnp.asarray(x), *(jnp.asarray(layer[k], jnp.float32) for k in ("w_ih", "w_hh", "b")))
    for bi in range(2):
        fwd = _np_lstm(x[:, bi], layer["w_ih"][:, : 4 * hdim], layer["w_hh"][0], layer["b"][0])
        bwd = _np_lstm(x[::-1, bi], layer["w_ih"][:, 4 * hdim :], layer["w_hh"][1], layer["b"][1])[::-1]
        np.testing.assert_allclose(got[:, bi], np.concatenate([fwd, bwd], -1), atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_masked_padding_equals_unpadded(cfg, params, impl):
    p = params if impl == "fast" else model.fast_to_reference(params)
    x = _x(cfg, 3, 9)
    lengths = [9, 6, 2]
    mask = jnp.asarray(np.arange(9)[None, :] < np.array(lengths)[:, None], jnp.float32)
    padded = model.apply(p, x, config=cfg, deterministic=True, mask=mask)
    for b, n in enumerate(lengths):
        alone = model.apply(p, x[b : b + 1, :n], config=cfg, deterministic=True)
        np.testing.assert_allclose(padded.mean[b, :n], alone.mean[0], atol=1e-5)
        np.testing.assert_allclose(padded.sigma[b, :n], alone.sigma[0], atol=1e-5)


def test_reverse_index_is_involution():
    mask = jnp.asarray([[1, 1, 1, 0], [1, 0, 0, 0], [1, 1, 1, 1]], jnp.float32)
    idx = np.asarray(model.reverse_index(mask))
    np.testing.assert_array_equal(idx[:, 0], [2, 1, 0, 3])
    np.testing.assert_array_equal(idx[:, 1], [0, 1, 2, 3])
    np.testing.assert_array_equal(idx[:, 2], [3, 2, 1, 0])
    np.testing.assert_array_equal(np.take_along_axis(idx, idx, 0), np.broadcast_to(np.arange(4)[:, None], (4, 3)))


def test_dropout(cfg, params):
    x = _x(cfg)
    d1 = model.apply(params, x, config=cfg, deterministic=True, key=jax.random.key(1))
    d2 = model.apply(params, x, config=cfg, deterministic=True, key=jax.random.key(2))
    np.testing.assert_array_equal(d1.mean, d2.mean)
    s1 = model.apply(params, x, config=cfg, deterministic=False, key=jax.random.key(1))
    s1b = model.apply(params, x, config=cfg, deterministic=False, key=jax.random.key(1))
    s2 = model.apply(params, x, config=cfg, deterministic=False, key=jax.random.key(2))
    np.testing.assert_array_equal(s1.mean, s1b.mean)
    assert float(jnp.max(jnp.abs(s1.mean - s2.mean))) > 1e-6
    with pytest.raises(ValueError, match="key"):
        model.apply(params, x, config=cfg, deterministic=False)


def test_bad_input_shape(cfg, params):
    with pytest.raises(ValueError, match="expected x"):
        model.apply(params, jnp.zeros((2, 3, cfg.input_dim + 1)), config=cfg, deterministic=True)


def test_bfloat16_matmuls_close(cfg, params):
    bf = dataclasses.replace(cfg, matmul_dtype="bfloat16")
    x = _x(cfg)
    a = model.apply(params, x, config=cfg, deterministic=True)
    b = jax.jit(lambda p, x: model.apply(p, x, config=bf, deterministic=True))(params, x)
    assert b.mean.dtype == jnp.float32
    np.testing.assert_allclose(a.mean, b.mean, atol=5e-2)


def test_jit_and_grad(cfg, params):
    x = _x(cfg)

    @jax.jit
    def loss(p):
        out = model.apply(p, x, config=cfg, deterministic=False, key=jax.random.key(0))
        return jnp.sum(out.mean**2)

    g = jax.grad(loss)(params)
    assert all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree.leaves(g))


def test_custom_backward_matches_autodiff(params):
    layer = params["bilstm_0"]
    x = jax.random.normal(jax.random.key(1), (7, 3, layer["w_ih"].shape[0]))
    mask = jnp.asarray([[1] * 7, [1] * 5 + [0] * 2, [1] * 3 + [0] * 4], jnp.float32)
    rev = model.reverse_index(mask)
    ct = jax.random.normal(jax.random.key(2), (7, 3, 2 * layer["w_hh"].shape[1]))

    def f(x, p, custom):
        out = model.bilstm_scan(x, p["w_ih"], p["w_hh"], p["b"], rev_idx=rev, custom_grad=custom)
        return jnp.sum(out * ct)

    g_custom = jax.jit(jax.grad(f, argnums=(0, 1)), static_argnums=2)(x, layer, True)
    g_auto = jax.jit(jax.grad(f, argnums=(0, 1)), static_argnums=2)(x, layer, False)
    chex.assert_trees_all_close(g_custom, g_auto, atol=1e-5)


def test_bfloat16_matmul_gradients_close_to_float32():
    """The bf16 matmul's hand-written backward (cotangent cast to bf16 for both dx and dw) stays within
    bf16 rounding of the float32 gradients, and the float32 path is plain autodiff."""
    x = jax.random.normal(jax.random.key(3), (4, 6, 64))
    w = jax.random.normal(jax.random.key(4), (64, 32)) / 8.0
    ct = jax.random.normal(jax.random.key(5), (4, 6, 32))

    def grads(dtype):
        return jax.grad(lambda x, w: jnp.sum(model._matmul(x, w, dtype) * ct), argnums=(0, 1))(x, w)

    dx32, dw32 = grads(jnp.float32)
    dx16, dw16 = grads(jnp.bfloat16)
    np.testing.assert_allclose(dx32, ct @ w.T, rtol=1e-5, atol=1e-5)
    assert dx16.dtype == dw16.dtype == jnp.float32
    for g16, g32 in ((dx16, dx32), (dw16, dw32)):
        rel = float(jnp.linalg.norm(g16 - g32) / jnp.linalg.norm(g32))
        assert 1e-5 < rel < 2e-2  # bf16 rounding: not exact, not far


def test_bfloat16_matmul_backward_runs_bf16_dots():
    """Every dot of the bf16 matmul's forward and backward takes bf16 operands (float32 results): no
    float32 dot is left for XLA to run at float32 speed."""
    x = jnp.zeros((4, 6, 64))
    w = jnp.zeros((64, 32))
    f = jax.value_and_grad(lambda x, w: jnp.sum(model._matmul(x, w, jnp.bfloat16)), argnums=(0, 1))
    text = jax.jit(f).lower(x, w).as_text()
    dots = [line for line in text.splitlines() if "dot_general" in line]
    assert len(dots) == 3, dots  # forward, dx, dw
    for line in dots:
        operands = line.rsplit(":", 1)[1]
        assert operands.count("bf16>") == 2 and operands.strip().endswith("f32>"), line
