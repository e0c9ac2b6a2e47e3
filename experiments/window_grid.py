"""Window grid (paper Fig. 6): online MPJAE and jerk over past / future window sizes, as heat maps.

Online mode predicts frame t from the window [t - past, t + future] (`infer.predict_online`); each cell
runs the whole test split (MC M = --mc, default 4 here: online inference costs one window per frame).
The offline (whole-clip) result is the reference row of the table. Writes window_grid.png.

    python experiments/window_grid.py --bank runs/bank-ds2 --workdir runs/exp/window --checkpoint paper6 \
        --past 10,30,60,130 --future 0,10,30 --max-clips 40
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common

from imupose.apps import hugepages
from imupose.evaluation import evaluate


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def main(argv=None) -> dict:
    p = common.parser(__doc__)
    p.set_defaults(mc=4)
    p.add_argument("--config", default="paper6")
    p.add_argument("--past", default="10,30,60,130", help="past window sizes (frames)")
    p.add_argument("--future", default="0,10,30", help="future window sizes (frames)")
    a = p.parse_args(argv)
    bank = common.open_bank(a)
    loaded, info = common.model_for(a.config, a, bank)
    past, future = _ints(a.past), _ints(a.future)
    err = np.zeros((len(past), len(future)))
    distal = np.zeros_like(err)
    jerk = np.zeros_like(err)
    cells, rows = {}, []
    for i, pa in enumerate(past):
        for j, fu in enumerate(future):
            res, _ = evaluate.evaluate_model(loaded, bank, "test", mode="online", window=(pa, fu), mc_samples=a.mc,
                                            seed=a.seed, fit_scale=False)
            err[i, j], distal[i, j], jerk[i, j] = res["mpjae_deg"]["all"], res["mpjae_deg"]["distal"], res["jerk"]
            cells[f"{pa},{fu}"] = common.brief(res)
            rows.append([pa, fu, res["mpjae_deg"]["all"], *common.mpjae_cells(res)[:3], res["jerk"],
                         res["predict_seconds"]])
    off, _ = evaluate.evaluate_model(loaded, bank, "test", mc_samples=a.mc, seed=a.seed, fit_scale=False)
    rows.append(["offline", "offline", off["mpjae_deg"]["all"], *common.mpjae_cells(off)[:3], off["jerk"],
                 off["predict_seconds"]])
    png = common.plot_heatmaps(
        [("MPJAE all (deg)", err), ("MPJAE distal (deg)", distal), ("jerk (deg/s³)", jerk)], future, past,
        pathlib.Path(a.workdir) / "window_grid.png", xlabel="future frames", ylabel="past frames")
    table = common.md_table(["past", "future", "MPJAE all", "distal", "tracking", "other", "jerk (deg/s³)",
                             "predict s"], rows)
    table += f"\n\nTruth jerk: {off['jerk_truth']:.4g} deg/s³. Heat map: {png.name}."
    common.write_results(a, "window_grid", {
        "bank": common.bank_info(bank, a), "model": info, "past": past, "future": future,
        "mpjae_all_deg": err.tolist(), "mpjae_distal_deg": distal.tolist(), "jerk": jerk.tolist(),
        "cells": cells, "offline": common.brief(off), "plot": str(png)}, table)
    return cells


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
