"""Trains a shippable model: clean phase, then augmented fine-tuning, then exports small weights.

One short script (bank, config, checkpoint out) that runs the same on a 2-core CPU or a GPU:

    imupose prepare ../shared/data/bandai-namco-ds2/ds2_bvh.tar.xz ../shared/data/bandai-namco-ds1/ds1_bvh.tar.xz \
        --out runs/bank-both30 --fps source
    python experiments/pretrain.py --bank runs/bank-both30 --config paper6 --workdir runs/pretrain-paper6 \
        --clean-minutes 60 --finetune-minutes 25 --set model.hidden=256 --export imupose/weights/paper6

The CPU recipe (benchmarks/README.md, "Training throughput"): train at the 30 fps capture rate (a `--fps source`
bank: the model records 30 Hz and serves any sensor rate), bf16 matmuls with float32 accumulation
(`--precision bfloat16`, the default here), batch 16, 5 s windows. On the 2-core AMX Xeon it trained 3.5x the
seconds of motion per second of the old recipe (60 Hz bank, float32) and reached a val MPJAE of 2.65 deg after
15 minutes against 4.04; on a 2-core AMD EPYC without AMX, over 60 minutes each on both Bandai sets, 4.16x
and 2.60 against 3.87 deg. Batch 32 and 64 trained more motion per second there but reached no better val MPJAE
in 15 minutes (bf16: 3.92 / 3.93 / 4.74 deg at batch 16 / 32 / 64). `--precision float32`, `--batch-size B`
(learning rate and decay by `--lr-rule`, default lr x sqrt(B / 16)) and a 60 Hz bank choose otherwise.

Each phase resumes from its own workdir after an interruption (re-run the same command): after Ctrl-C or SIGTERM
with what is left of its minutes (WORKDIR/PHASE/runs.jsonl counts every run); a phase whose `result.json` exists is
skipped. Progress: one line per validation pass on stderr, every metric in WORKDIR/PHASE/metrics.jsonl. Run as a
script, it re-executes itself once with huge pages for XLA's buffers, as the `imupose` command does.

With `--export`, the best fine-tuned checkpoint is written as half-precision weights, then evaluated on
the bank's test split (offline, MC dropout M=--mc, sigma scale and the input-novelty term fitted on val
and stored with the weights; `--recalibrate` redoes only this and what follows, keeping the weights); the
fp16 weights are compared with the fp32 checkpoint (dropout off), and the model card (README.md: data,
licence, training, measured metrics) and test_metrics.json are written next to them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import shlex
import sys
import time

from imupose.apps import hugepages
from imupose.core.version import __version__
from imupose.apps import bench
from imupose.training import batch_scaling, checkpoint, train
from imupose.inference import loading
from imupose.core import configs
from imupose.data import pipeline as data, stats, subsets
from imupose.network import model
from imupose.inference import novelty
from imupose.evaluation import evaluate

# The CPU training recipe measured by benchmarks/throughput.py (benchmarks/README.md, "Training throughput").
RECIPE_PRECISION = "bfloat16"

# Sensor and motion augmentation of the fine-tuning phase (paper: Gaussian noise, impulses, yaw drift;
# plus mounting offsets and mirroring to widen the training distribution).
FINETUNE_AUGMENT = [
    "data.augment.noise_deg=1.0",
    "data.augment.impulse_prob=0.005",
    "data.augment.impulse_deg=8.0",
    "data.augment.drift_deg_per_s=0.5",
    "data.augment.mounting_deg=3.0",
    "data.augment.mirror_prob=0.5",
    "data.augment.heading=true",
    "data.augment.time_warp=0.2",
]
# Motion-side augmentations widen the motion distribution and are valid for clean sensors too.
CLEAN_AUGMENT = ["data.augment.mirror_prob=0.5", "data.augment.heading=true", "data.augment.time_warp=0.2"]


def _phase(name, cfg, workdir, bank, init_from=None, continue_from=None) -> dict:
    out = pathlib.Path(workdir) / name
    done = out / "result.json"
    if done.exists():
        print(f"[{name}] already done: {done}")
        return json.loads(done.read_text())
    t0 = time.time()
    runs = out / "runs.jsonl"
    run_cfg = _remaining_budget(name, cfg, runs)
    source = data.DataSource(run_cfg, bank)
    print(f"[{name}] {source.num_train_batches()} batches/epoch; workdir {out}", flush=True)
    try:
        res = train.train_and_evaluate(run_cfg, out, source, init_from=init_from, continue_from=continue_from)
    except train.Interrupted as e:  # Ctrl-C / SIGTERM: the step is checkpointed; the minutes count when resumed
        _log_run(runs, e.step, (time.time() - t0) / 60, interrupted=True)
        raise
    summary = {k: v for k, v in res.items() if k in ("best_step", "best_val_loss", "steps", "epochs", "stop_reason")}
    summary["start"] = _start(out, init_from)
    summary["last"] = {k: float(v) for k, v in res.get("last", {}).items() if isinstance(v, (int, float))}
    summary["wall_minutes_this_run"] = (time.time() - t0) / 60
    # A phase continued later (result.json removed, same command) adds to the earlier runs' minutes.
    _log_run(runs, summary.get("steps"), summary["wall_minutes_this_run"])
    lines = _runs(runs)
    summary["wall_minutes_total"] = sum(r["wall_minutes"] for r in lines)
    summary["runs"] = len(lines)
    summary["config"] = configs.to_dict(cfg)
    summary["workdir"] = str(out)
    summary["machine"] = bench.machine_info()["cpu"]
    summary["data"] = {"bank": str(getattr(bank, "path", "")), **{k: bank.summary()[k] for k in ("fps", "sequences", "frames")}}
    done.write_text(json.dumps(summary, indent=2, sort_keys=True))
    return summary


def _runs(runs: pathlib.Path) -> list[dict]:
    """The runs of a phase recorded so far (`_log_run`), oldest first; [] before its first."""
    return [json.loads(line) for line in runs.read_text().splitlines()] if runs.is_file() else []


def _log_run(runs: pathlib.Path, steps, minutes: float, interrupted: bool = False) -> None:
    """Appends one run of a phase to its runs.jsonl: {"steps", "wall_minutes"[, "interrupted": true]}."""
    runs.parent.mkdir(parents=True, exist_ok=True)
    with runs.open("a") as f:
        f.write(json.dumps({"steps": steps, "wall_minutes": minutes, **({"interrupted": True} if interrupted else {})})
                + "\n")


def _remaining_budget(name: str, cfg: configs.Config, runs: pathlib.Path) -> configs.Config:
    """The phase's config for this run: a phase resumed after Ctrl-C / SIGTERM (its last runs interrupted) gets
    what is left of its `train.max_minutes`, so that the same command, interrupted and re-run, trains the phase for
    the minutes it asks for in all (a process killed outright, e.g. `kill -9`, records nothing: its minutes are
    neither subtracted nor counted)."""
    spent = 0.0
    for r in reversed(_runs(runs)):  # interrupted runs since the last finished one
        if not r.get("interrupted"):
            break
        spent += float(r["wall_minutes"])
    budget = cfg.train.max_minutes
    if not spent or not budget:
        return cfg
    left = max(budget - spent, 0.0)
    print(f"[{name}] resuming: {spent:.1f} of its {budget:g} minutes spent before the interruption, {left:.1f} left",
          flush=True)
    # a budget of ~0 stops before the first step: the phase ends at its checkpoint
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_minutes=max(left, 1e-6)))


def _start(out: pathlib.Path, init_from) -> dict:
    """How a phase started: {"kind": "fresh" | "init-from" | "state" | "weights", "from", "step"} (the first
    `continued` record of its metrics.jsonl, `continuation.Continued`)."""
    for line in (out / "metrics.jsonl").read_text().splitlines() if (out / "metrics.jsonl").is_file() else []:
        r = json.loads(line)
        if r.get("type") == "continued":
            return {"kind": r["kind"], "from": r["from"], "step": r["step"]}
    return {"kind": "init-from", "from": str(init_from), "step": 0} if init_from else {"kind": "fresh", "step": 0}


def history_of(source) -> list[dict]:
    """The phases that trained the model in `source` (earlier runs of this script): a pretrain phase workdir's
    WORKDIR/phases.json, or the exported weights' test_metrics.json ("training" -> "history"); [] if neither."""
    p = pathlib.Path(source)
    for f in (p.parent / "phases.json", p / "phases.json"):
        if f.is_file():
            return json.loads(f.read_text())
    f = p / "test_metrics.json"
    if f.is_file():
        return json.loads(f.read_text()).get("training", {}).get("history", [])
    return []


def phase_rows(history: list[dict]) -> list[dict]:
    """One row per phase (earlier runs first): name, workdir, start, steps from -> to, minutes, data, and the
    cumulative minutes."""
    rows, total = [], 0.0
    for h in history:
        total += float(h["minutes"])
        rows.append({**h, "cumulative_minutes": total})
    return rows


def _entry(name: str, r: dict) -> dict:
    minutes = r.get("wall_minutes_total", r.get("wall_minutes_this_run", 0.0))
    start = r.get("start", {"kind": "fresh", "step": 0})
    return {"phase": name, "workdir": r.get("workdir"), "minutes": float(minutes), "start": start,
            "steps": [int(start.get("step") or 0), int(r.get("steps") or 0)], "best_step": r.get("best_step"),
            "data": r.get("data"), "machine": r.get("machine")}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True)
    p.add_argument("--config", default="paper6")
    p.add_argument("--workdir", required=True)
    p.add_argument("--clean-minutes", type=float, default=60.0)
    p.add_argument("--finetune-minutes", type=float, default=25.0)
    p.add_argument("--eval-every", type=int, default=250, help="steps between validation passes")
    p.add_argument("--window-seconds", type=float, default=5.0, metavar="S",
                   help="training window in seconds (data.window_s; 5 s = the paper's 300 frames at 60 Hz, 150 at "
                        "the 30 fps capture rate)")
    p.add_argument("--set", action="append", default=[], help="extra config overrides (both phases)")
    p.add_argument("--precision", default=RECIPE_PRECISION, choices=sorted(model.MATMUL_DTYPES),
                   help="matmul precision, model.matmul_dtype (bfloat16: bf16 inputs, float32 accumulation; the "
                        "measured CPU recipe)")
    p.add_argument("--batch-size", type=int, default=None, metavar="B",
                   help="sequences per step (default: the config's, 16); both phases' learning rate and decay "
                        "steps follow --lr-rule (imupose.training.batch_scaling)")
    p.add_argument("--lr-rule", default="sqrt", choices=batch_scaling.RULES,
                   help="learning rate for --batch-size: lr x sqrt(B / 16) (sqrt, the default), x B / 16 "
                        "(linear) or unchanged (none)")
    p.add_argument("--lr-scale", type=float, default=1.0, metavar="F",
                   help="both phases' learning rates times F (e.g. 0.3 when continuing a model that has reached "
                        "the noise floor of the usual rates: its clean phase no longer improves the val loss)")
    p.add_argument("--continue-from", default=None, metavar="DIR",
                   help="the clean phase continues this run instead of starting fresh: an earlier clean (or "
                        "finetune) phase workdir (its float32 state: Adam moments, step, schedule) or, when that "
                        "is gone, exported weights (schedule resumed at their step); their phases head the card")
    p.add_argument("--export", default=None, help="write fp16 weights + model card here")
    p.add_argument("--compare", action="append", default=[], metavar="LABEL=DIR",
                   help="a table in the card against earlier models: DIR holds one's test_metrics.json (e.g. a "
                        "copy of the shipped weights before they are replaced); repeatable; their own comparisons "
                        "follow them")
    p.add_argument("--name", default=None,
                   help="the model's name in its card, as shipped in imupose/weights/NAME (default: the --export "
                        "folder's name, or the config's when that folder is called `export`)")
    p.add_argument("--mc", type=int, default=20, help="MC-dropout samples of the test evaluation")
    p.add_argument("--val-clips", type=int, default=200, help="val clips for fitting the sigma scale")
    p.add_argument("--novelty-alpha", type=float, default=None, metavar="A",
                   help="fix the input-novelty exponent (e.g. experiment 6's cross-content estimate) instead of "
                        "fitting it on val")
    p.add_argument("--scale-objective", default="coverage", choices=["coverage", "nll"],
                   help="how the stored scale is fitted on val: coverage (68.27%% of the val errors within 1 "
                        "sigma) or nll (Gaussian NLL, the choice before session 9)")
    p.add_argument("--recalibrate", action="store_true",
                   help="with --export: keep the exported weights, only re-fit the calibration and re-measure")
    a = p.parse_args(argv)
    # the command recorded with the weights: this one, also when main() is called with its arguments
    a.command = shlex.join(["python", *sys.argv] if argv is None else ["python", "experiments/pretrain.py", *argv])
    if a.recalibrate and not a.export:
        p.error("--recalibrate needs --export DIR (the shipped-weights directory to recalibrate)")
    if not (a.lr_scale > 0 and math.isfinite(a.lr_scale)):
        p.error(f"--lr-scale: must be a positive number, got {a.lr_scale}")
    compared_rows(a.compare)  # a wrong --compare fails now, not after hours of training

    bank = data.open_bank(a.bank)
    if subsets.datasets_in(bank.names) and abs(float(bank.fps) - 30.0) > 1e-6:
        print(f"note: {a.bank} is at {float(bank.fps):g} Hz, interpolated from the Bandai 30 fps capture; a bank "
              f"prepared with `--fps source` trains the same motion with {float(bank.fps) / 30:g}x fewer frames",
              file=sys.stderr, flush=True)
    # The model records the bank's rate as its own (a `--fps source` bank trains a capture-rate model).
    common = [f"data.fps={float(bank.fps)}", f"data.window_s={a.window_seconds}", f"train.eval_every={a.eval_every}",
              *a.set]
    clean = _with_recipe(a, [*common, *CLEAN_AUGMENT, f"train.max_minutes={a.clean_minutes}"])
    r1 = _phase("clean", clean, a.workdir, bank, continue_from=a.continue_from)
    fine = _with_recipe(
        a, [*common, *FINETUNE_AUGMENT, f"train.max_minutes={a.finetune_minutes}", "train.learning_rate=0.0005"]
    )
    r2 = _phase("finetune", fine, a.workdir, bank, init_from=str(pathlib.Path(a.workdir) / "clean"))
    print(json.dumps({"clean": {k: r1[k] for k in ("best_step", "best_val_loss")},
                      "finetune": {k: r2[k] for k in ("best_step", "best_val_loss")}}, indent=2))
    earlier = history_of(a.continue_from) if a.continue_from else []
    history = phase_rows([*earlier, _entry("clean", r1), _entry("finetune", r2)])
    (pathlib.Path(a.workdir) / "phases.json").write_text(json.dumps(history, indent=2))
    if a.export:
        if a.recalibrate:  # weight files are replaced rarely: same weights, new calibration and metrics
            out = pathlib.Path(a.export)
        else:
            out = checkpoint.export_weights(pathlib.Path(a.workdir) / "finetune", a.export, dtype="float16")
            print(f"exported weights to {out}", flush=True)
        evaluate_and_card(out, pathlib.Path(a.workdir), bank, a, {"clean": r1, "finetune": r2}, history)


def _recipe(a, base: configs.TrainConfig) -> list[str]:
    """The overrides of --precision and --batch-size (learning rate scaled from the phase's own)."""
    out = [] if a.precision is None else [f"model.matmul_dtype={a.precision}"]
    if a.batch_size is not None:
        out += batch_scaling.scaled_train_overrides(base, a.batch_size, a.lr_rule)
    return out


def _with_recipe(a, overrides: list[str]) -> configs.Config:
    """A phase's config: its overrides, then those of --precision/--batch-size (which win over --set), then the
    learning rate times --lr-scale."""
    overrides = [*overrides, *_recipe(a, configs.get_config(a.config, overrides).train)]
    cfg = configs.get_config(a.config, overrides)
    if a.lr_scale == 1.0:
        return cfg
    return configs.get_config(a.config, [*overrides, f"train.learning_rate={cfg.train.learning_rate * a.lr_scale}"])


def _repo_relative(path: str) -> str:
    """A path inside this checkout as the card shows it: relative to the repository root (as the commands are)."""
    p = pathlib.Path(path)
    root = pathlib.Path(__file__).resolve().parents[1]
    return str(p.relative_to(root)) if p.is_absolute() and p.is_relative_to(root) else path


def phases_table(history: list[dict]) -> str:
    """The model card's table of training phases (minutes, steps, data, how each started, cumulative minutes)."""
    lines = ["| # | phase | workdir | started | steps | minutes | cumulative | data | machine |",
             "|---|---|---|---|---|---|---|---|---|"]
    for i, h in enumerate(history, 1):
        st, d = h.get("start") or {}, h.get("data") or {}
        started = st.get("kind", "fresh") + (f" from `{_repo_relative(st['from'])}`" if st.get("from") else "")
        data_txt = f"`{d.get('bank', '')}` ({d.get('fps', 0):g} Hz, {d.get('sequences', '?')} clips)" if d else "?"
        best = f" (best {h['best_step']})" if h.get("best_step") is not None else ""
        lines.append(f"| {i} | {h['phase']} | `{h.get('workdir')}` | {started} | {h['steps'][0]} -> {h['steps'][1]}{best} | "
                     f"{h['minutes']:.0f} | {h['cumulative_minutes']:.0f} | {data_txt} | {h.get('machine') or '?'} |")
    return "\n".join(lines)


def _row(res: dict) -> str:
    g, c = res["mpjae_deg"], res["mpjae_component_deg"]
    return (f"| {g['distal']:.2f} | {g['tracking']:.2f} | {g['other']:.2f} | {c['distal']:.2f} | "
            f"{c['tracking']:.2f} | {c['other']:.2f} | {res['coverage_1sigma']:.3f} | "
            f"{res['unscaled']['coverage_1sigma']:.3f} | {res['ece']:.3f} |")


# What each Bandai set holds, for the model card (names as `subsets.dataset_of` gives them).
SET_TEXT = {
    "dataset-2": ("ds2", "**Bandai Namco Research Motiondataset-2** (2,902 optical motion-capture clips of three "
                  "professional actors: walk, walk-turn-left/right, run, wave-*-hand(s), raise-up-*-hand, 7 styles "
                  "each)"),
    "dataset-1": ("ds1", "**Bandai Namco Research Motiondataset-1** (165 clips from the same lab and skeleton: bow, "
                  "bye, byebye, guide, dash, walk-back/left/right, walk, run; 15 styles)"),
}


def _prepare_command(bank, bank_path) -> str:
    """The `imupose prepare` command of a bank, from its recorded settings (paths under ../shared as such)."""
    settings = getattr(bank, "meta", {}).get("settings", {}) if hasattr(bank, "meta") else {}
    sources = [("../shared/data/" + src.split("/data/", 1)[1]) if "/data/" in src else src
               for src in settings.get("sources", [])]
    fps = " --fps source" if abs(float(bank.fps) - 30.0) < 1e-6 else ""
    return f"imupose prepare {' '.join(sources) or '...'} --out {bank_path}{fps}"


SET_SECTION = """Each Bandai set's test clips on their own, with the stored calibration below (sigma as `imupose predict`
outputs it; a calibrated Gaussian covers 0.683 at 1σ and 0.954 at 2σ); jerk of the prediction / of the truth in
deg/s^3 (exp-map components):

| test clips | distal (geo) | tracking (geo) | other (geo) | distal (comp) | tracking (comp) | other (comp) | 1σ coverage, stored | 2σ coverage, stored | jerk pred / truth |
|---|---|---|---|---|---|---|---|---|---|
{rows}

"""


def _set_rows(per_set: dict) -> str:
    rows = []
    for ds, r in per_set.items():
        g, c, st = r["mpjae_deg"], r["mpjae_component_deg"], r["stored"]
        label = SET_TEXT.get(ds, (ds, ""))[0]
        rows.append(f"| {label} test ({r['sequences']} clips) | {g['distal']:.2f} | {g['tracking']:.2f} | "
                    f"{g['other']:.2f} | {c['distal']:.2f} | {c['tracking']:.2f} | {c['other']:.2f} | "
                    f"{st['coverage_1sigma']:.3f} | {st['coverage_2sigma']:.3f} | {r['jerk']:.4g} / {r['jerk_truth']:.4g} |")
    return "\n".join(rows)


# How the card says the stored scale was fitted (`--scale-objective`, `novelty.OBJECTIVES`).
SCALE_HOW = {
    "coverage": "the scale so that 68.27% of their errors lie within\n1 sigma (`--scale-objective coverage`).",
    "nll": "the scale by Gaussian NLL (`--scale-objective nll`).",
}


COMPARE_SECTION = """
## Against earlier models

The same test clips of the same bank, offline, MC dropout M=20, each model with its own stored calibration (geodesic
MPJAE distal / tracking / other, degrees; 1σ coverage), from each model's `test_metrics.json`
(`--compare LABEL=DIR`):

| model | training | {heads} |
|---|---|{bars}
{rows}

"""


def comparison_row(label: str, report: dict) -> dict:
    """One model's row of the card's comparison: label, training minutes, bank, per-set MPJAE and stored coverage."""
    whole = report.get("test_offline_mc", {})
    return {"label": label, "minutes": float(report["training"]["wall_minutes"]), "bank": report.get("bank"),
            "sets": {ds: {"sequences": r["sequences"], "mpjae_deg": r["mpjae_deg"],
                          "coverage_1sigma": r["stored"]["coverage_1sigma"]}
                     for ds, r in report.get("test_offline_mc_per_set", {}).items()},
            # the whole test split of its own bank, for models measured on other clips (no per-set table); the
            # stored calibration as for the sets ("novelty" in reports from before the `stored` block)
            "whole": {"sequences": whole["sequences"], "fps": whole.get("fps"), "mpjae_deg": whole["mpjae_deg"],
                      "coverage_1sigma": (whole.get("stored") or whole["novelty"])["coverage_1sigma"]}
            if "mpjae_deg" in whole else None}


def _same_clips(r: dict, first: dict, ds: str) -> bool:
    """Whether row r was measured on as many test clips of set ds as the first row (the same bank's split)."""
    m = r["sets"].get(ds)
    return m is not None and m["sequences"] == first["sets"][ds]["sequences"]


def compared_rows(specs: list[str]) -> list[dict]:
    """`comparison_row`s of `--compare LABEL=DIR` (DIR holds a model's test_metrics.json), each followed by the
    rows that model's own card compared against (so a chain of continued models keeps its history)."""
    rows = []
    for spec in specs:
        label, sep, d = spec.partition("=")
        if not sep or not label or not d:
            raise SystemExit(f"--compare: expected LABEL=DIR, got {spec!r}")
        f = pathlib.Path(d) / "test_metrics.json"
        if not f.is_file():
            raise SystemExit(f"--compare {spec}: {f} not found")
        report = json.loads(f.read_text())
        rows += [comparison_row(label, report), *report.get("comparison", [])]
    return rows


def _compare_section(rows: list[dict], bank: str) -> str:
    if len(rows) < 2:
        return ""
    sets = [ds for ds in ("dataset-2", "dataset-1") if ds in rows[0]["sets"]]
    if not sets:
        return ""
    heads = " | ".join(f"{SET_TEXT.get(ds, (ds,))[0]} test ({rows[0]['sets'][ds]['sequences']} clips) | coverage"
                       for ds in sets)
    elsewhere = [r for r in rows[1:] if not any(_same_clips(r, rows[0], ds) for ds in sets)]
    rows = [r for r in rows if r not in elsewhere]
    lines = []
    for i, r in enumerate(rows):
        cells = []
        for ds in sets:
            m, same = r["sets"].get(ds), _same_clips(r, rows[0], ds)
            g = m["mpjae_deg"] if same else None
            txt = f"{g['distal']:.2f} / {g['tracking']:.2f} / {g['other']:.2f}" if g else "-"
            cells += [f"**{txt}**" if i == 0 and g else txt, f"{m['coverage_1sigma']:.3f}" if same else "-"]
        other_bank = "" if r.get("bank") in (None, bank) else f" (bank `{r['bank']}`)"
        lines.append(f"| {r['label']}{other_bank} | {r['minutes']:.0f} min | " + " | ".join(cells) + " |")
    text = COMPARE_SECTION.format(heads=heads, bars="---|---|" * len(sets), rows="\n".join(lines)) if len(rows) > 1 else ""
    if elsewhere:
        text += "\n" + ELSEWHERE_TEXT.format(models="; ".join(_elsewhere(r) for r in elsewhere)) + "\n"
    return text


ELSEWHERE_TEXT = ("## Earlier models measured on other test clips\n\n"
                  "Not comparable cell by cell (another bank, rate or split); each model's whole test split, offline, "
                  "MC dropout M=20, its own stored calibration (geodesic MPJAE distal / tracking / other, degrees; "
                  "1σ coverage): {models}.")


def _elsewhere(r: dict) -> str:
    w = r.get("whole")
    where = f"{r['label']} ({r['minutes']:.0f} min; bank `{r.get('bank') or '?'}`"
    if not w:
        return where + "): no metrics recorded"
    g, rate = w["mpjae_deg"], f" at {w['fps']:g} Hz" if w.get("fps") else ""
    return (where + f", {w['sequences']} test clips{rate}): {g['distal']:.2f} / {g['tracking']:.2f} / "
            f"{g['other']:.2f}, coverage {w['coverage_1sigma']:.3f}")


def evaluate_and_card(out: pathlib.Path, workdir: pathlib.Path, bank, a, phases: dict,
                      history: list[dict] | None = None) -> dict:
    """Measures the shipped weights on the test split and writes test_metrics.json and the model card.

    history: `phase_rows` of every phase that trained the weights, earlier runs included (default: `phases`).
    """
    shipped = loading.load_model(out)
    val_bank = subsets.limit(bank, a.val_clips, splits=("val",))
    print(f"[eval] test split, offline, MC M={a.mc}; sigma scale from {a.val_clips} val clips", flush=True)
    res, seqs = evaluate.evaluate_model(shipped, bank, "test", val_bank=val_bank, mc_samples=a.mc, novelty=True,
                                       novelty_alpha=a.novelty_alpha, scale_objective=a.scale_objective)
    nov = res["novelty"]
    checkpoint.save_sigma_scale(out, nov["scale"], novelty=novelty.InputNovelty.from_dict(nov.pop("model")))
    # The sigma floor of joints without a sensor (`inference.missing`): their angle spread over the train split.
    checkpoint.save_joint_angle_std(out, stats.joint_angle_std(bank, "train"))
    shipped = loading.load_model(out)  # with the calibration just stored: what `imupose predict` applies
    per_set = evaluate.per_dataset_metrics(seqs, shipped, output_kind=shipped.config.data.output_kind,
                                           fps=float(bank.fps), sigma_scale=res["sigma_scale"])
    print("[eval] fp16 weights vs fp32 checkpoint, dropout off", flush=True)
    det16, _ = evaluate.evaluate_model(shipped, bank, "test", mc_samples=1, fit_scale=False)
    det32, _ = evaluate.evaluate_model(loading.load_model(workdir / "finetune"), bank, "test", mc_samples=1,
                                      fit_scale=False)
    delta = {g: det16["mpjae_deg"][g] - det32["mpjae_deg"][g] for g in det16["mpjae_deg"]}
    phase_min = {k: p.get("wall_minutes_total", p.get("wall_minutes_this_run", 0.0)) for k, p in phases.items()}
    history = history or phase_rows([_entry(k, p) for k, p in phases.items()])
    train_min = history[-1]["cumulative_minutes"] if history else sum(phase_min.values())
    steps = ", ".join(f"{k} {p.get('steps')}" for k, p in phases.items())
    minutes = ", ".join(f"{k} {phase_min[k]:.0f}" + (f" (in {p['runs']} runs)" if p.get("runs", 1) > 1 else "")
                        for k, p in phases.items())
    report = {"test_offline_mc": res, "test_offline_mc_per_set": per_set, "fp16_minus_fp32_dropout_off_deg": delta,
              "fp32_dropout_off": det32["mpjae_deg"], "fp16_dropout_off": det16["mpjae_deg"],
              "training": {"phases": phases, "history": history, "wall_minutes": train_min,
                           "machine": bench.machine_info()},
              "command": a.command, "bank": str(a.bank), "bank_summary": bank.summary()}
    earlier = compared_rows(a.compare)
    if a.recalibrate and (out / "test_metrics.json").is_file():  # keep the command that trained the weights
        before = json.loads((out / "test_metrics.json").read_text())
        report["recalibrate_command"] = report["command"]
        report["command"] = before["command"]
        earlier = earlier or before.get("comparison", [])
    report["comparison"] = earlier
    rows = [comparison_row("this one", report), *earlier]
    (out / "test_metrics.json").write_text(json.dumps(report, indent=2, sort_keys=True, default=str))
    cfg = shipped.config
    m = report["training"]["machine"]
    sets = subsets.datasets_in(bank.names) or ["dataset-2"]
    set_names = " and ".join(SET_TEXT.get(d, (d, d))[1] for d in sets)
    unseen = [SET_TEXT[d][0] for d in SET_TEXT if d not in sets]
    card = MODEL_CARD.format(
        sets=set_names, prepare=_prepare_command(bank, a.bank), train_clips=len(bank.split("train")),
        also=("" if not unseen else f" It has not seen {', '.join(unseen)}."),
        set_section=SET_SECTION.format(rows=_set_rows(per_set)) if per_set else "",
        name=a.name or (out.name if out.name != "export" else a.config), version=__version__, config=cfg.name, hidden=cfg.model.hidden, dense=cfg.model.dense,
        layers=cfg.model.num_layers, fps=bank.fps, window=configs.window_frames(cfg.data),
        fps_note="the 30 fps capture rate, `--fps source`" if abs(bank.fps - 30.0) < 1e-6 else
        "interpolated from the 30 fps capture", phases_table=phases_table(history), input_kind=cfg.data.input_kind,
        output_kind=cfg.data.output_kind, num_params=f"{model.num_params(shipped.params):,}",
        overrides=", ".join(f"`{s}`" for s in [*a.set, *_recipe(a, configs.get_config(a.config, a.set).train)])
        or "none", minutes=minutes, steps=steps, train_min=train_min,
        cpu=m["cpu"], cores=m["cores"],
        backend=m["backend"], command=report["command"], mc=a.mc, val_clips=a.val_clips,
        recal=f"\n- Calibration and metrics re-measured with: `{report['recalibrate_command']}`"
        if "recalibrate_command" in report else "",
        row=_row(res), frames=res["frames"], seqs=res["sequences"], scale=res["sigma_scale"],
        nov_scale=nov["scale"], alpha=nov["alpha"], nov_cov=nov["coverage_1sigma"], nov_ece=nov["ece"],
        nov_d=nov["distance_median"], alpha_how=(
            "The exponent is fitted on them by Gaussian NLL, " if a.novelty_alpha is None else
            "The exponent is fixed (`--novelty-alpha`) from cross-content\ncalibration: "
        "models of this config and width trained without one motion family each, scored on it\n(experiments 6d "
        "and 6x in `experiments/README.md`); ") + SCALE_HOW[a.scale_objective],
        d_distal=delta["distal"], d_tracking=delta["tracking"], d_other=delta["other"],
        augment=", ".join(f"`{s}`" for s in FINETUNE_AUGMENT),
        width_note="" if cfg.model.hidden == 512 else
        " (the paper uses 512; the smaller width lets the model train on a 2-core CPU in a session)",
    )
    card += _compare_section(rows, str(a.bank))
    (out / "README.md").write_text(card)
    print(card, flush=True)
    return report


MODEL_CARD = """# imupose shipped model `{name}`

BiRAE (Butt et al., IEEE Access 2021) as implemented by imupose {version}: config `{config}`, inputs
`{input_kind}`, outputs `{output_kind}` with a per-component sigma (aleatoric head) and MC dropout.
Load it by name once it is in `imupose/weights/{name}` (or by its path): `imupose predict --checkpoint {name} ...`,
`imupose.inference.loading.load_model("{name}")`.

## Licence and training data (read this first)

Trained on the {sets}, licensed **CC BY-NC 4.0**. These weights are derived from that data and are therefore for
**non-commercial use only**, under the same licence. Attribution: "Bandai Namco Research Motiondataset,
(c) 2022 Bandai Namco Research Inc., Kobayashi et al. 2023, arXiv:2306.08861".

The model has only seen this motion vocabulary (no sitting, lying, jumping, crawling, sports): expect
larger errors, and larger sigma, on anything else (experiment 6 in `experiments/README.md` measures how
much on a held-out motion type).{also}

## Architecture and training

- Dense {dense}, {layers}-layer bidirectional LSTM, hidden **{hidden}** per direction{width_note},
  {num_params} parameters, stored as float16 (loaded as float32).
- Data: `{prepare}` ({fps:g} Hz, {fps_note}; the fixed train/val/test split of that
  command), virtual IMUs synthesised on the fly, training windows of {window} frames.
- Clean phase (mirroring, random heading, time warping +-20%), then fine-tuning with sensor noise
  (learning rate 5e-4: {augment}). Wall-clock minutes per phase: {minutes}; steps per phase: {steps};
  {train_min:.0f} minutes of training in all; this run on {cpu} ({cores} cores, JAX {backend}), each phase's
  machine in the table below.
- Extra overrides: {overrides}.
- Command: `{command}`{recal}

Every phase that trained these weights, earlier runs first (`--continue-from`: "state" = the float32 state of
the run before, Adam moments and schedule included; "weights" = its exported weights, schedule resumed at
their step; "init-from" = its parameters with a fresh optimiser). A phase passes on its checkpoint of lowest
val loss ("best"): minutes after that step were spent but did not improve what it passed on:

{phases_table}

## Measured on the test split ({seqs} clips, {frames} frames), offline, MC dropout M={mc}

MPJAE in degrees (geo: geodesic angle per joint; comp: mean absolute exp-map component, see
`docs/interpretation.md`); coverage is the fraction of errors within 1 sigma after sigma-scaling
(scale {scale:.3f}, fitted on {val_clips} val clips), and before it.

| distal (geo) | tracking (geo) | other (geo) | distal (comp) | tracking (comp) | other (comp) | 1σ coverage | 1σ coverage unscaled | ECE |
|---|---|---|---|---|---|---|---|---|
{row}

{set_section}Stored calibration (calibration.json, applied by `predict`, `demo` and the Python API): the input-novelty
term of `imupose.inference.novelty`, sigma x {nov_scale:.3f} x max(d, 1)^{alpha:.2f}, with d the input's distance from
the same {val_clips} val clips. {alpha_how}
On this test split (median d {nov_d:.2f}) it gives 1σ coverage {nov_cov:.3f} (ECE {nov_ece:.3f}); on motion types
never trained on, d and with it sigma grow (experiment 6 in `experiments/README.md`).
How the shipped models stand against the project's accuracy and calibration targets, and what was tried
where they fall short: `docs/model_quality.md`.

Half precision: fp16 minus fp32 weights, dropout off, MPJAE (geo) distal {d_distal:+.3f}, tracking
{d_tracking:+.3f}, other {d_other:+.3f} degrees. All numbers: `test_metrics.json` next to this file.

## Sigma floor for missing sensors

`calibration.json` holds `joint_angle_std` (15 joints x 3 exp-map components, radians): the standard deviation of
each predicted joint's local axis-angle over the bank's train split ({train_clips:,} clips), measured with
`imupose.data.stats.joint_angle_std` and stored with `checkpoint.save_joint_angle_std`. `imupose predict` (files
and `--stream`) gives joints without a sensor at least this sigma.
"""


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
