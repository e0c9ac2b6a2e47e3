"""Table 3 analogue: one model trained at the bank's rate (60 Hz) evaluated at 60 / 30 / 15 / 6 Hz.

Inputs and truth are resampled (slerp) to each rate before inference (`data.make_eval_batches(fps=F)`);
the sigma scale is fitted on val at the same rate. Bandai ds2 is captured at 30 fps, so a 60 Hz bank
is itself interpolated: rows above the capture rate are marked "interpolated".

    python experiments/table3_fps.py --bank runs/bank-ds2 --workdir runs/exp/table3 --budget 60m
    python experiments/table3_fps.py --bank runs/bank-ds2 --workdir runs/exp/table3 --checkpoint paper6
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common

from imupose.apps import hugepages
from imupose.evaluation import evaluate


def main(argv=None) -> dict:
    p = common.parser(__doc__)
    p.add_argument("--config", default="paper6")
    p.add_argument("--rates", default="60,30,15,6", help="comma-separated evaluation rates (Hz)")
    a = p.parse_args(argv)
    bank = common.open_bank(a)
    loaded, info = common.model_for(a.config, a, bank)
    binfo = common.bank_info(bank, a)
    capture = max(binfo["source_fps"]) if binfo["source_fps"] else float(bank.fps)
    rows, out = [], {}
    for f in (float(r) for r in a.rates.split(",")):
        res, _ = evaluate.evaluate_model(loaded, bank, "test", mc_samples=a.mc, fps=f, seed=a.seed)
        note = "interpolated" if f > capture + 1e-6 else ("capture rate" if abs(f - capture) < 1e-6 else "")
        out[f"{f:g}"] = {**common.brief(res), "note": note}
        rows.append([f"{f:g}", note, *common.mpjae_cells(res), res["coverage_1sigma"], res["jerk"]])
    table = common.md_table(["Hz", "note", *common.MPJAE_HEADERS, "1σ coverage", "jerk (deg/s³)"], rows)
    table += (f"\n\nModel trained at {loaded.config.data.fps:g} Hz; clips captured at {capture:g} fps "
              "(rows above that rate are interpolated).")
    common.write_results(a, "table3_fps", {"bank": binfo, "model": info, "train_fps": loaded.config.data.fps,
                                           "capture_fps": capture, "rates": out}, table)
    return out


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
