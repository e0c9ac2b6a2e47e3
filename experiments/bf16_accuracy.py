"""bfloat16 matmuls (float32 accumulation) against float32: does training with them cost accuracy?

Trains --config twice with the same seed, data order and budget, once with `model.matmul_dtype=float32` and
once with `bfloat16` (the train step `imupose bench` times as `train_step_bf16_s`), and evaluates each with
its own matmul dtype on the test split (offline, MC M = --mc, and dropout off). Issue 8 asks for the bf16
model's MPJAE within 0.1 degree of the float32 one's. The float32 model is the one table 1 trains with the
same settings (shared through --models-dir).

    python experiments/bf16_accuracy.py --bank runs/bank-ds2 --workdir runs/exp/bf16 --budget 800steps \
        --models-dir runs/exp/models --max-clips 60 --set model.hidden=128 --set model.dense=128
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common

from imupose.apps import hugepages
from imupose.evaluation import evaluate


def main(argv=None) -> dict:
    p = common.parser(__doc__, models=False)
    p.add_argument("--config", default="paper6")
    a = p.parse_args(argv)
    bank = common.open_bank(a)
    out, rows, mpjae = {}, [], {}
    for dtype in ("float32", "bfloat16"):
        extra = [] if dtype == "float32" else ["model.matmul_dtype=bfloat16"]  # float32 is the default
        info = common.train_model(common.make_config(a.config, a, bank, extra=extra), bank, a)
        loaded = common.load(info)
        out[dtype] = {"train": info}
        for label, m in ((f"MC M={a.mc}", a.mc), ("dropout off", 1)):
            res, _ = evaluate.evaluate_model(loaded, bank, "test", mc_samples=m, seed=a.seed)
            out[dtype][label] = common.brief(res)
            mpjae[dtype, label] = res["mpjae_deg"]
            rows.append([dtype, label, *common.mpjae_cells(res), res["coverage_1sigma"], info["train_seconds"] / 60])
    deltas = {label: {g: mpjae["bfloat16", label][g] - mpjae["float32", label][g] for g in ("distal", "tracking",
                                                                                            "other", "all")}
              for label in (f"MC M={a.mc}", "dropout off")}
    table = common.md_table(["matmul dtype", "prediction", *common.MPJAE_HEADERS, "1σ coverage (scaled)",
                             "train min"], rows)
    d = deltas[f"MC M={a.mc}"]
    table += (f"\n\nbfloat16 minus float32, MPJAE (geo) with MC M={a.mc}: distal {d['distal']:+.3f}, tracking "
              f"{d['tracking']:+.3f}, other {d['other']:+.3f} deg (target: within 0.1). Train minutes depend on "
              "the machine's load at the time.")
    common.write_results(a, "bf16_accuracy", {"bank": common.bank_info(bank, a), "models": out,
                                              "bf16_minus_fp32_deg": deltas}, table)
    return out


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
