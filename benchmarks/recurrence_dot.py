"""Where one bf16 BiLSTM layer's forward recurrence goes: the per-step matmul against the whole step.

A 300-step `lax.scan` (both directions, H=512, batch B; B=16 is the train/bench batch, B=320 = 16 windows x
M=20 MC samples, what online evaluation and streaming run), each variant jitted, interleaved over 5 rounds
(medians):
  cur      the model's layout: (2, B, H) x (2, H, 4H) bf16 dot, float32 accumulation, then the LSTM cell
  T        the same with W_hh^T (2, 4H, H) as the first operand and the (2, 4H, B) product transposed back
  split    one dot per direction instead of one batched dot
  f32      the float32 dot
  dotonly  the bf16 dot with a trivial cell (one tanh on a quarter of the gates): the matmul's share
Run: python benchmarks/recurrence_dot.py B [variants ...]; XLA_FLAGS picks other dot back-ends, e.g.
"--xla_cpu_experimental_xnn_fusion_type=dot --xla_cpu_experimental_ynn_fusion_type=" (XNNPACK instead of YNNPACK).
"""

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

T, H = 300, 512
B = int(sys.argv[1]) if len(sys.argv) > 1 else 16
bf = jnp.bfloat16
k = jax.random.split(jax.random.key(0), 2)
xs = jax.random.normal(k[0], (T, 2, B, 4 * H))
w = jax.random.normal(k[1], (2, H, 4 * H)) * 0.03


def cell(gates, c):
    i, f, g, o = jnp.split(gates, 4, axis=-1)
    c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
    return jax.nn.sigmoid(o) * jnp.tanh(c), c


def make(kind):
    def run(xs, w):
        wt = jnp.swapaxes(w, 1, 2).astype(bf) if kind == "T" else w.astype(bf)

        def step(carry, gx):
            h, c = carry
            hb = h.astype(bf)
            if kind in ("cur", "dotonly"):
                g = jnp.einsum("dbh,dhg->dbg", hb, wt, preferred_element_type=jnp.float32)
                if kind == "dotonly":
                    return (jnp.tanh(g[..., :H]), c), g[..., :H]
            elif kind == "T":
                g = jnp.swapaxes(jnp.einsum("dgh,dbh->dgb", wt, hb, preferred_element_type=jnp.float32), 1, 2)
            elif kind == "split":
                g = jnp.stack([hb[0] @ wt[0], hb[1] @ wt[1]]).astype(jnp.float32)
            else:  # f32
                g = jnp.einsum("dbh,dhg->dbg", h, w)
            h, c = cell(gx + g, c)
            return (h, c), h

        z = jnp.zeros((2, B, H))
        return jax.lax.scan(step, (z, z), xs)[1]

    return jax.jit(run)


kinds = sys.argv[2:] or ["cur", "T", "split", "f32", "dotonly"]
fns = {n: make(n) for n in kinds}
for f in fns.values():
    f(xs, w).block_until_ready()
res = {n: [] for n in kinds}
for _ in range(5):
    for n, f in fns.items():
        t = time.perf_counter()
        f(xs, w).block_until_ready()
        res[n].append(time.perf_counter() - t)
for n in kinds:
    med = float(np.median(res[n]))
    print(f"B={B} {n:8s} median {med * 1e3:7.1f} ms  per step {med / T * 1e6:6.1f} us")
