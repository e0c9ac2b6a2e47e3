"""Training throughput: seconds of motion trained per second of the whole training loop, and the validation
MPJAE reached after a fixed time, per (batch size, matmul precision).

Each setting is one real `train.train_and_evaluate` run (the `DataSource`: window sampling, IMU synthesis
and augmentation on the fly, the jitted step, checkpointing) for `--minutes` of wall clock
(`train.max_minutes`), evaluated on the val split once at the end (no evaluation or early stopping in
between, so the budget goes to training). The learning rate follows `imupose.training.batch_scaling`
(default: lr x sqrt(B / 16), decay steps x 16 / B).

Throughput, `motion_s_per_s` = valid frames trained / data.fps / seconds, in steady state (compilation
excluded, data synthesis included), between two batch fetches at which every earlier step has finished:
JAX dispatches steps asynchronously, and the loop waits for them only when it logs training metrics (every
`train.LOG_EVERY` steps), so the clock runs from fetch LOG_EVERY to the last fetch at a multiple of it
(`steady_window` "synchronized"). Runs shorter than two such points (smoke tests) use fetch
`WARMUP_BATCHES` to the end instead (`steady_window` "approximate": the last steps may still be running).
`motion_s_per_s_overall` divides all frames trained by the whole run's wall clock (compilation, checkpoints
and the final evaluation included). Training at a lower data.fps covers more seconds of motion per frame.

Resumable per setting: a finished setting (SETTING/result.json) is skipped on a re-run; an unfinished one
is started again from scratch (its workdir is removed: a resumed run would not measure a fresh budget).
All results are collected in OUT/throughput.json.

    python benchmarks/throughput.py --bank runs/bank-ds2 --config paper6 --minutes 60 \\
        --batch 16 32 64 --precision float32 bfloat16 --out runs/throughput
"""

from __future__ import annotations

import argparse
import json
import pathlib
import resource
import shutil
import sys
import time

import numpy as np

from imupose.apps import bench, hugepages
from imupose.core import configs
from imupose.data import pipeline
from imupose.training import batch_scaling, train

WARMUP_BATCHES = 3  # batches fetched before the steady-state clock starts (the first steps compile)


class _CountingSource:
    """Wraps a `DataSource`: records the time each training batch is fetched and its valid frames."""

    def __init__(self, source):
        self._source = source
        self.fetch_times: list[float] = []
        self.frames: list[float] = []

    def train_epoch(self, epoch: int, start: int = 0):
        for raw in self._source.train_epoch(epoch, start=start):
            self.fetch_times.append(time.perf_counter())
            self.frames.append(float(np.sum(np.asarray(raw.mask) > 0)))
            yield raw

    def __getattr__(self, name):
        return getattr(self._source, name)


def setting_name(batch: int, precision: str) -> str:
    return f"b{batch}-{precision}"


def setting_config(args, batch: int, precision: str) -> configs.Config:
    base = configs.get_config(args.config, list(args.set))
    overrides = [
        *args.set, *batch_scaling.scaled_train_overrides(base.train, batch, args.lr_rule),
        f"model.matmul_dtype={precision}", f"train.max_minutes={args.minutes}", "train.eval_every=1000000000",
        "train.max_epochs=1000000", f"train.max_steps={args.max_steps}",
    ]
    return configs.get_config(args.config, overrides)


def steady_rate(fetch_times: list[float], frames: list[float], fps: float, log_every: int):
    """(motion s per s, steps per s, "synchronized" | "approximate", (a, b)) from batch fetch times (s) and
    the valid frames of the trained batches (len(frames) <= len(fetch_times)); rates are None when the
    window is empty.

    Batches a .. b-1 were trained between fetch a and fetch b (fetch b exists: the batch fetched when a
    limit stopped the loop, or the next one). Fetches at multiples of `log_every` come after the loop
    waited for every earlier step; without two of them the window is fetch WARMUP_BATCHES .. the end.
    """
    trained = len(frames)
    sync = [i for i in range(log_every, trained + 1, log_every) if i < len(fetch_times)]
    if len(sync) >= 2:
        a, b, window = sync[0], sync[-1], "synchronized"
    else:
        a, b, window = WARMUP_BATCHES, trained, "approximate"
    if not a < b < len(fetch_times):
        return None, None, window, (a, b)
    dt = fetch_times[b] - fetch_times[a]
    return sum(frames[a:b]) / fps / dt, (b - a) / dt, window, (a, b)


def _cpu_seconds() -> float:
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime


def run_setting(args, batch: int, precision: str, bank) -> dict:
    """Trains one setting for the budget and returns its result dict (also written to SETTING/result.json)."""
    out = pathlib.Path(args.out) / setting_name(batch, precision)
    done = out / "result.json"
    if done.is_file():
        print(f"[{out.name}] done already: {done}", flush=True)
        return json.loads(done.read_text())
    shutil.rmtree(out, ignore_errors=True)  # an interrupted attempt: measure afresh
    cfg = setting_config(args, batch, precision)
    source = _CountingSource(pipeline.DataSource(cfg, bank))
    print(f"[{out.name}] lr {cfg.train.learning_rate:g}, decay steps {cfg.train.decay_steps}, "
          f"{args.minutes} min", flush=True)
    load0, cpu0, t0 = bench.loadavg(), _cpu_seconds(), time.perf_counter()
    res = train.train_and_evaluate(cfg, out / "train", source)
    wall, cpu = time.perf_counter() - t0, _cpu_seconds() - cpu0
    fps = float(cfg.data.fps)
    trained = len(source.frames) - (1 if res["stop_reason"] in ("max_minutes", "max_steps") else 0)
    frames = source.frames[:trained]  # the last fetched batch is not trained when a limit stops the loop
    steady, steps_per_s, window, (a, b) = steady_rate(source.fetch_times, frames, fps, train.LOG_EVERY)
    last = res.get("last", {})
    result = {
        "setting": out.name, "batch_size": batch, "precision": precision, "config": cfg.name,
        "learning_rate": cfg.train.learning_rate, "decay_steps": cfg.train.decay_steps, "lr_rule": args.lr_rule,
        "budget_minutes": args.minutes, "steps": res["steps"], "stop_reason": res["stop_reason"],
        "wall_s": wall, "cpu_s": cpu, "fps": fps, "window": configs.window_frames(cfg.data),
        "motion_s_trained": sum(frames) / fps,
        "motion_s_per_s": steady, "motion_s_per_s_overall": sum(frames) / fps / wall,
        "steps_per_s": steps_per_s, "steady_window": window, "steady_batches": [a, b],
        "val_mpjae_deg": last.get("mpjae_deg"), "val_loss": last.get("val_loss"),
        "loadavg_start": load0, "loadavg_end": bench.loadavg(), "overrides": list(args.set),
    }
    done.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    return result


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Command for the full measurement: see the module docstring.")
    ap.add_argument("--bank", default=None, help="motion bank (default: the config's procedural motion)")
    ap.add_argument("--config", default="paper6")
    ap.add_argument("--minutes", type=float, default=60.0, help="wall-clock training budget per setting")
    ap.add_argument("--max-steps", type=int, default=0, help="also stop after this many steps (0: no limit)")
    ap.add_argument("--batch", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--precision", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"])
    ap.add_argument("--lr-rule", default="sqrt", choices=batch_scaling.RULES)
    ap.add_argument("--set", action="append", default=[], help="extra config overrides (every setting)")
    ap.add_argument("--out", default="runs/throughput")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = configs.get_config(args.config, list(args.set))
    bank = pipeline.synthetic_bank(base) if args.bank is None else pipeline.open_bank(args.bank)
    results = {"command": " ".join(["python", *sys.argv]) if argv is None else " ".join(argv),
               "machine": bench.machine_info(), "settings": {}}
    for b in args.batch:
        for precision in args.precision:
            r = run_setting(args, b, precision, bank)
            results["settings"][r["setting"]] = r
            rate = "-" if r["motion_s_per_s"] is None else f"{r['motion_s_per_s']:.2f}"
            print(f"[{r['setting']}] {rate} s of motion per s (steady), {r['motion_s_per_s_overall']:.2f} overall, "
                  f"{r['steps']} steps, val MPJAE {r['val_mpjae_deg']}", flush=True)
    (out / "throughput.json").write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    return results


if __name__ == "__main__":
    hugepages.maybe_reexec()  # as the `imupose` command and experiments/pretrain.py train (imupose/apps/hugepages.py)
    main()
