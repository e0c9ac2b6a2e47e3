"""Offline smoothing (issue 18, lever 5): MPJAE, jerk and stored coverage with and without the RTS smoother.

Predicts the first --clips clips of a bank's test split once (offline, MC M=--mc, the model's stored calibration:
the sigma `imupose predict` outputs), then scores them raw and smoothed (`evaluate.smooth_sequences`) for each
--psd (the smoother's acceleration spectral density, rad^2/s^3). Jerk is reported at the bank's rate and at
30 Hz (every other frame of a 60 Hz bank), for the prediction and the truth. Writes --out (JSON).

    python experiments/smoothing.py --bank runs/bank-ds2 --checkpoint paper6 --clips 20 --mc 20 \
        --psd 5,20,80 --out runs/exp/smoothing.json
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from imupose.apps import hugepages
from imupose.data import pipeline, subsets
from imupose.evaluation import evaluate, metrics
from imupose.inference import loading


def _jerk30(seqs: evaluate.Sequences, fps: float) -> tuple[float, float]:
    """Frame-weighted jerk (deg/s^3 of exp-map components) of prediction and truth at 30 Hz."""
    step = max(int(round(fps / 30.0)), 1)
    w, jp, jt = [], [], []
    for m, y in zip(seqs.mean, seqs.y):
        m, y = m[::step], y[::step]
        w.append(max(len(m) - 3, 0))
        jp.append(metrics.jerk(m, fps / step))
        jt.append(metrics.jerk(y, fps / step))
    w = np.asarray(w, np.float64)
    return float(np.dot(w, jp) / max(w.sum(), 1)), float(np.dot(w, jt) / max(w.sum(), 1))


def score(seqs: evaluate.Sequences, model, fps: float) -> dict:
    res = evaluate.compute_metrics(seqs, output_kind="expmap", fps=fps, sigma_scale=1.0)
    st = evaluate.stored_metrics(seqs, model)
    j30, j30_truth = _jerk30(seqs, fps)
    return {"mpjae_deg": res["mpjae_deg"], "mpjae_component_deg": res["mpjae_component_deg"],
            "jerk": res["jerk"], "jerk_truth": res["jerk_truth"], "jerk_30hz": j30, "jerk_truth_30hz": j30_truth,
            "stored_coverage_1sigma": st["coverage_1sigma"], "stored_ece": st["ece"],
            "stored_sigma_mean_deg": st["sigma_mean_deg"], "frames": res["frames"], "sequences": res["sequences"]}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True)
    p.add_argument("--checkpoint", default="paper6")
    p.add_argument("--clips", type=int, default=20, help="first N clips of the test split (spread over it)")
    p.add_argument("--mc", type=int, default=20)
    p.add_argument("--psd", default="20", help="comma-separated accel_psd values to try")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    model = loading.load_model(a.checkpoint)
    bank = subsets.limit(pipeline.open_bank(a.bank), a.clips, splits=("test",))
    _, seqs = evaluate.evaluate_model(model, bank, "test", mc_samples=a.mc, fit_scale=False, seed=a.seed)
    fps = float(bank.fps)
    out = {"checkpoint": str(a.checkpoint), "bank": a.bank, "clips": a.clips, "mc_samples": a.mc, "fps": fps,
           "raw": score(seqs, model, fps), "smoothed": {}}
    out["smoothed_prior_sigma"] = {}
    for psd in (float(v) for v in a.psd.split(",")):
        sm = evaluate.smooth_sequences(seqs, model, fps, psd)
        out["smoothed"][f"{psd:g}"] = score(sm, model, fps)
        # The smoothed pose with the unsmoothed sigma (for the calibration of the posterior sigma).
        out["smoothed_prior_sigma"][f"{psd:g}"] = score(sm._replace(sigma=seqs.sigma), model, fps)
    text = json.dumps(out, indent=2, sort_keys=True)
    if a.out:
        pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(a.out).write_text(text)
    print(text)
    return out


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
