"""Where one BiLSTM layer's recurrence spends its time, at paper shapes (T=300, B=16, H=512, both directions).

Times, interleaved over rounds (medians), the parts of `imupose.network.model`'s recurrence and the alternatives that
were measured against them:
  gates_per_slice  the elementwise part of a forward step written as logistic/tanh on the four gate slices
  gates_one_tanh   the same as the model does it: one tanh over the whole (2, B, 4H) gate vector
  fwd_plain        `_recurrence_plain` (inference forward)
  fwd_residuals    `_recurrence_fwd` (training forward, saves h, c and the gate tanh for the backward)
  bwd              `_recurrence_bwd` (backward scan + the one recurrent-weight-gradient matmul)
  dh_dots_inplace  the backward scan's per-step dh matmul alone, contracting W_hh's last axis
  dh_dots_transposed  the same with W_hh^T materialised once (what `_recurrence_bwd` does)
Run: python benchmarks/recurrence_parts.py [rounds]
"""

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from imupose.network import model as M

T, B, H = 300, 16, 512
k = jax.random.split(jax.random.key(0), 3)
xs = jax.random.normal(k[0], (T, 2, B, 4 * H))
w = jax.random.normal(k[1], (2, H, 4 * H)) * 0.03
zero = jnp.zeros((2, B, H))
f32 = jnp.float32


def gate_scan(cell):
    def run(xs):
        def step(carry, g):
            h, c = cell(g, carry[1])
            return (h, c), h

        return jax.lax.scan(step, (zero, zero), xs)[1]

    return jax.jit(run)


def per_slice(g, c):
    i, f, gg, o = jnp.split(g, 4, axis=-1)
    c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(gg)
    return jax.nn.sigmoid(o) * jnp.tanh(c), c


def one_tanh(g, c):
    t = jnp.tanh(g * M._gate_coefs(H)[0])
    ti, tf, gg, to = jnp.split(t, 4, axis=-1)
    c = (0.5 + 0.5 * tf) * c + (0.5 + 0.5 * ti) * gg
    return (0.5 + 0.5 * to) * jnp.tanh(c), c


def dh_dots(subscripts):
    @jax.jit
    def run(dg, w):
        def step(dh, g):
            return jnp.einsum(subscripts, g + dh[..., :1], w), None

        return jax.lax.scan(step, zero, dg, reverse=True)[0]

    return run


fwd_plain = jax.jit(lambda xs, w: M._recurrence_plain(xs, w, f32, 1))
fwd_res = jax.jit(lambda xs, w: M._recurrence_fwd(xs, w, f32, 1))
hs, res = fwd_res(xs, w)
bwd = jax.jit(lambda res, dhs: M._recurrence_bwd(f32, 1, res, dhs))
dhs = jax.random.normal(k[2], hs.shape)
w_t = jnp.swapaxes(w, 1, 2)
a, b = gate_scan(per_slice), gate_scan(one_tanh)
np.testing.assert_allclose(np.asarray(a(xs)), np.asarray(b(xs)), atol=1e-5)
dots_in, dots_t = dh_dots("dbg,dhg->dbh"), dh_dots("dbg,dgh->dbh")
cases = {
    "gates_per_slice": lambda: a(xs),
    "gates_one_tanh": lambda: b(xs),
    "fwd_plain": lambda: fwd_plain(xs, w),
    "fwd_residuals": lambda: fwd_res(xs, w),
    "bwd": lambda: bwd(res, dhs),
    "dh_dots_inplace": lambda: dots_in(xs, w),
    "dh_dots_transposed": lambda: dots_t(xs, w_t),
}
times = {name: [] for name in cases}
for f in cases.values():
    jax.block_until_ready(f())
for _ in range(int(sys.argv[1]) if len(sys.argv) > 1 else 5):
    for name, f in cases.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        times[name].append(time.perf_counter() - t0)
for name, ts in times.items():
    print(f"{name:20s} median {np.median(ts) * 1e3:6.1f} ms  min {min(ts) * 1e3:6.1f} ms", flush=True)
