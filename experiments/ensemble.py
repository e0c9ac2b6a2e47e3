"""Deep ensemble of K smaller models vs MC dropout: accuracy, calibration in-domain and off-domain, cost.

All models train on the seen contents of experiment 6 (`subsets.hold_out`: --content held out, same seed),
each with --budget: one --config model evaluated with MC dropout (M = --mc), and K members (--member-set
overrides, default hidden/dense 256, seeds seed+1..seed+K), evaluated deterministically and combined as a
mixture (`evaluate.predict_split` with a list of models). Member 0 with MC dropout is the same-size MC baseline.
Evaluation: the seen test split (in-domain) and the held-out content's test clips; the sigma scale is
fitted on the seen val split. Cost: training seconds (all members together) and prediction seconds.

    python experiments/ensemble.py --bank runs/bank-ds2 --workdir runs/exp/ensemble --k 5 --budget 30m
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common
from domain_shift import add_hold_out_args, content_tag, held_out_views

from imupose.apps import hugepages
from imupose.network import model as model_lib
from imupose.evaluation import evaluate

MEMBER_SET = ("model.hidden=256", "model.dense=256")


def main(argv=None) -> dict:
    p = common.parser(__doc__, models=False)
    add_hold_out_args(p)
    p.add_argument("--config", default="paper6")
    p.add_argument("--k", type=int, default=5, help="ensemble members")
    p.add_argument("--member-set", action="append", default=None, metavar="KEY=VALUE",
                   help=f"overrides of the members (default: {' '.join(MEMBER_SET)})")
    a = p.parse_args(argv)
    member_set = list(MEMBER_SET if a.member_set is None else a.member_set)
    bank = common.open_bank(a)
    seen, unseen = held_out_views(bank, a)
    mc_info = common.train_model(common.make_config(a.config, a, seen), seen, a, tag=f"{a.config}-no-{content_tag(a.content)}")
    members_info = [
        common.train_model(common.make_config(a.config, a, seen, extra=[*member_set, f"train.seed={a.seed + 1 + i}"]),
                           seen, a, tag=f"member{i}-no-{content_tag(a.content)}")
        for i in range(a.k)
    ]
    mc_model = common.load(mc_info)
    members = [common.load(i) for i in members_info]
    methods = {
        f"MC dropout M={a.mc} ({a.config})": (mc_model, a.mc, mc_info["train_seconds"],
                                              model_lib.num_params(mc_model.params)),
        f"MC dropout M={a.mc} (member 0)": (members[0], a.mc, members_info[0]["train_seconds"],
                                            model_lib.num_params(members[0].params)),
        f"deep ensemble K={a.k}": (members, 1, sum(i["train_seconds"] for i in members_info),
                                   sum(model_lib.num_params(m.params) for m in members)),
    }
    rows, out = [], {}
    for label, (m, mc, train_s, params) in methods.items():
        out[label] = {"train_seconds": train_s, "params": params}
        for dname, view in (("seen test", seen), (f"held-out {a.content}", unseen)):
            res, _ = evaluate.evaluate_model(m, view, "test", val_bank=seen, mc_samples=mc, seed=a.seed, novelty=True)
            out[label][dname] = common.brief(res)
            nov = res["novelty"]
            rows.append([label, dname, *common.mpjae_cells(res)[:3], res["coverage_1sigma"], res["ece"],
                         res["spearman_sigma_error"], res["sigma_mean_deg"], nov["coverage_1sigma"], nov["ece"],
                         nov["sigma_mean_deg"], train_s, res["predict_seconds"], params])
    table = common.md_table(["method", "data", "distal", "tracking", "other", "1σ cov", "ECE", "Spearman",
                             "σ mean (deg)", "1σ cov (novelty)", "ECE (novelty)", "σ mean (novelty)", "train s",
                             "predict s", "params"], rows)
    table += ("\n\nMPJAE in degrees (geodesic). Sigma scale, and the input-novelty calibration (`imupose.inference.novelty`), "
              "fitted on the seen val split. Predict seconds include compilation. Members: "
              + " ".join(member_set) + ".")
    res = {"bank": common.bank_info(bank, a), "content": a.content, "k": a.k, "member_set": member_set,
           "views": {"seen": seen.summary(), "unseen": unseen.summary()}, "mc_model": mc_info,
           "members": members_info, "methods": out}
    common.write_results(a, "ensemble", res, table)
    return res


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
