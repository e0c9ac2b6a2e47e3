"""Forward recurrence at paper shapes (T=300, B=16, H=512): both directions in one batched scan (the model's
`_recurrence_plain`) vs two independent scans, one per direction. Run: python benchmarks/scan_split.py"""

import time

import jax
import jax.numpy as jnp
import numpy as np

from imupose.network import model as M

T, B, H = 300, 16, 512
k = jax.random.split(jax.random.key(0), 3)
xs = jax.random.normal(k[0], (T, 2, B, 4 * H)) * 0.1
w = jax.random.normal(k[1], (2, H, 4 * H)) * 0.03

@jax.jit
def fused(xs, w):
    return M._recurrence_plain(xs, w, jnp.float32, 1)

def one_dir(x, w1):
    z = jnp.zeros((B, H))
    def step(c, gx):
        h, cc = c
        g = gx + h @ w1
        i, f, gg, o = jnp.split(g, 4, -1)
        cc = jax.nn.sigmoid(f) * cc + jax.nn.sigmoid(i) * jnp.tanh(gg)
        h = jax.nn.sigmoid(o) * jnp.tanh(cc)
        return (h, cc), h
    return jax.lax.scan(step, (z, z), x)[1]

@jax.jit
def split(xs, w):
    return jnp.stack([one_dir(xs[:, 0], w[0]), one_dir(xs[:, 1], w[1])], axis=1)

np.testing.assert_allclose(np.asarray(fused(xs, w)), np.asarray(split(xs, w)), atol=1e-4)
for name, f in (("fused", fused), ("split", split)) * 2:
    f(xs, w).block_until_ready()
    ts = []
    for _ in range(5):
        t0 = time.perf_counter(); f(xs, w).block_until_ready(); ts.append(time.perf_counter() - t0)
    print(name, f"median {np.median(ts)*1e3:.1f} ms  min {min(ts)*1e3:.1f} ms", flush=True)
