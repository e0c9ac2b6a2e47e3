"""Shared plumbing of the experiment scripts: arguments, budgets, cached training, results files, plots.

Everything that computes something lives in the library (`imupose.training.train`, `imupose.evaluation.evaluate`,
`imupose.data.subsets`, `imupose.simulation.perturb`, `imupose.evaluation.metrics`); this file only wires it up.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import pathlib
import re
import sys
import time

import numpy as np

from imupose.training import checkpoint, train
from imupose.inference import loading
from imupose.core import configs
from imupose.data import pipeline as data, subsets
from imupose.evaluation import studies

BUDGET_HELP = ("training budget per model: minutes ('30m', '1.5h') or optimizer steps ('500', '500steps'); "
               "stated in the results")


def parser(description: str, *, models: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True, help="motion bank directory (`imupose prepare ... --out BANK`)")
    p.add_argument("--workdir", required=True, help="results go here (results.json, table.md, PNGs)")
    p.add_argument("--budget", default="30m", help=BUDGET_HELP)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for every trained model (repeatable), e.g. model.hidden=256")
    p.add_argument("--models-dir", default=None,
                   help="where trained models are cached (default WORKDIR/models); scripts that train the same "
                        "config on the same bank with the same budget and overrides share a model")
    p.add_argument("--mc", type=int, default=20, help="MC-dropout samples M at evaluation (default 20)")
    p.add_argument("--max-clips", type=int, default=None,
                   help="evaluate (and validate) on at most this many clips per split (quick CPU runs)")
    p.add_argument("--seed", type=int, default=0, help="training and evaluation seed")
    if models:
        p.add_argument("--checkpoint", default=None,
                       help="evaluate this trained model (workdir or shipped name) instead of training one")
    return p


def parse_budget(text: str) -> tuple[list[str], dict]:
    """'30m' / '2h' / '45s' -> a wall-clock limit; '500' / '500steps' -> a step limit."""
    t = str(text).strip().lower()
    m = re.fullmatch(r"([0-9]*\.?[0-9]+)\s*(h|m|min|s|steps?)?", t)
    if not m or float(m.group(1)) <= 0:
        raise SystemExit(f"--budget: expected e.g. 30m, 2h or 500steps, got {text!r}")
    v, unit = float(m.group(1)), m.group(2) or "steps"
    if unit.startswith("step"):
        return [f"train.max_steps={int(v)}", "train.max_minutes=0.0"], {"steps": int(v)}
    minutes = v * {"h": 60.0, "m": 1.0, "min": 1.0, "s": 1.0 / 60.0}[unit]
    return ["train.max_steps=0", f"train.max_minutes={minutes}"], {"minutes": minutes}


def open_bank(args):
    """The bank, with val/test cut to --max-clips when given (training always sees the whole train split)."""
    bank = data.open_bank(args.bank)
    if args.max_clips:
        return subsets.limit(bank, args.max_clips, splits=("val", "test"))
    return bank


def bank_info(bank, args) -> dict:
    base = getattr(bank, "base", bank)
    src = sorted({float(s.get("source_fps") or 0) for s in getattr(base, "meta", {}).get("sequences", [])})
    return {"path": str(args.bank), "fps": float(bank.fps), "source_fps": src,
            "split_sizes": {s: len(bank.split(s)) for s in ("train", "val", "test")},
            "view": getattr(bank, "description", "") or "whole bank"}


def make_config(name: str, args, bank, extra=()) -> configs.Config:
    """A named config at the bank's frame rate with the budget, --set and `extra` overrides."""
    limits, _ = parse_budget(args.budget)
    over = [f"data.fps={float(bank.fps)}", "train.max_epochs=1000000", f"train.seed={args.seed}",
            *limits, *args.set, *extra]
    return configs.get_config(name, over)


def _fingerprint(cfg: configs.Config, bank, init_from) -> str:
    desc = {"config": configs.to_dict(cfg), "fps": float(bank.fps),
            "splits": {s: bank.split(s) for s in ("train", "val")},
            "names": [bank.names[i] for i in bank.split("train")[:50]], "init_from": str(init_from or "")}
    return hashlib.sha256(json.dumps(desc, sort_keys=True, default=str).encode()).hexdigest()[:10]


def budget_label(train_cfg) -> str:
    """The budget a train config runs to, as --budget spells it ("60m", "800steps"; "none" without limits)."""
    if train_cfg.max_minutes:
        return f"{train_cfg.max_minutes:g}m"
    return f"{train_cfg.max_steps}steps" if train_cfg.max_steps else "none"


def train_model(cfg: configs.Config, bank, args, *, tag: str | None = None, init_from=None) -> dict:
    """Trains (or reuses, or resumes) one model; returns {workdir, train_seconds, steps, ...}.

    The model directory is MODELS_DIR/TAG-HASH, the hash over the config (budget included), the bank's
    train/val clips and `init_from`, so equal requests share one model and different ones never mix.
    """
    root = pathlib.Path(args.models_dir or pathlib.Path(args.workdir) / "models")
    wd = root / f"{tag or cfg.name}-{_fingerprint(cfg, bank, init_from)}"
    done = wd / "train_result.json"
    if done.is_file():
        info = json.loads(done.read_text())
        info["reused"] = True
        return info
    budget = budget_label(cfg.train)
    say(f"training {tag or cfg.name} ({budget}) in {wd}")
    t0 = time.perf_counter()
    res = train.train_and_evaluate(cfg, wd, data.DataSource(cfg, bank), init_from=init_from)
    info = {"workdir": str(wd), "config": cfg.name, "train_seconds": time.perf_counter() - t0,
            "steps": int(res["steps"]), "best_step": res["best_step"], "stop_reason": res["stop_reason"],
            "best_val_loss": checkpoint.finite_or_big(res["best_val_loss"]), "budget": budget,
            "init_from": str(init_from) if init_from else None, "hidden": cfg.model.hidden}
    done.write_text(json.dumps(info, indent=2, sort_keys=True))
    info["reused"] = False
    return info


def cross_content_alpha(args, bank, families: str, tag: str) -> dict:
    """Cross-content novelty exponent for --config: per content family (a content or its prefix, e.g.
    "wave"; comma-separated), a model trained on `bank` without it (TAG-no-FAMILY) is scored on the family's
    clips (`studies.transfer_alpha`). Returns {"alpha": the mean, "families": {family: details}}."""
    out = {}
    for fam in [f.strip() for f in families.split(",") if f.strip()]:
        names = subsets.family(bank, fam)
        sub = subsets.exclude_contents(bank, names)
        info = train_model(make_config(args.config, args, sub), sub, args, tag=f"{tag}-no-{fam}")
        clips = subsets.content_clips(bank, names, args.max_clips)
        out[fam] = {"contents": names, "model": info,
                    **studies.transfer_alpha(load(info), sub, clips, mc_samples=args.mc, seed=args.seed)}
        say(f"cross-content alpha without {fam}: {out[fam]['alpha']:.2f}")
    return {"alpha": float(np.mean([f["alpha"] for f in out.values()])), "families": out}


def load(info_or_path):
    path = info_or_path["workdir"] if isinstance(info_or_path, dict) else info_or_path
    return loading.load_model(path)


def model_for(name: str, args, bank, extra=()) -> tuple[object, dict]:
    """--checkpoint if given, else a model of config `name` trained with the budget: (LoadedModel, info)."""
    if getattr(args, "checkpoint", None):
        return loading.load_model(args.checkpoint), {"checkpoint": str(args.checkpoint), "trained_here": False}
    info = train_model(make_config(name, args, bank, extra), bank, args)
    return load(info), {**info, "trained_here": True}


def say(msg: str) -> None:
    print(f"[experiments] {msg}", file=sys.stderr, flush=True)


def _clean(obj):
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(float(obj)) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def write_results(args, experiment: str, results: dict, table: str) -> pathlib.Path:
    """WORKDIR/results.json (with the command's settings) and WORKDIR/table.md; prints the table."""
    out = pathlib.Path(args.workdir)
    out.mkdir(parents=True, exist_ok=True)
    _, budget = parse_budget(args.budget)
    given = getattr(args, "checkpoint", None)
    if given:
        status, trained = "given model", f"model {given} (not trained here)"
    else:
        small = budget.get("steps", 0) < 2000 and budget.get("minutes", 0) < 20
        status = "not a real budget" if small else "run"
        trained = f"budget {args.budget} per model, overrides {args.set or 'none'}"
    payload = {"experiment": experiment, "budget": args.budget, "budget_parsed": budget, "overrides": args.set,
               "mc_samples": args.mc, "max_clips": args.max_clips, "seed": args.seed, "status": status, **results}
    (out / "results.json").write_text(json.dumps(_clean(payload), indent=2, sort_keys=True))
    header = f"<!-- {experiment}: {trained}, MC M={args.mc}, max clips {args.max_clips or 'all'} -->\n"
    (out / "table.md").write_text(header + table + "\n")
    print(table)
    return out / "results.json"


def md_table(headers, rows) -> str:
    def fmt(v):
        if isinstance(v, float):
            return "n/a" if not math.isfinite(v) else f"{v:.2f}" if abs(v) >= 0.01 or v == 0 else f"{v:.2g}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def mpjae_cells(res: dict) -> list:
    """distal / tracking / other, geodesic then exp-map component (degrees)."""
    g, c = res["mpjae_deg"], res["mpjae_component_deg"]
    return [g["distal"], g["tracking"], g["other"], c["distal"], c["tracking"], c["other"]]


MPJAE_HEADERS = ["distal (geo)", "tracking (geo)", "other (geo)", "distal (comp)", "tracking (comp)",
                 "other (comp)"]


def brief(res: dict) -> dict:
    """The headline numbers of a `evaluate.evaluate_model` result (JSON-sized)."""
    keep = ("mpjae_deg", "mpjae_component_deg", "global_angle_deg", "sip_deg", "jerk", "jerk_truth",
            "coverage_1sigma", "coverage_2sigma", "nll", "ece", "spearman_sigma_error", "ause", "unscaled",
            "sigma_mean_deg", "sigma_unscaled_mean_deg", "sigma_epistemic_mean_deg", "sigma_aleatoric_mean_deg",
            "sigma_scale", "sigma_scale_source", "frames", "sequences", "fps", "perturb", "mode", "window",
            "mc_samples", "ensemble_size", "predict_seconds", "plots", "posture_split", "stored")
    out = {k: res[k] for k in keep if k in res}
    for key in ("novelty", "novelty_cross"):
        if key in res:
            out[key] = {k: v for k, v in res[key].items() if k != "model"}
    return out


# ----------------------------------------------------------------------------- plots (matplotlib, Agg)


def _figure(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plot_heatmaps(panels, xlabels, ylabels, path, *, xlabel: str, ylabel: str) -> pathlib.Path:
    """Side-by-side annotated heat maps; panels = [(title, (len(ylabels), len(xlabels)) array), ...]."""
    fig = _figure((4.2 * len(panels), 3.6))
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (title, grid) in zip(axes, panels):
        g = np.asarray(grid, np.float64)
        im = ax.imshow(g, origin="lower", cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(xlabels)), [str(v) for v in xlabels])
        ax.set_yticks(range(len(ylabels)), [str(v) for v in ylabels])
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        for i in range(g.shape[0]):
            for j in range(g.shape[1]):
                ax.text(j, i, f"{g[i, j]:.3g}", ha="center", va="center", fontsize=7, color="white")
        fig.colorbar(im, ax=ax, shrink=0.8)
    p = pathlib.Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    return p


def plot_curves(curves, path, *, xlabel: str, ylabel: str, title: str = "", diagonal: bool = False) -> pathlib.Path:
    """Line plot of [(label, x, y), ...] (e.g. reliability before/after sigma-scaling)."""
    fig = _figure((4.8, 4.4))
    ax = fig.subplots()
    if diagonal:
        ax.plot([0, 1], [0, 1], color="gray", linestyle="--", label="ideal")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
    for label, x, y in curves:
        ax.plot(x, y, marker="o", markersize=3, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    p = pathlib.Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    return p


def plot_bars(groups, series, path, *, ylabel: str, title: str = "") -> pathlib.Path:
    """Grouped bars: groups = x labels, series = [(label, values per group), ...]."""
    fig = _figure((max(5.0, 1.2 * len(groups) + 2), 4))
    ax = fig.subplots()
    w = 0.8 / max(len(series), 1)
    x = np.arange(len(groups))
    for k, (label, vals) in enumerate(series):
        ax.bar(x + (k - (len(series) - 1) / 2) * w, vals, width=w, label=label)
    ax.set_xticks(x, groups, fontsize=8)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    p = pathlib.Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    return p
