"""The paper's case against accelerations: dip9acc vs paper6 when the body at test time differs from training.

Both configs train with --budget on the bank's train split (SMPL neutral bones, nominal sensor placement).
Test clips are then re-synthesised on other bodies (`data.make_eval_batches(body=perturb.BodyPerturbation.of(...))`: bone lengths with relative
std --bone-std, forearm / lower-leg sensors slid along their bone by up to --placement of its length, head
and pelvis sensors moved by up to 0.1 x --placement m), in-domain motion. Orientations do not change with
either, accelerations do. The sigma scale is fitted on the nominal val split (calibrated on the training body).

    python experiments/accel_robustness.py --bank runs/bank-ds2 --workdir runs/exp/accel --budget 60m
"""

from __future__ import annotations

import functools
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common

from imupose.apps import hugepages
from imupose.data import pipeline as data
from imupose.simulation import perturb
from imupose.evaluation import evaluate


def main(argv=None) -> dict:
    p = common.parser(__doc__, models=False)
    p.add_argument("--configs", default="dip9acc,paper6")
    p.add_argument("--bone-std", type=float, default=0.1, help="relative std of bone lengths at test time")
    p.add_argument("--placement", type=float, default=0.25, help="sensor slide along the bone (fraction)")
    a = p.parse_args(argv)
    bank = common.open_bank(a)
    conditions = {"nominal": (0.0, 0.0), "bone lengths": (a.bone_std, 0.0), "sensor placement": (0.0, a.placement),
                  "both": (a.bone_std, a.placement)}
    rows, out = [], {}
    for name in a.configs.split(","):
        info = common.train_model(common.make_config(name, a, bank), bank, a)
        loaded = common.load(info)
        out[name] = {"train": info}
        scale = None
        for cond, (bone, place) in conditions.items():
            pairs = functools.partial(_pairs, bone_std=bone, placement=place, seed=a.seed)
            res, _ = evaluate.evaluate_model(loaded, bank, "test", mc_samples=a.mc, seed=a.seed, pairs_fn=pairs,
                                            sigma_scale=scale)
            scale = res["sigma_scale"]  # fitted on the nominal val split, kept for the perturbed bodies
            out[name][cond] = common.brief(res)
            rows.append([name, cond, *common.mpjae_cells(res), res["coverage_1sigma"]])
    table = common.md_table(["config", "test body", *common.MPJAE_HEADERS, "1σ coverage"], rows)
    table += f"\n\nBone-length std {a.bone_std:g}, sensor placement jitter {a.placement:g} (see the script's docstring)."
    common.write_results(a, "accel_robustness", {"bank": common.bank_info(bank, a), "conditions": conditions,
                                                 "models": out}, table)
    return out


def _pairs(cfg, bank, split, *, bone_std, placement, seed):
    return data.make_eval_batches(cfg, bank, split, body=perturb.BodyPerturbation.of(bone_std, placement), seed=seed)


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
