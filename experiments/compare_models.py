"""Models side by side on the test split of each Bandai set of a bank, with the sigma users get.

Each model (a shipped name, exported weights or a training workdir) is evaluated offline with MC dropout on the
bank's test clips (one prediction), reported for each set's clips (`evaluate.per_dataset_metrics`: ds2 and ds1
apart) and for all of them, with its stored
calibration (`--sigma-calibration stored`: sigma as `imupose predict` outputs it, no val pass); a model trained
at another rate than the bank's gets its inputs converted to its rate and its outputs back
(`evaluate.evaluate_model`). Geodesic MPJAE first, the exp-map component error second, stored 1-sigma
coverage, and jerk of prediction and truth.

    python experiments/compare_models.py --bank runs/bank-both30 --models paper6 runs/new/export \\
        --workdir runs/exp/compare
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax

from imupose.apps import hugepages
from imupose.core import fileio
from imupose.data import pipeline as data
from imupose.evaluation import evaluate
from imupose.inference import loading

SET_LABELS = {"dataset-2": "ds2", "dataset-1": "ds1"}


def compare(bank, models: list[str], mc: int = 20, seed: int = 0, precision: str | None = None) -> list[dict]:
    """One offline prediction of the test split per model; rows for each Bandai set's clips and, when the bank
    holds several sets, for all of them (`evaluate.per_dataset_metrics`), with the stored calibration."""
    rows = []
    for name in models:
        m = loading.load_model(name, precision=precision)
        t0 = time.perf_counter()
        res, seqs = evaluate.evaluate_model(m, bank, "test", mc_samples=mc, seed=seed, fit_scale=False)
        seconds = time.perf_counter() - t0
        per_set = evaluate.per_dataset_metrics(seqs, m, output_kind=m.config.data.output_kind, fps=float(bank.fps))
        views = [(SET_LABELS.get(d, d), r) for d, r in per_set.items()]
        if len(views) != 1:
            views.append(("all", res))
        for label, r in views:
            st = r["stored"]
            rows.append({"model": name, "test": label, "clips": r["sequences"], "frames": r["frames"],
                         "mpjae_deg": r["mpjae_deg"], "mpjae_component_deg": r["mpjae_component_deg"],
                         "coverage_1sigma_stored": st["coverage_1sigma"], "sigma_mean_deg_stored": st["sigma_mean_deg"],
                         "jerk": r["jerk"], "jerk_truth": r["jerk_truth"], "model_fps": m.config.data.fps,
                         "predict_seconds": seconds})
            print(format_row(rows[-1]), flush=True)
    return rows


def format_row(r: dict) -> str:
    g, c = r["mpjae_deg"], r["mpjae_component_deg"]
    return (f"| {r['model']} | {r['test']} ({r['clips']} clips) | {g['distal']:.2f} / {g['tracking']:.2f} / "
            f"{g['other']:.2f} | {c['distal']:.2f} / {c['tracking']:.2f} / {c['other']:.2f} | "
            f"{r['coverage_1sigma_stored']:.3f} | {r['jerk']:.4g} / {r['jerk_truth']:.4g} |")


HEADER = ("| model | test clips | MPJAE geodesic, deg (distal / tracking / other) | exp-map component | "
          "1σ coverage, stored | jerk pred / truth (deg/s^3) |\n|---|---|---|---|---|---|")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bank", required=True, help="motion bank (its test split)")
    ap.add_argument("--models", nargs="+", required=True, help="shipped names, weight folders or workdirs")
    ap.add_argument("--mc", type=int, default=20, help="MC-dropout samples (default 20)")
    ap.add_argument("--seed", type=int, default=0, help="dropout seed (default 0)")
    ap.add_argument("--precision", default=None, choices=["float32", "bfloat16"], help="inference matmuls")
    ap.add_argument("--workdir", required=True, help="writes compare.json and compare.md here")
    a = ap.parse_args(argv)
    bank = data.open_bank(a.bank)
    print(HEADER, flush=True)
    rows = compare(bank, a.models, a.mc, a.seed, a.precision)
    out = pathlib.Path(a.workdir)
    out.mkdir(parents=True, exist_ok=True)
    fileio.write_text_atomic(out / "compare.json", fileio.dumps_json(
        {"bank": a.bank, "mc": a.mc, "seed": a.seed, "rows": rows, "devices": [str(d) for d in jax.devices()]},
        indent=1))
    fileio.write_text_atomic(out / "compare.md", HEADER + "\n" + "\n".join(format_row(r) for r in rows) + "\n")
    return rows


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
