"""BiRAE: dense layer, stacked bidirectional LSTMs and Gaussian (mean, sigma) heads behind one pure apply."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from imupose.core.configs import ModelConfig

# Architecture as implemented (the reading of Butt et al. 2021, fig. 2, that we use):
#   x (B,T,D) -> Dense(cfg.dense) -> ReLU -> Dropout(cfg.dropout)
#             -> cfg.num_layers x BiLSTM(cfg.hidden per direction; [h_fwd, h_bwd] concatenated per frame)
#             -> mean head  Dense(cfg.output_dim)             (exp maps, radians)
#             -> sigma head Dense(cfg.output_dim) -> softplus(raw) + cfg.sigma_floor
#             -> aux head   Dense(cfg.aux_dim) when cfg.aux_dim > 0 (angular-rate reconstruction)
# Dropout sits only after the dense layer, as in the paper's figure; MC dropout at inference reuses it.
# The paper's "output layer of size 150", its "(5x5)" input label and the "Softmax" box on the sigma head
# are not implemented (the sigma head must be positive per component, which a softmax is not).
#
# LSTM (both implementations): gate order (i, f, g, o), sigmoid gates, tanh cell/output activation,
#   c' = f*c + i*g, h' = o*tanh(c'); one bias per gate (no separate input and recurrent biases: Flax's
#   OptimizedLSTMCell convention; PyTorch's b_ih + b_hh collapse into it). Zero initial state per sequence.
# Initialisation (fast model): W_ih lecun_normal, W_hh orthogonal per gate block (as Flax), bias zero except
#   the forget gate, which starts at 1.0 (Jozefowicz et al. 2015) so that early gradients flow through time.

MATMUL_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
IMPLEMENTATIONS = ("fast", "reference")


class ModelOutput(NamedTuple):
    """Per-frame Gaussian prediction.

    mean: (B, T, O) float32, predicted targets (exp maps for the paper config).
    sigma: (B, T, O) float32, per-component standard deviation, > cfg.sigma_floor.
    aux: (B, T, A) float32 auxiliary reconstruction, or None when cfg.aux_dim == 0.
    """

    mean: jax.Array
    sigma: jax.Array
    aux: jax.Array | None


def _matmul(x: jax.Array, w: jax.Array, dtype) -> jax.Array:
    """x (..., F) @ w (F, G) -> (..., G) float32, inputs cast to `dtype` (float32 accumulation)."""
    if dtype == jnp.float32:
        return jnp.einsum("...f,fg->...g", x, w, preferred_element_type=jnp.float32)
    return _matmul_low(x, w, dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _matmul_low(x, w, dtype):
    return jnp.einsum("...f,fg->...g", x.astype(dtype), w.astype(dtype), preferred_element_type=jnp.float32)


def _matmul_low_fwd(x, w, dtype):
    return _matmul_low(x, w, dtype), (x, w)


def _matmul_low_bwd(dtype, res, g):
    """Both gradient matmuls with the cotangent cast to `dtype` (float32 accumulation). Autodiff would
    multiply the float32 cotangent by the weight (dx) and by the input (dw), which XLA's CPU backend runs
    as float32 dots; with bf16 operands both are bf16 dots (YNNPACK, AMX/avx512_bf16 where present). The
    (F x N) x (N x G) dw products of the paper step ran 2.7x faster in bf16 than in float32 on an AMX Xeon
    (benchmarks/README.md, "bf16 weight gradients")."""
    x, w = res
    g_low = g.astype(dtype)
    dx = jnp.einsum("...g,fg->...f", g_low, w.astype(dtype), preferred_element_type=jnp.float32)
    dw = jnp.einsum("...f,...g->fg", x.astype(dtype), g_low, preferred_element_type=jnp.float32)
    return dx.astype(x.dtype), dw.astype(w.dtype)


_matmul_low.defvjp(_matmul_low_fwd, _matmul_low_bwd)


class _Linear(nn.Module):
    """nn.Dense-compatible affine layer ('kernel', 'bias') whose matmul honours cfg.matmul_dtype."""

    features: int
    matmul_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        y = _matmul(x, kernel, self.matmul_dtype)
        return y + jnp.reshape(bias, (1,) * (y.ndim - 1) + (-1,))


def _w_hh_init(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
    """(2, H, 4H): an orthogonal (H, H) block per direction and gate, as Flax initialises each gate kernel."""
    ndir, h, four_h = shape
    keys = jax.random.split(key, ndir * (four_h // h))
    blocks = jax.vmap(lambda k: nn.initializers.orthogonal()(k, (h, h), dtype))(keys)  # (2*4, H, H)
    return blocks.reshape(ndir, four_h // h, h, h).transpose(0, 2, 1, 3).reshape(ndir, h, four_h)


def _bias_init(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
    """(2, 4H) zeros with forget-gate bias 1 (gate order i, f, g, o)."""
    del key
    _, four_h = shape
    h = four_h // 4
    return jnp.zeros(shape, dtype).at[:, h : 2 * h].set(1.0)


def reverse_index(mask: jax.Array) -> jax.Array:
    """Per-row time index that reverses each sequence within its valid length.

    Args:
      mask: (B, T) 1 for valid frames; valid frames must form a prefix (padding at the end).

    Returns:
      (T, B) int32 `idx` with idx[t, b] = L_b - 1 - t for t < L_b and t otherwise; it is its own inverse.
    """
    lengths = jnp.sum(mask > 0, axis=1, dtype=jnp.int32)  # (B,)
    t = jnp.arange(mask.shape[1], dtype=jnp.int32)[:, None]  # (T, 1)
    rev = lengths[None, :] - 1 - t
    return jnp.where(t < lengths[None, :], rev, jnp.broadcast_to(t, rev.shape))


def _time_reverse(x_tb: jax.Array, rev_idx: jax.Array | None) -> jax.Array:
    """Reverses (T, B, ...) along time, within each row's valid length when `rev_idx` is given."""
    if rev_idx is None:
        return jnp.flip(x_tb, axis=0)
    idx = rev_idx.reshape(rev_idx.shape + (1,) * (x_tb.ndim - 2))
    return jnp.take_along_axis(x_tb, idx, axis=0)


def _gate_coefs(hidden: int) -> tuple[np.ndarray, np.ndarray]:
    """(1, 1, 4H) pre-activation scale and (1, 1, 4H) derivative factor for one tanh over all four gates.

    sigmoid(x) = (1 + tanh(x / 2)) / 2, so t = tanh(scale * gates) gives every activation in one
    elementwise op over the contiguous (..., 4H) vector (gate order i, f, g, o; scale 1/2 for the sigmoid
    gates, 1 for g); d activation / d gate = dfac * (1 - t^2), dfac 1/4 for sigmoid gates, 1 for g. On
    XLA's CPU backend the elementwise part of a step is ~6x faster this way than as logistic/tanh ops on
    the four slices (benchmarks/README.md, "One tanh for all gates").
    """
    gate = np.repeat(np.array([0.5, 0.5, 1.0, 0.5], np.float32), hidden).reshape(1, 1, 4 * hidden)
    return gate, gate * gate


def _cell(gx, h, c, w_hh, dtype):
    """One LSTM step for both directions: gx (2, B, 4H) input pre-activations, h/c (2, B, H).

    Returns (h, c, t) with t = tanh(scale * gates) (2, B, 4H), from which the backward pass recovers the
    activations (i = (1 + t_i) / 2, ..., g = t_g)."""
    scale, _ = _gate_coefs(h.shape[-1])
    gates = gx + jnp.einsum("dbh,dhg->dbg", h.astype(dtype), w_hh, preferred_element_type=jnp.float32)
    t = jnp.tanh(gates * scale)
    ti, tf, g, to = jnp.split(t, 4, axis=-1)
    c = (0.5 + 0.5 * tf) * c + (0.5 + 0.5 * ti) * g
    h = (0.5 + 0.5 * to) * jnp.tanh(c)
    return h, c, t


def _recurrence_plain(xs, w_hh, dtype, unroll):
    """hs (T, 2, B, H) from xs (T, 2, B, 4H); differentiated by JAX's scan autodiff."""
    w = w_hh.astype(dtype)  # cast once, outside the loop
    zeros = jnp.zeros(xs.shape[1:3] + (w_hh.shape[1],), jnp.float32)

    def step(carry, gx):
        h, c, _ = _cell(gx, *carry, w, dtype)
        return (h, c), h

    return jax.lax.scan(step, (zeros, zeros), xs, unroll=unroll)[1]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _recurrence(xs, w_hh, dtype, unroll):
    """As `_recurrence_plain`, with a cuDNN-style backward pass (see `_recurrence_bwd`)."""
    return _recurrence_plain(xs, w_hh, dtype, unroll)


def _recurrence_fwd(xs, w_hh, dtype, unroll):
    w = w_hh.astype(dtype)
    zeros = jnp.zeros(xs.shape[1:3] + (w_hh.shape[1],), jnp.float32)

    def step(carry, gx):
        h, c, t = _cell(gx, *carry, w, dtype)
        return (h, c), (h, c, t)

    _, (hs, cs, ts) = jax.lax.scan(step, (zeros, zeros), xs, unroll=unroll)
    return hs, (w_hh, hs, cs, ts)


def _recurrence_bwd(dtype, unroll, res, dhs):
    """Backward scan computes only the gate gradients and dh (the sequential part); the recurrent-weight
    gradient is then one (2H x T*B) x (T*B x 4H) matmul over all frames instead of T small ones
    accumulated in the scan carry (autodiff's default), as cuDNN does."""
    w_hh, hs, cs, ts = res
    if dtype == jnp.float32:
        # W_hh^T (2, 4H, H) materialised once: the per-step float32 dh matmul then reads its contracted
        # axis contiguously (~1.7x faster per step on XLA's CPU backend, AMD EPYC, than contracting W_hh's
        # last axis in place; the barrier stops XLA from folding the transpose back into the dot).
        w_dh, dh_eq = jax.lax.optimization_barrier(jnp.swapaxes(w_hh, 1, 2)), "dbg,dgh->dbh"
    else:
        # bf16: contracting W_hh's last axis in place is the faster layout (~2-3x per step on an AMX Xeon,
        # benchmarks/README.md, "bf16 dh layout").
        w_dh, dh_eq = w_hh.astype(dtype), "dbg,dhg->dbh"
    _, dfac = _gate_coefs(hs.shape[-1])
    zeros = jnp.zeros_like(hs[0])
    h_prev = jnp.concatenate([zeros[None], hs[:-1]], axis=0)
    c_prev = jnp.concatenate([zeros[None], cs[:-1]], axis=0)

    def step(carry, inp):
        dh_next, dc_next = carry
        dh_t, c, cp, t = inp
        ti, tf, g, to = jnp.split(t, 4, axis=-1)
        i, f, o = 0.5 + 0.5 * ti, 0.5 + 0.5 * tf, 0.5 + 0.5 * to
        tc = jnp.tanh(c)
        dh = dh_t + dh_next
        dc = dc_next + dh * o * (1.0 - tc * tc)
        dact = jnp.concatenate([dc * g, dc * cp, dc * i, dh * tc], axis=-1)  # d loss / d (i, f, g, o)
        dgates = dact * dfac * (1.0 - t * t)
        dh_prev = jnp.einsum(dh_eq, dgates.astype(dtype), w_dh, preferred_element_type=jnp.float32)
        return (dh_prev, dc * f), dgates

    _, dxs = jax.lax.scan(step, (zeros, zeros), (dhs, cs, c_prev, ts), reverse=True, unroll=unroll)
    dw = jnp.einsum("tdbh,tdbg->dhg", h_prev.astype(dtype), dxs.astype(dtype), preferred_element_type=jnp.float32)
    return dxs, dw.astype(w_hh.dtype)


_recurrence.defvjp(_recurrence_fwd, _recurrence_bwd)


def bilstm_scan(
    x_tb: jax.Array,
    w_ih: jax.Array,
    w_hh: jax.Array,
    b: jax.Array,
    *,
    rev_idx: jax.Array | None = None,
    matmul_dtype=jnp.float32,
    unroll: int = 1,
    custom_grad: bool = True,
) -> jax.Array:
    """One bidirectional LSTM layer, time-major, both directions in a single `lax.scan`.

    The input projection of both directions is one (T*B, F) x (F, 8H) matmul before the scan; each scan step
    only does the recurrent batched matmul h (2, B, H) x W_hh (2, H, 4H). The backward direction reads the
    time-reversed projections (reversed within each row's valid length when `rev_idx` is given, so it starts
    at the row's last valid frame) and its outputs are reversed back. Outputs at padded frames are
    meaningless (they never influence valid frames) and must be masked by the caller's loss.

    Args:
      x_tb: (T, B, F) float32 layer input.
      w_ih: (F, 8H) input kernel, columns [forward i f g o | backward i f g o].
      w_hh: (2, H, 4H) recurrent kernels (forward, backward).
      b: (2, 4H) gate biases.
      rev_idx: (T, B) int32 from `reverse_index`, or None when no frame is padded.
      matmul_dtype: jnp.float32 or jnp.bfloat16 (bf16 inputs, float32 accumulation).
      unroll: scan unroll factor.
      custom_grad: use the hand-written backward pass (weight gradients as one matmul after the backward
        scan); False = JAX's scan autodiff (same values up to float rounding).

    Returns:
      (T, B, 2H) float32 [h_forward, h_backward] per frame.
    """
    t_len, batch, _ = x_tb.shape
    hidden = w_hh.shape[1]
    proj = _matmul(x_tb, w_ih, matmul_dtype)  # (T, B, 8H)
    proj = proj.reshape(t_len, batch, 2, 4 * hidden)
    proj = proj + jnp.reshape(b, (1, 1, 2, 4 * hidden))
    fwd = proj[:, :, 0]
    bwd = _time_reverse(proj[:, :, 1], rev_idx)
    xs = jnp.stack([fwd, bwd], axis=1)  # (T, 2, B, 4H)
    recurrence = _recurrence if custom_grad else _recurrence_plain
    hs = recurrence(xs, w_hh, matmul_dtype, unroll)  # (T, 2, B, H)
    return jnp.concatenate([hs[:, 0], _time_reverse(hs[:, 1], rev_idx)], axis=-1)


class _FastBiLSTM(nn.Module):
    """Parameter holder for `bilstm_scan` (params: w_ih (F, 8H), w_hh (2, H, 4H), b (2, 4H))."""

    hidden: int
    matmul_dtype: Any = jnp.float32
    unroll: int = 1

    @nn.compact
    def __call__(self, x_tb: jax.Array, rev_idx: jax.Array | None) -> jax.Array:
        h = self.hidden
        w_ih = self.param("w_ih", nn.initializers.lecun_normal(), (x_tb.shape[-1], 8 * h))
        w_hh = self.param("w_hh", _w_hh_init, (2, h, 4 * h))
        b = self.param("b", _bias_init, (2, 4 * h))
        return bilstm_scan(
            x_tb, w_ih, w_hh, b, rev_idx=rev_idx, matmul_dtype=self.matmul_dtype, unroll=self.unroll
        )


class _ReferenceBiLSTM(nn.Module):
    """The plain Flax BiLSTM (two distinct cells), kept for equivalence tests and benchmarks."""

    hidden: int

    @nn.compact
    def __call__(self, x: jax.Array, seq_lengths: jax.Array | None) -> jax.Array:
        return nn.Bidirectional(
            nn.RNN(nn.OptimizedLSTMCell(self.hidden, name="forward")),
            nn.RNN(nn.OptimizedLSTMCell(self.hidden, name="backward")),
        )(x, seq_lengths=seq_lengths)


class BiRAE(nn.Module):
    """The BiRAE network; `impl` picks the project's scanned BiLSTM or the plain Flax one (same maths)."""

    config: ModelConfig
    impl: str = "fast"
    unroll: int = 1

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None, *, deterministic: bool) -> ModelOutput:
        cfg = self.config
        dt = MATMUL_DTYPES[cfg.matmul_dtype]
        h = nn.relu(_Linear(cfg.dense, dt, name="dense")(x))
        h = nn.Dropout(cfg.dropout)(h, deterministic=deterministic)
        if self.impl == "fast":
            rev_idx = None if mask is None else reverse_index(mask)
            h = jnp.swapaxes(h, 0, 1)  # time-major between layers: no transposes inside the stack
            for i in range(cfg.num_layers):
                h = _FastBiLSTM(cfg.hidden, dt, self.unroll, name=f"bilstm_{i}")(h, rev_idx)
            h = jnp.swapaxes(h, 0, 1)
        else:
            seq_lengths = None if mask is None else jnp.sum(mask > 0, axis=1, dtype=jnp.int32)
            for i in range(cfg.num_layers):
                h = _ReferenceBiLSTM(cfg.hidden, name=f"bilstm_{i}")(h, seq_lengths)
        mean = _Linear(cfg.output_dim, dt, name="mean")(h)
        sigma = jax.nn.softplus(_Linear(cfg.output_dim, dt, name="sigma")(h)) + cfg.sigma_floor
        aux = _Linear(cfg.aux_dim, dt, name="aux")(h) if cfg.aux_dim > 0 else None
        return ModelOutput(mean, sigma, aux)


def _check_config(config: ModelConfig, impl: str) -> None:
    if config.matmul_dtype not in MATMUL_DTYPES:
        raise ValueError(f"model.matmul_dtype must be one of {sorted(MATMUL_DTYPES)}, got {config.matmul_dtype!r}")
    if impl not in IMPLEMENTATIONS:
        raise ValueError(f"impl must be one of {IMPLEMENTATIONS}, got {impl!r}")


def init(key: jax.Array, cfg: ModelConfig, *, impl: str = "fast") -> dict:
    """Initial parameters for `cfg`.

    Args:
      key: PRNG key.
      cfg: model hyperparameters.
      impl: "fast" (the project's scanned BiLSTM) or "reference" (nn.Bidirectional(nn.RNN(OptimizedLSTMCell))).

    Returns:
      The parameter pytree (the Flax 'params' collection, a plain dict).
    """
    _check_config(cfg, impl)
    x = jnp.zeros((1, 2, cfg.input_dim), jnp.float32)
    variables = BiRAE(cfg, impl).init({"params": key}, x, None, deterministic=True)
    return jax.tree.map(lambda a: a, dict(variables["params"]))


def detect_impl(params) -> str:
    """"fast" or "reference", from the parameter layout."""
    layer = params.get("bilstm_0", {}) if hasattr(params, "get") else {}
    return "fast" if "w_ih" in layer else "reference"


def apply(
    params,
    x: jax.Array,
    *,
    config: ModelConfig,
    deterministic: bool,
    key: jax.Array | None = None,
    mask: jax.Array | None = None,
    unroll: int = 1,
) -> ModelOutput:
    """Runs BiRAE on a batch of sequences.

    Args:
      params: from `init` (either implementation; detected from the layout).
      x: (B, T, D) float32 inputs, D = config.input_dim.
      config: the model config the params were made for (static).
      deterministic: True disables dropout; False applies it (training, MC dropout) and needs `key`.
      key: dropout PRNG key.
      mask: (B, T) 1 for valid frames, 0 for padding at the end of each row (valid frames form a prefix).
        With a mask the backward direction starts at each row's last valid frame, so valid outputs equal
        those of the unpadded sequences. None = every frame valid.
      unroll: scan unroll factor of the fast BiLSTM.

    Returns:
      ModelOutput(mean (B, T, O), sigma (B, T, O), aux (B, T, A) or None).

    Raises:
      ValueError: wrong input shape, or deterministic=False without a key.
    """
    impl = detect_impl(params)
    _check_config(config, impl)
    if x.ndim != 3 or x.shape[-1] != config.input_dim:
        raise ValueError(f"expected x of shape (batch, time, {config.input_dim}), got {x.shape}")
    if mask is not None and mask.shape != x.shape[:2]:
        raise ValueError(f"expected mask of shape {x.shape[:2]}, got {mask.shape}")
    rngs = {}
    if not deterministic:
        if key is None:
            raise ValueError("model.apply(deterministic=False) needs a dropout `key`")
        rngs["dropout"] = key
    return BiRAE(config, impl, unroll).apply(
        {"params": params}, x, mask, deterministic=deterministic, rngs=rngs
    )


def num_params(params) -> int:
    """Total number of scalar parameters."""
    return int(sum(np.prod(np.shape(a)) for a in jax.tree.leaves(params)))


def fast_to_reference(params) -> dict:
    """Converts fast-layout parameters to the reference (nn.Bidirectional(nn.RNN(OptimizedLSTMCell))) layout."""
    out = {k: v for k, v in params.items() if not k.startswith("bilstm_")}
    for name, layer in params.items():
        if not name.startswith("bilstm_"):
            continue
        hidden = layer["w_hh"].shape[1]
        w_ih = layer["w_ih"].reshape(layer["w_ih"].shape[0], 2, 4, hidden)
        w_hh = layer["w_hh"].reshape(2, hidden, 4, hidden)
        b = layer["b"].reshape(2, 4, hidden)
        dirs = {}
        for d, dname in enumerate(("forward", "backward")):
            cell = {}
            for g, gname in enumerate("ifgo"):
                cell[f"i{gname}"] = {"kernel": w_ih[:, d, g]}
                cell[f"h{gname}"] = {"kernel": w_hh[d, :, g], "bias": b[d, g]}
            dirs[dname] = cell
        out[name] = dirs
    return out
