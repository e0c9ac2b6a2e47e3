"""Table 4 analogue: paper6 vs pitchroll3 with and without simulated magnetic interference at test time.

Both configs are trained with the same --budget (clean inputs unless --set adds augmentation), then
evaluated offline (MC M = --mc) on the test split with `perturb="none"` and `perturb="magnetic"`
(`augment.magnetic_interference`: heading disturbances of the sensors). pitchroll3 drops the
magnetometer-dependent yaw, so it should lose less under interference.

    python experiments/table4_magnetic.py --bank runs/bank-ds2 --workdir runs/exp/table4 --budget 60m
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
    p.add_argument("--configs", default="paper6,pitchroll3")
    a = p.parse_args(argv)
    bank = common.open_bank(a)
    rows, out = [], {}
    for name in a.configs.split(","):
        info = common.train_model(common.make_config(name, a, bank), bank, a)
        loaded = common.load(info)
        out[name] = {"train": info}
        for perturb in ("none", "magnetic"):
            res, _ = evaluate.evaluate_model(loaded, bank, "test", mc_samples=a.mc, perturb=perturb, seed=a.seed)
            out[name][perturb] = common.brief(res)
            rows.append([name, perturb, *common.mpjae_cells(res), res["coverage_1sigma"]])
    table = common.md_table(["config", "perturb", *common.MPJAE_HEADERS, "1σ coverage"], rows)
    common.write_results(a, "table4_magnetic", {"bank": common.bank_info(bank, a), "models": out}, table)
    return out


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
