"""Paper-shape bf16 train step with the model's bf16 matmul backward (`model._matmul_low`) against JAX's
autodiff of the plain cast matmul, each variant in its own fresh process (two different large programs in one
process slow each other down on this CPU backend, see benchmarks/README.md), alternating for a few rounds.
Run: python benchmarks/bf16_backward.py [rounds]
"""

import subprocess
import sys

import numpy as np

CHILD = """
import sys, time, jax, jax.numpy as jnp, numpy as np
from imupose.apps import bench
from imupose.core import configs
from imupose.network import model
from imupose.training import train
if sys.argv[1] == "autodiff":
    model._matmul = lambda x, w, dt: jnp.einsum(
        "...f,fg->...g", x.astype(dt), w.astype(dt), preferred_element_type=jnp.float32)
cfg = configs.get_config(bench.PAPER["config"], [*bench.PAPER["overrides"], "model.matmul_dtype=bfloat16"])
print(bench.time_train_step(cfg, bench._batch(cfg, 16, 300), repeats=4, warmup=2))
"""


def main() -> None:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    times = {"custom": [], "autodiff": []}
    for _ in range(rounds):
        for variant, ts in times.items():
            out = subprocess.run([sys.executable, "-c", CHILD, variant], capture_output=True, text=True, check=True)
            ts.append(float(out.stdout.split()[-1]))
            print(f"{variant:9s} {ts[-1]:.3f} s", flush=True)
    for variant, ts in times.items():
        print(f"{variant:9s} median {np.median(ts):.3f} s over {len(ts)} processes")


if __name__ == "__main__":
    main()
