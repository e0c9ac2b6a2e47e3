"""Table 1 analogue: input encodings paper6 / zhou6 / pitchroll3 / pitchroll3_rate / dip9acc on the test split.

Each config is trained with the same --budget on the bank's train split, then evaluated offline with MC
dropout (M = --mc, default 20) on the test split; MPJAE distal / tracking / other both as the geodesic
joint angle and as the mean exp-map component error (docs/interpretation.md), plus calibration.

    python experiments/table1.py --bank runs/bank-ds2 --workdir runs/exp/table1 --budget 60m
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common

from imupose.apps import hugepages
from imupose.evaluation import evaluate

CONFIGS = ("paper6", "zhou6", "pitchroll3", "pitchroll3_rate", "dip9acc")


def main(argv=None) -> dict:
    p = common.parser(__doc__, models=False)
    p.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated config names")
    a = p.parse_args(argv)
    bank = common.open_bank(a)
    rows, out = [], {}
    for name in a.configs.split(","):
        info = common.train_model(common.make_config(name, a, bank), bank, a)
        res, _ = evaluate.evaluate_model(common.load(info), bank, "test", mc_samples=a.mc, seed=a.seed)
        out[name] = {"train": info, "test": common.brief(res)}
        rows.append([name, *common.mpjae_cells(res), res["coverage_1sigma"], info["train_seconds"] / 60])
    table = common.md_table(["config", *common.MPJAE_HEADERS, "1σ coverage (scaled)", "train min"], rows)
    common.write_results(a, "table1", {"bank": common.bank_info(bank, a), "models": out}, table)
    return out


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
