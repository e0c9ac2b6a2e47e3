"""Paper-shape bf16 train step, variants of the model's bf16 code paths, each in its own fresh process
(two different large programs in one process slow each other down on this CPU backend, see
benchmarks/README.md), alternating A, B, A, B, ... for a few rounds; medians and the ratio to the first.
The load average is printed with every measurement (the machine may be shared).

Each child times 3 steps after 2 warm-up steps and reports the median wall seconds and the median CPU
seconds (all threads, `time.process_time`) per step; on a loaded machine CPU seconds are the steadier of the
two (they exclude the time the process waits for a core).

Variants (the model as committed is `current`; the others patch it in the child process only):
  current        the model as it is: bf16 cotangent for both gradient matmuls of the projections, bf16
                 per-step dh matmul contracting W_hh's last axis in place
  dw_f32         the projections' weight gradient dw as a float32 dot (the code before issue 17)
  dh_transposed  the bf16 dh matmul on a materialised W_hh^T, as the float32 path (before issue 17)
  b32, b64       the current model at batch 32 / 64 (compare seconds per sequence: the larger effective batch)
  float32        the current model with float32 matmuls
Run: python benchmarks/bf16_step_variants.py [rounds] [variant ...]   (default: 2 rounds, current dw_f32 dh_transposed)
"""

import pathlib
import subprocess
import sys

import numpy as np

PRELUDE = {
    "current": "",
    "dw_f32": """
def _bwd(dtype, res, g):
    x, w = res
    dx = jnp.einsum("...g,fg->...f", g.astype(dtype), w.astype(dtype), preferred_element_type=jnp.float32)
    dw = jnp.einsum("...f,...g->fg", x.astype(dtype).astype(jnp.float32), g, preferred_element_type=jnp.float32)
    return dx.astype(x.dtype), dw.astype(w.dtype)
model._matmul_low.defvjp(model._matmul_low_fwd, _bwd)
""",
    "dh_transposed": """
import inspect
src = inspect.getsource(model._recurrence_bwd)
new = src.replace('w_dh, dh_eq = w_hh.astype(dtype), "dbg,dhg->dbh"',
                  'w_dh, dh_eq = jax.lax.optimization_barrier(jnp.swapaxes(w_hh.astype(dtype), 1, 2)), "dbg,dgh->dbh"')
assert new != src
ns = dict(vars(model))
exec(new, ns)
model._recurrence.defvjp(model._recurrence_fwd, ns["_recurrence_bwd"])
""",
    "b32": "BATCH = 32",
    "b64": "BATCH = 64",
    "float32": "DTYPE = 'float32'",
}

CHILD = """
import sys, time, jax, jax.numpy as jnp, numpy as np
from imupose.apps import bench
from imupose.core import configs
from imupose.network import model
from imupose.training import step as step_lib
BATCH, DTYPE = 16, "bfloat16"
{prelude}
cfg = configs.get_config(bench.PAPER["config"], [*bench.PAPER["overrides"], f"model.matmul_dtype={DTYPE}"])
batch = bench._batch(cfg, BATCH, 300)
box = {"state": bench._state(cfg)}
step = jax.jit(step_lib.train_step, donate_argnums=0)
key = jax.random.key(1)
wall, cpu = [], []
for i in range(5):
    t0, c0 = time.perf_counter(), time.process_time()
    box["state"], metrics = step(box["state"], batch, key)
    jax.block_until_ready(metrics)
    if i >= 2:
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
print(np.median(wall), np.median(cpu))
"""


def main() -> None:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    names = sys.argv[2:] or ["current", "dw_f32", "dh_transposed"]
    wall = {n: [] for n in names}
    cpu = {n: [] for n in names}
    for _ in range(rounds):
        for n in names:
            load = pathlib.Path("/proc/loadavg").read_text().split()[0]
            child = CHILD.replace("{prelude}", PRELUDE[n])
            out = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, check=True)
            w, c = (float(v) for v in out.stdout.split()[-2:])
            wall[n].append(w)
            cpu[n].append(c)
            print(f"{n:14s} {w:.3f} s wall, {c:.3f} CPU s per step  (load average {load} at start)", flush=True)
    w0, c0 = np.median(wall[names[0]]), np.median(cpu[names[0]])
    for n in names:
        w, c = np.median(wall[n]), np.median(cpu[n])
        print(f"{n:14s} median {w:.3f} s wall ({w / w0:.2f}x {names[0]}), {c:.3f} CPU s ({c / c0:.2f}x), "
              f"{len(wall[n])} processes")


if __name__ == "__main__":
    main()
