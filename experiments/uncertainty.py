"""Uncertainty study: coverage, ECE, Spearman, AUSE before and after sigma-scaling, on the test split.

The sigma scale is fitted on val (`metrics.fit_sigma_scale`); the table also splits the dropout-off
(aleatoric only, M = 1) and MC-dropout (M = --mc) predictions. Writes the evaluation PNGs (sigma bands,
reliability, sigma vs error, per-joint error) into WORKDIR/plots and reliability_before_after.png.

    python experiments/uncertainty.py --bank runs/bank-ds2 --workdir runs/exp/uncertainty --checkpoint paper6
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common

from imupose.apps import hugepages
from imupose.evaluation import evaluate, metrics

KEYS = ("coverage_1sigma", "coverage_2sigma", "ece", "nll", "spearman_sigma_error", "ause")


def main(argv=None) -> dict:
    p = common.parser(__doc__)
    p.add_argument("--config", default="paper6")
    a = p.parse_args(argv)
    bank = common.open_bank(a)
    loaded, info = common.model_for(a.config, a, bank)
    wd = pathlib.Path(a.workdir)
    out, rows, curves = {}, [], []
    for label, m in ((f"MC dropout M={a.mc}", a.mc), ("dropout off (M=1)", 1)):
        plots = wd / "plots" if m == a.mc else None
        res, seqs = evaluate.evaluate_model(loaded, bank, "test", mc_samples=m, seed=a.seed, plots=plots, novelty=True)
        out[label] = common.brief(res)
        nov = res["novelty"]
        for when, u, s in (("before", res["unscaled"], 1.0), ("after", res, res["sigma_scale"]),
                           (f"after, with novelty (α {nov['alpha']:.2f})", nov, nov["scale"])):
            rows.append([label, when, s, *(u[k] for k in KEYS)])
        if m == a.mc:
            err, sigma = evaluate.sequence_errors(seqs)
            for when, s in (("before", 1.0), (f"after (×{res['sigma_scale']:.2f})", res["sigma_scale"])):
                lv, obs = metrics.reliability(err, s * sigma)
                curves.append((f"{when} sigma-scaling", lv, obs))
    png = common.plot_curves(curves, wd / "reliability_before_after.png", xlabel="nominal coverage",
                             ylabel="observed coverage", title="reliability, test split", diagonal=True)
    table = common.md_table(["prediction", "sigma-scaling", "scale", "1σ cov", "2σ cov", "ECE", "NLL",
                             "Spearman", "AUSE (deg)"], rows)
    table += ("\n\nIdeal: 1σ coverage 0.683, 2σ 0.954, ECE 0. Sigma scale fitted on val; \"with novelty\": the "
              "input-novelty calibration (`imupose.inference.novelty`, sigma x s x max(d, 1)^α) fitted on the same val clips.")
    common.write_results(a, "uncertainty", {"bank": common.bank_info(bank, a), "model": info, "results": out,
                                            "reliability_plot": str(png)}, table)
    return out


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
