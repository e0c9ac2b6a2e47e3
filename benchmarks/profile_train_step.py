"""Where the paper-shape train step spends its time, from a JAX profiler trace (XLA CPU thunk events).

Runs two jitted `step.train_step` calls (B=16, T=300, hidden 512, paper6) under `jax.profiler.trace` with
XLA's per-thunk trace events on, and prints per step: the time in matmul thunks (YNNPACK fusions and dots),
in the per-frame elementwise fusions of the recurrences, and in everything else, then the largest thunks.
Plain `dot` thunks (Eigen) run asynchronously on the intra-op pool, so their events show only their launch;
their time appears as overlap with the thunks that follow. The compiled HLO is written next to the trace,
so the thunk names can be looked up.
Run: python benchmarks/profile_train_step.py [float32|bfloat16] [--out DIR]   (default DIR runs/profile)
"""

import argparse
import collections
import gzip
import json
import os
import pathlib
import shutil
import time

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()

import jax  # (imported after setting XLA_FLAGS)

from imupose.apps import bench
from imupose.core import configs
from imupose.training import step as step_lib

STEPS = 2
WRAPPERS = ("ThunkExecutor", "$", "SlinkyThreadPool")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dtype", nargs="?", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--out", default="runs/profile")
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args()
    out = pathlib.Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    cfg = configs.get_config(bench.PAPER["config"], [*bench.PAPER["overrides"], f"model.matmul_dtype={args.dtype}"])
    batch = bench._batch(cfg, 16, 300)
    box = {"state": bench._state(cfg)}
    step = jax.jit(step_lib.train_step, donate_argnums=0)
    key = jax.random.key(1)

    def run():
        box["state"], metrics = step(box["state"], batch, key)
        jax.block_until_ready(metrics)

    run()
    run()
    out.mkdir(parents=True)
    (out / "train_step.hlo").write_text(step.lower(box["state"], batch, key).compile().as_text())
    with jax.profiler.trace(str(out / "trace"), create_perfetto_trace=True):
        t0 = time.perf_counter()
        for _ in range(STEPS):
            run()
        wall = (time.perf_counter() - t0) / STEPS
    with gzip.open(next(out.glob("trace/**/perfetto_trace.json.gz"))) as f:
        trace = json.load(f)
    events = [e for e in (trace["traceEvents"] if isinstance(trace, dict) else trace) if e.get("ph") == "X"]
    total = collections.defaultdict(lambda: [0.0, 0])
    for e in events:
        if not e["name"].startswith(WRAPPERS):
            total[e["name"]][0] += e["dur"] / 1e3 / STEPS  # ms per step
            total[e["name"]][1] += 1

    def is_dot(name):
        return name.startswith(("ynn_fusion", "dot"))

    def per_frame(calls):  # runs inside a 300-frame loop
        return calls >= 300 * STEPS

    dots = sum(ms for name, (ms, _) in total.items() if is_dot(name))
    loop = sum(ms for name, (ms, n) in total.items() if per_frame(n) and not is_dot(name))
    rest = sum(ms for name, (ms, n) in total.items() if not per_frame(n) and not is_dot(name))
    spans = sorted((e["ts"], e["ts"] + e["dur"]) for e in events if not e["name"].startswith(WRAPPERS))
    busy, (lo, hi) = 0.0, spans[0]
    for a, b in spans[1:]:  # union of the thunk intervals (the time some thunk was running)
        if a > hi:
            busy, lo = busy + hi - lo, a
        hi = max(hi, b)
    busy += hi - lo
    print(f"train step ({args.dtype}), GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '(unset)')}, per step: "
          f"{wall * 1e3:.0f} ms wall, {busy / 1e3 / STEPS:.0f} ms with a thunk running")
    print(f"  matmul thunks {dots:.0f} ms, per-frame elementwise {loop:.0f} ms, other thunks {rest:.0f} ms")
    print(f"largest thunks (ms per step, calls per step), HLO in {out / 'train_step.hlo'}:")
    for name, (ms, n) in sorted(total.items(), key=lambda kv: -kv[1][0])[: args.top]:
        print(f"  {ms:8.1f}  x{n // STEPS:4d}  {name}")


if __name__ == "__main__":
    main()
