"""`imupose bench`: training and inference speed at the paper shapes, against PyTorch in the same run."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import platform
import statistics
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from imupose.core import configs, fileio
from imupose.apps import hugepages
from imupose.data import bank
from imupose.inference import mc_dropout as infer, stream
from imupose.network import model
from imupose.training import state as state_lib
from imupose.training import step as step_lib
from imupose.data.batch import Batch

# Paper shapes (Butt et al. 2021): batch 16 subsequences of 300 frames, paper6 input (D=30), 2 x BiLSTM(512).
PAPER = {"config": "paper6", "batch": 16, "frames": 300, "overrides": (), "repeats": 3, "warmup": 1,
         "mc_samples": 20, "mc_frames": 300, "stream_seconds": 10.0, "prepare_files": 40, "prepare_workers": 0,
         "peak_n": 2048, "torch_warmup": 2}
# --quick: the CI config and a few frames, so the whole suite (with compiles) runs in seconds.
QUICK = {"config": "tiny", "batch": 2, "frames": 24, "overrides": (), "repeats": 1, "warmup": 1,
         "mc_samples": 4, "mc_frames": 24, "stream_seconds": 1.0, "prepare_files": 2, "prepare_workers": 1,
         "peak_n": 256, "torch_warmup": 2}

BVH_ARCHIVE = pathlib.Path(__file__).resolve().parents[3] / "shared" / "data" / "bandai-namco-ds2" / "ds2_bvh.tar.xz"


def _median_time(fn: Callable[[], Any], repeats: int, warmup: int) -> float:
    """Median wall seconds of `fn()` (which must block until its result is ready) after `warmup` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(statistics.median(times))


def _ready(x):
    return jax.block_until_ready(x)


def loadavg() -> list[float]:
    try:
        return [float(v) for v in pathlib.Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return []


def machine_info() -> dict:
    """CPU model, core count, library versions, device list and the XLA flags in effect."""
    cpu, flags = "", ""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and not cpu:
                cpu = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = line
    except OSError:
        pass
    info = {
        "cpu": cpu or platform.processor() or platform.machine(), "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
        "jax": jax.__version__, "jaxlib": getattr(jax.lib, "__version__", None) or _jaxlib_version(),
        "devices": [str(d) for d in jax.devices()], "backend": jax.default_backend(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""), "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
        "thp_mode": hugepages.thp_mode(),
        "avx512_bf16": "avx512_bf16" in flags.split(), "amx_bf16": "amx_bf16" in flags.split(),
        "amx_tile": "amx_tile" in flags.split(),
    }
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        info["torch"] = None
    return info


def _jaxlib_version() -> str | None:
    try:
        import jaxlib

        return jaxlib.__version__
    except (ImportError, AttributeError):
        return None


def train_step_flops(cfg: configs.ModelConfig, batch: int, frames: int) -> dict:
    """Analytic matmul FLOPs (2 per multiply-add) of a forward pass and a train step.

    Forward: the dense layer, per BiLSTM layer the input projection (F x 8H) and the recurrence (2 directions
    x H x 4H per frame), and the heads. The backward pass does two matmuls (input and weight gradients) per
    forward matmul, so a train step is 3x the forward; elementwise work (gates, loss, Adam) is not counted.
    """
    n = batch * frames
    h = cfg.hidden
    fwd = 2 * n * cfg.input_dim * cfg.dense
    f_in = cfg.dense
    for _ in range(cfg.num_layers):
        fwd += 2 * n * f_in * 8 * h + 2 * n * 2 * h * 4 * h
        f_in = 2 * h
    fwd += 2 * n * 2 * h * (2 * cfg.output_dim + cfg.aux_dim)
    return {"forward_gflop": fwd / 1e9, "train_step_gflop": 3 * fwd / 1e9}


def matmul_peak(n: int, dtype=jnp.float32, repeats: int = 5) -> float:
    """Measured GFLOP/s of one jitted (n x n) @ (n x n) matmul (float32 accumulation)."""
    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n)), dtype)
    f = jax.jit(lambda u, v: jnp.matmul(u, v, preferred_element_type=jnp.float32))
    s = _median_time(lambda: _ready(f(a, a)), repeats, 2)
    return 2 * n**3 / s / 1e9


def _batch(cfg: configs.Config, b: int, t: int, seed: int = 0) -> Batch:
    rng = np.random.default_rng(seed)
    m = cfg.model
    return Batch(
        x=jnp.asarray(rng.standard_normal((b, t, m.input_dim)), jnp.float32),
        y=jnp.asarray(0.3 * rng.standard_normal((b, t, m.output_dim)), jnp.float32),
        mask=jnp.ones((b, t), jnp.float32),
        aux=jnp.asarray(rng.standard_normal((b, t, m.aux_dim)), jnp.float32),
    )


_PARAMS: dict = {}


def _params(cfg: configs.Config, impl: str = "fast"):
    """Initial params, shared by all measurements of one (config sans matmul dtype, impl): eager init is slow."""
    k = (dataclasses.replace(cfg.model, matmul_dtype="float32"), impl)
    if k not in _PARAMS:
        _PARAMS[k] = model.init(jax.random.key(0), k[0], impl=impl)
    return _PARAMS[k]


def _state(cfg: configs.Config, impl: str = "fast") -> state_lib.TrainState:
    params = jax.tree.map(jnp.copy, _params(cfg, impl))  # the step donates its state
    fn = state_lib.ModelFn(cfg.model, float(cfg.train.aux_weight))
    return state_lib.TrainState.create(apply_fn=fn, params=params, tx=state_lib.make_optimizer(cfg.train))


def time_train_step(cfg: configs.Config, batch: Batch, repeats: int, warmup: int, impl: str = "fast") -> float:
    """Median seconds of the jitted `step.train_step` (donated state), compilation excluded."""
    box = {"state": _state(cfg, impl)}
    step = jax.jit(step_lib.train_step, donate_argnums=0)
    key = jax.random.key(1)

    def run():
        box["state"], metrics = step(box["state"], batch, key)
        _ready(metrics)

    return _median_time(run, repeats, warmup)


def time_forward(cfg: configs.Config, x: jax.Array, repeats: int, warmup: int, impl: str = "fast") -> float:
    """Median seconds of the jitted deterministic (offline) forward pass."""
    params = _params(cfg, impl)
    fwd = jax.jit(lambda p, v: model.apply(p, v, config=cfg.model, deterministic=True))
    return _median_time(lambda: _ready(fwd(params, x)), repeats, warmup)


def time_mc(cfg: configs.Config, frames: int, num_samples: int, repeats: int, warmup: int) -> dict:
    """M MC-dropout passes on one sequence: `infer.mc_dropout_sample` (one vmapped call) vs a Python loop
    of M jitted single stochastic `model.apply` calls."""
    params = _params(cfg)
    x = _batch(cfg, 1, frames, seed=2).x
    apply_fn = infer.model_apply_fn(cfg.model)
    key = jax.random.key(3)
    keys = list(jax.random.split(key, num_samples))

    def vmapped():
        _ready(infer.mc_dropout_sample(apply_fn, params, x, key, num_samples=num_samples))

    single = jax.jit(lambda p, v, k: model.apply(p, v, config=cfg.model, deterministic=False, key=k))

    def loop():
        _ready([single(params, x, k) for k in keys])

    return {"mc_vmapped_s": _median_time(vmapped, repeats, warmup), "mc_loop_s": _median_time(loop, repeats, warmup)}


def time_stream(cfg: configs.Config, seconds: float) -> dict:
    """`imupose.inference.stream.measure` with the paper window [130, 30] and M=4."""
    params = _params(cfg)
    r = stream.measure((cfg, params), seconds=seconds, fps=cfg.data.fps, past=130, future=30, mc_samples=4)
    return {
        "stream_poses_per_s": float(r["poses_per_s"]), "stream_latency_ms": float(r["latency_ms_mean"]),
        "stream_latency_ms_max": float(r["latency_ms_max"]), "stream_stride": int(r["stride"]),
        "stream_compute_ms_per_window": float(r["compute_ms_per_window"]), "stream_mc_samples": 4,
        "stream_window": [130, 30],
    }


def time_prepare(num_files: int, archive: pathlib.Path = BVH_ARCHIVE, workers: int = 0) -> dict:
    """Seconds of `bank.prepare` on the first `num_files` BVH members of the shared Bandai archive (extracted
    to a temporary folder first; extraction is not timed), or a note when the shared data is absent."""
    if not archive.is_file():
        return {"prepare_note": f"skipped: {archive} not found"}

    with tempfile.TemporaryDirectory(prefix="imupose-bench-") as tmp:
        src = pathlib.Path(tmp) / "bvh"
        src.mkdir()
        n = 0
        with tarfile.open(archive) as tf:
            for member in tf:
                if member.isfile() and member.name.endswith(".bvh"):
                    (src / pathlib.Path(member.name).name).write_bytes(tf.extractfile(member).read())
                    n += 1
                    if n >= num_files:
                        break
        t0 = time.perf_counter()
        summary = bank.prepare([str(src)], pathlib.Path(tmp) / "bank", fps=60.0, workers=workers, progress=False)
        dt = time.perf_counter() - t0
    return {"prepare_s": dt, "prepare_files": n, "prepare_frames": int(summary.get("frames", 0))}


def time_torch(cfg: configs.Config, b: int, t: int, repeats: int, warmup: int) -> dict:
    from imupose.apps import bench_torch  # lazy: it imports PyTorch (optional) when present

    if not bench_torch.available():
        return {"torch_note": "skipped: PyTorch not installed (pip install -e '.[bench]')"}
    m = cfg.model
    kw = dict(batch=b, frames=t, input_dim=m.input_dim, dense=m.dense, hidden=m.hidden, num_layers=m.num_layers,
              output_dim=m.output_dim, dropout=m.dropout, repeats=repeats, warmup=warmup)
    r = {}
    for prefix, autocast in (("torch", False), ("torch_bf16", True)):  # float32, then bf16 autocast
        r.update(bench_torch.time_train_and_forward(**kw, bf16_autocast=autocast))
        if r["torch_threads"] > 1:
            # One intra-op thread as well: on a loaded machine OpenMP's spinning barriers can cost PyTorch more
            # than its second thread gains; the ratios use the default-threads numbers, this is for context.
            one = bench_torch.time_train_and_forward(**kw, threads=1, bf16_autocast=autocast)
            r[f"{prefix}_1thread_train_step_s"] = one[f"{prefix}_train_step_s"]
            r[f"{prefix}_1thread_forward_s"] = one[f"{prefix}_forward_s"]
    return r


def bench(quick: bool = False, *, log: Callable[[str], None] | None = None, skip: tuple[str, ...] = ()) -> dict:
    """Runs the suite and returns the results dict (see `imupose bench --help` and benchmarks/README.md)."""
    p = QUICK if quick else PAPER
    say = log or (lambda s: None)
    cfg = configs.get_config(p["config"], list(p["overrides"]))
    b, t, reps, warm = p["batch"], p["frames"], p["repeats"], p["warmup"]
    batch = _batch(cfg, b, t)
    r: dict[str, Any] = {
        "quick": quick, "machine": machine_info(), "loadavg_start": loadavg(),
        "shapes": {"config": cfg.name, "batch": b, "frames": t, "input_dim": cfg.model.input_dim,
                   "dense": cfg.model.dense, "hidden": cfg.model.hidden, "num_layers": cfg.model.num_layers,
                   "output_dim": cfg.model.output_dim, "repeats": reps, "warmup": warm},
        "params": model.num_params(_params(cfg)),
    }
    r.update(train_step_flops(cfg.model, b, t))
    say("matmul peak")
    r["matmul_peak_gflops"] = matmul_peak(p["peak_n"])
    r["matmul_peak_bf16_gflops"] = matmul_peak(p["peak_n"], jnp.bfloat16)
    say("train step (float32)")
    r["train_step_s"] = time_train_step(cfg, batch, reps, warm)
    say("forward")
    r["forward_s"] = time_forward(cfg, batch.x, reps, warm)
    if "torch" not in skip:
        say("PyTorch reference")
        r.update(time_torch(cfg, b, t, reps, p["torch_warmup"]))  # its first steps are slow (oneDNN setup)
    say("train step (bfloat16 matmuls)")
    bf16 = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, matmul_dtype="bfloat16"))
    r["train_step_bf16_s"] = time_train_step(bf16, batch, reps, warm)
    r["forward_bf16_s"] = time_forward(bf16, batch.x, reps, warm)
    if "reference" not in skip:
        say("plain Flax reference")
        r["reference_train_step_s"] = time_train_step(cfg, batch, reps, warm, impl="reference")
        r["reference_forward_s"] = time_forward(cfg, batch.x, reps, warm, impl="reference")
    say("MC dropout")
    r["mc_samples"] = p["mc_samples"]
    r.update(time_mc(cfg, p["mc_frames"], p["mc_samples"], reps, warm))
    if "stream" not in skip:
        say("streaming")
        r.update(time_stream(cfg, p["stream_seconds"]))
    if "prepare" not in skip:
        say("prepare")
        r.update(time_prepare(p["prepare_files"], workers=p["prepare_workers"]))
    r["loadavg_end"] = loadavg()
    _derive(r)
    return r


def _derive(r: dict) -> None:
    """GFLOP/s, fraction of the matmul peak and the PyTorch / MC ratios (ratio > 1: the JAX side is faster)."""
    r["train_step_gflops"] = r["train_step_gflop"] / r["train_step_s"]
    r["forward_gflops"] = r["forward_gflop"] / r["forward_s"]
    r["train_step_bf16_gflops"] = r["train_step_gflop"] / r["train_step_bf16_s"]
    r["train_step_peak_fraction"] = r["train_step_gflops"] / r["matmul_peak_gflops"]
    r["ratio_mc_loop_vs_vmapped"] = r["mc_loop_s"] / r["mc_vmapped_s"]
    if "reference_train_step_s" in r:
        r["ratio_reference_train"] = r["reference_train_step_s"] / r["train_step_s"]
        r["ratio_reference_forward"] = r["reference_forward_s"] / r["forward_s"]
    if "torch_train_step_s" in r:
        r["torch_train_step_gflops"] = r["train_step_gflop"] / r["torch_train_step_s"]
        r["ratio_train"] = r["torch_train_step_s"] / r["train_step_s"]
        r["ratio_forward"] = r["torch_forward_s"] / r["forward_s"]
        r["ratio_train_bf16"] = r["torch_train_step_s"] / r["train_step_bf16_s"]
        if "torch_1thread_train_step_s" in r:
            best_t = min(r["torch_train_step_s"], r["torch_1thread_train_step_s"])
            best_f = min(r["torch_forward_s"], r["torch_1thread_forward_s"])
            r["ratio_train_vs_torch_best_threads"] = best_t / r["train_step_s"]
            r["ratio_forward_vs_torch_best_threads"] = best_f / r["forward_s"]
            r["ratio_train_bf16_vs_torch_best_threads"] = best_t / r["train_step_bf16_s"]
        if "reference_train_step_s" in r:
            r["ratio_reference_train_vs_torch"] = r["torch_train_step_s"] / r["reference_train_step_s"]
        r["ratio_forward_bf16"] = r["torch_forward_s"] / r["forward_bf16_s"]
    if "torch_bf16_train_step_s" in r:
        # JAX bf16 matmuls against PyTorch bf16 autocast, and against the fastest PyTorch setting of all
        # (float32 or bf16 autocast, default threads or one thread): the peer to beat.
        r["ratio_train_bf16_vs_torch_bf16"] = r["torch_bf16_train_step_s"] / r["train_step_bf16_s"]
        r["ratio_forward_bf16_vs_torch_bf16"] = r["torch_bf16_forward_s"] / r["forward_bf16_s"]
        for m in ("train_step", "forward"):
            best = min(r[k] for k in (f"torch_{m}_s", f"torch_1thread_{m}_s", f"torch_bf16_{m}_s",
                                      f"torch_bf16_1thread_{m}_s") if k in r)
            r[f"torch_best_{m}_s"] = best
        r["ratio_train_bf16_vs_torch_best"] = r["torch_best_train_step_s"] / r["train_step_bf16_s"]
        r["ratio_forward_bf16_vs_torch_best"] = r["torch_best_forward_s"] / r["forward_bf16_s"]
        r["torch_bf16_train_step_gflops"] = r["train_step_gflop"] / r["torch_bf16_train_step_s"]
    # Targets against the faster of PyTorch's default threads and one thread (the conservative reading).
    def ratio(name):
        return r.get(f"{name}_vs_torch_best_threads", r.get(name, float("nan")))

    def at_least(v, t):  # None = not measured (no PyTorch in this install)
        return None if math.isnan(v) else bool(v >= t)

    def torch_fp32_best(m):  # the faster PyTorch float32 thread setting
        return min(r.get(f"torch_{m}_s", math.nan), r.get(f"torch_1thread_{m}_s", math.inf))

    amx = bool(r["machine"].get("amx_bf16"))
    r["targets"] = {
        "train_ratio>=1.0": at_least(ratio("ratio_train"), 1.0),
        "forward_ratio>=1.0": at_least(ratio("ratio_forward"), 1.0),
        "bf16_train_ratio>=1.25": at_least(ratio("ratio_train_bf16"), 1.25),
        # Issue 17: bf16 against the faster of PyTorch float32 and bf16 autocast; on AMX also 2x PyTorch float32
        # (None = not measured: no PyTorch, or no AMX for the 2x rows).
        "bf16_train>=1.0x_torch_best": at_least(r.get("ratio_train_bf16_vs_torch_best", math.nan), 1.0),
        "bf16_forward>=1.0x_torch_best": at_least(r.get("ratio_forward_bf16_vs_torch_best", math.nan), 1.0),
        "bf16_train>=2x_torch_fp32_amx": at_least(
            torch_fp32_best("train_step") / r["train_step_bf16_s"] if amx else math.nan, 2.0),
        "bf16_forward>=2x_torch_fp32_amx": at_least(
            torch_fp32_best("forward") / r["forward_bf16_s"] if amx else math.nan, 2.0),
        "mc_vmapped>=3x_loop": r["ratio_mc_loop_vs_vmapped"] >= 3.0,
        "stream>=60poses/s_latency<=1s": (r.get("stream_poses_per_s", 0.0) >= 60.0
                                          and r.get("stream_latency_ms", 1e9) <= 1000.0),
    }


def format_table(r: dict) -> str:
    m = r["machine"]
    s = r["shapes"]
    lines = [
        f"imupose bench ({'quick' if r['quick'] else 'paper shapes'}): {s['config']} B={s['batch']} T={s['frames']} "
        f"D={s['input_dim']} hidden={s['hidden']}, median of {s['repeats']}",
        f"machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']}, torch {m['torch']}, "
        f"loadavg {r['loadavg_start']} -> {r['loadavg_end']}",
        f"THP mode {m.get('thp_mode') or '?'}, GLIBC_TUNABLES={m.get('glibc_tunables') or '(unset)'}",
        f"matmul peak: {r['matmul_peak_gflops']:.1f} GFLOP/s float32, {r['matmul_peak_bf16_gflops']:.1f} bfloat16",
        "",
        f"{'measure':34s} {'JAX':>10s} {'PyTorch':>10s} {'ratio':>7s}",
    ]

    def row(name, key, tkey=None, rkey=None, unit="s"):
        if key not in r:
            return
        tv = f"{r[tkey]:10.4f}" if tkey and tkey in r else f"{'':10s}"
        rv = f"{r[rkey]:7.2f}" if rkey and rkey in r else ""
        lines.append(f"{name + ' (' + unit + ')':34s} {r[key]:10.4f} {tv} {rv}")

    row("train step float32", "train_step_s", "torch_train_step_s", "ratio_train")
    row("forward float32", "forward_s", "torch_forward_s", "ratio_forward")
    if "torch_1thread_train_step_s" in r:  # without PyTorch these rows would repeat the two above
        row("train step, PyTorch 1 thread", "train_step_s", "torch_1thread_train_step_s",
            "ratio_train_vs_torch_best_threads")
        row("forward, PyTorch 1 thread", "forward_s", "torch_1thread_forward_s", "ratio_forward_vs_torch_best_threads")
    row("train step bf16 matmuls", "train_step_bf16_s", "torch_train_step_s", "ratio_train_bf16")
    row("forward bf16 matmuls", "forward_bf16_s", "torch_forward_s", "ratio_forward_bf16")
    if "torch_bf16_train_step_s" in r:  # JAX bf16 against PyTorch bf16 autocast
        row("train step, PyTorch bf16 autocast", "train_step_bf16_s", "torch_bf16_train_step_s",
            "ratio_train_bf16_vs_torch_bf16")
        row("forward, PyTorch bf16 autocast", "forward_bf16_s", "torch_bf16_forward_s",
            "ratio_forward_bf16_vs_torch_bf16")
        if "torch_bf16_1thread_train_step_s" in r:
            row("train step, bf16 autocast 1 thread", "train_step_bf16_s", "torch_bf16_1thread_train_step_s")
            row("forward, bf16 autocast 1 thread", "forward_bf16_s", "torch_bf16_1thread_forward_s")
        row("train step bf16 vs fastest PyTorch", "train_step_bf16_s", "torch_best_train_step_s",
            "ratio_train_bf16_vs_torch_best")
        row("forward bf16 vs fastest PyTorch", "forward_bf16_s", "torch_best_forward_s",
            "ratio_forward_bf16_vs_torch_best")
    row("plain Flax train step", "reference_train_step_s", "torch_train_step_s", "ratio_reference_train_vs_torch")
    row("plain Flax forward", "reference_forward_s")
    row(f"MC M={r['mc_samples']} vmapped", "mc_vmapped_s")
    row(f"MC M={r['mc_samples']} loop", "mc_loop_s", rkey="ratio_mc_loop_vs_vmapped")
    row("stream throughput", "stream_poses_per_s", unit="poses/s")
    row("stream latency", "stream_latency_ms", unit="ms")
    row("prepare", "prepare_s")
    lines.append("")
    torch_rate = f"; PyTorch {r['torch_train_step_gflops']:.1f} GFLOP/s" if "torch_train_step_gflops" in r else ""
    if "torch_bf16_train_step_gflops" in r:
        torch_rate += f", bf16 autocast {r['torch_bf16_train_step_gflops']:.1f}"
    lines.append(f"train step: {r['train_step_gflop']:.1f} GFLOP, {r['train_step_gflops']:.1f} GFLOP/s "
                 f"({100 * r['train_step_peak_fraction']:.0f}% of peak){torch_rate}")
    lines.append(f"train step bf16 matmuls: {r['train_step_bf16_gflops']:.1f} GFLOP/s "
                 f"({100 * r['train_step_bf16_gflops'] / r['matmul_peak_bf16_gflops']:.0f}% of the bf16 peak)")
    if "stream_stride" in r:
        lines.append(f"stream: window [130, 30], M=4, stride {r['stream_stride']}")
    for k in ("torch_note", "prepare_note"):
        if k in r:
            lines.append(f"{k}: {r[k]}")
    state = {True: "met", False: "NOT met", None: "not measured"}
    lines.append("targets: " + ", ".join(f"{k} {state[v]}" for k, v in r["targets"].items()))
    return "\n".join(lines)


def run_bench(json_out=None, quick: bool = False) -> dict:
    """`imupose bench`: runs the suite, prints a table, optionally writes the results as JSON."""
    r = bench(quick, log=lambda s: print(f"bench: {s} ...", file=sys.stderr, flush=True))
    print(format_table(r))
    if json_out:
        path = fileio.write_text_atomic(json_out, json.dumps(r, indent=1, sort_keys=True) + "\n")
        print(f"wrote {path}")
    return r


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m imupose.apps.bench", description=__doc__)
    ap.add_argument("--json", default=None, metavar="OUT")
    ap.add_argument("--quick", action="store_true", help="small shapes, few repeats")
    a = ap.parse_args(argv)
    run_bench(json_out=a.json, quick=a.quick)
    return 0


if __name__ == "__main__":
    hugepages.maybe_reexec()  # after importing JAX here (unlike `imupose`), which costs a second import
    sys.exit(main())
