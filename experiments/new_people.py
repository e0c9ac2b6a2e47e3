"""Sigma for a new person (issue 32): a model's errors on people it never trained on, and calibrations fitted on
them, each scored leave-one-person-out (fit on the other people, measure on this one); docs/model_quality.md.

Predicts once (offline, MC dropout) the clips of the held-out people (CMU subjects 60, 61 and 94 by default, all in
the test split of a bank built at the default splits) and the ds2 test clips of an in-domain bank, caches the
errors, sigmas and input distances in WORKDIR, then compares:

- `stored`: the model's stored calibration (what `imupose predict` outputs today);
- `scale`: one scale fitted on the other held-out people, the stored novelty exponent kept;
- `scale+alpha`: scale and exponent fitted on them;
- `scale+alpha+joints`: the same with a factor per joint (`evaluation.new_people`);
- `band`, `band+joints`: the exponent chosen so that the in-domain val clips (ds2) are covered 0.75 at 1 sigma
  (`new_people.fit(in_domain=...)`), the scale (and joint factors) fitted on the other held-out people.

Each fitted variant is also fitted on all held-out people together (what a shipped model would store) and scored
on the in-domain clips, and on the other CMU people (e.g. subject 69) when the bank has them.

    python experiments/new_people.py --checkpoint paper6 --bank runs/bank-cmu30 --in-domain runs/bank-both30 \
        --workdir runs/exp/new-people
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

from imupose.core import fileio
from imupose.data import pipeline as data_lib, subsets
from imupose.evaluation import evaluate, new_people
from imupose.inference import loading, novelty
from imupose.inference import mc_dropout as infer

VARIANTS = ("stored", "scale", "scale+alpha", "scale+alpha+joints", "band", "band+joints")


def predict_frames(model, bank, indices, mc: int, seed: int) -> tuple:
    """(err, unscaled sigma, input distance) of all frames of the clips `indices` of `bank` (offline)."""
    view = subsets.BankView(getattr(bank, "base", bank), {"test": list(indices)}, "selected clips")
    _, seqs = evaluate.evaluate_model(model, view, "test", mc_samples=mc, seed=seed, fit_scale=False)
    err, sigma = evaluate.sequence_errors(seqs)
    d = np.asarray(novelty.distance(infer.calibration_of(model).novelty, np.concatenate(seqs.x)), np.float64)
    return err.astype(np.float64), sigma.astype(np.float64), d


def cached(path: pathlib.Path, make) -> tuple:
    if path.is_file():
        z = np.load(path)
        return z["err"], z["sigma"], z["d"]
    err, sigma, d = make()
    np.savez(path, err=err, sigma=sigma, d=d)
    return err, sigma, d


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="paper6")
    ap.add_argument("--bank", required=True, help="a bank with the held-out people (e.g. the CMU subsets)")
    ap.add_argument("--in-domain", required=True, help="a bank whose ds2 test clips are the in-domain check")
    ap.add_argument("--people", default="cmu-60,cmu-61,cmu-94", help="held-out people (`new_people.person_of`)")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--mc-samples", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--val-clips", type=int, default=200, help="ds2 val clips for the band variants (evenly spread)")
    ap.add_argument("--store", default=None, choices=VARIANTS[1:], metavar="VARIANT",
                    help="store this variant's calibration (fitted on all held-out people) in the model's "
                         "calibration.json: scale, exponent (the model's own input statistics kept), joint factors")
    a = ap.parse_args(argv)
    work = pathlib.Path(a.workdir)
    work.mkdir(parents=True, exist_ok=True)
    model = loading.load_model(a.checkpoint)
    cal = infer.calibration_of(model)
    if cal.novelty is None:
        raise SystemExit(f"{a.checkpoint}: no input-novelty calibration to measure distances from")
    bank = data_lib.open_bank(a.bank)
    held = [p.strip() for p in a.people.split(",") if p.strip()]
    by_person: dict[str, list[int]] = {}
    for i, n in enumerate(bank.names):
        by_person.setdefault(new_people.person_of(n), []).append(i)
    missing = [p for p in held if p not in by_person]
    if missing:
        raise SystemExit(f"{a.bank}: no clips of {', '.join(missing)} (found {', '.join(sorted(by_person))})")
    tag = pathlib.Path(str(model.meta.get("path", a.checkpoint))).name
    frames = {p: cached(work / f"{tag}-{p}.npz", lambda p=p: predict_frames(model, bank, by_person[p], a.mc_samples,
                                                                            a.seed)) for p in by_person}
    ind = data_lib.open_bank(a.in_domain)
    ds2_test = [i for i in ind.split("test") if subsets.dataset_of(ind.names[i]) == "dataset-2"]
    in_dom = cached(work / f"{tag}-ds2-test.npz", lambda: predict_frames(model, ind, ds2_test, a.mc_samples, a.seed))
    ds2_val = [i for i in ind.split("val") if subsets.dataset_of(ind.names[i]) == "dataset-2"]
    ds2_val = [ds2_val[k] for k in np.linspace(0, len(ds2_val) - 1, min(a.val_clips, len(ds2_val))).astype(int)]
    in_val = cached(work / f"{tag}-ds2-val{len(ds2_val)}.npz",
                    lambda: predict_frames(model, ind, ds2_val, a.mc_samples, a.seed))
    stored = {"scale": float(cal.scale), "alpha": float(cal.novelty.alpha),
              "joint_scales": None if cal.joint_scales is None else [float(v) for v in cal.joint_scales]}
    held_frames = {p: frames[p] for p in held}
    pooled = tuple(np.concatenate([f[i] for f in held_frames.values()]) for i in range(3))
    others = [p for p in by_person if p not in held]
    res = {"checkpoint": str(a.checkpoint), "held_out": held, "other_people": others,
           "clips": {p: len(by_person[p]) for p in by_person}, "ds2_test_clips": len(ds2_test),
           "ds2_val_clips": len(ds2_val), "variants": {}}
    for v in VARIANTS:
        if v == "stored":
            cross = {"per_person": {p: {**new_people.scores(f[0], new_people.apply(stored, f[1], f[2])),
                                        "calibration": stored} for p, f in held_frames.items()},
                     "pooled": new_people.scores(pooled[0], new_people.apply(stored, pooled[1], pooled[2]))}
            final = stored
        else:
            per_joint = v.endswith("+joints")
            alpha = None if ("alpha" in v or v.startswith("band")) else stored["alpha"]
            band = in_val if v.startswith("band") else None
            cross = new_people.cross_fit(held_frames, per_joint=per_joint, alpha=alpha, in_domain=band)
            final = new_people.fit(*pooled, per_joint=per_joint, alpha=alpha, in_domain=band)
        row = {"held_out": cross, "calibration": final,
               "in_domain": new_people.scores(in_dom[0], new_people.apply(final, in_dom[1], in_dom[2])),
               "others": {p: new_people.scores(frames[p][0], new_people.apply(final, frames[p][1], frames[p][2]))
                          for p in others}}
        res["variants"][v] = row
    if a.store:
        import dataclasses

        from imupose.training import checkpoint

        c = res["variants"][a.store]["calibration"]
        nov = dataclasses.replace(cal.novelty, alpha=np.float32(c["alpha"]))
        res["stored_to"] = str(checkpoint.save_sigma_scale(model.meta["path"], c["scale"], novelty=nov,
                                                           joint_scales=c["joint_scales"]))
        res["stored_variant"] = a.store
        row = res["variants"][a.store]
        record = {"format": "imupose-calibration-metrics-v1", "variant": a.store, "calibration": c,
                  "fitted_on": {p: res["clips"][p] for p in held}, "in_domain_fit": f"{len(ds2_val)} ds2 val clips",
                  "held_out_leave_one_person_out": row["held_out"], "in_domain_ds2_test": row["in_domain"],
                  "other_people": row["others"], "ds2_test_clips": len(ds2_test),
                  "command": "python experiments/new_people.py --checkpoint NAME --bank runs/bank-cmu30 --in-domain "
                             f"runs/bank-both30 --workdir runs/exp/new-people --store {a.store}"}
        fileio.write_text_atomic(pathlib.Path(model.meta["path"]) / "calibration_metrics.json",
                                 fileio.dumps_json(record, indent=1))
    fileio.write_text_atomic(work / f"results-{tag}.json", fileio.dumps_json(res, indent=1))
    table = format_table(res)
    (work / f"table-{tag}.md").write_text(table + "\n")
    print(table)
    return res


def format_table(res: dict) -> str:
    people = res["held_out"]
    head = ("| calibration | held-out 1σ pooled (" + ", ".join(people) + ") | worst joint | 2σ pooled | "
            "in-domain ds2 1σ / 2σ | " + " | ".join(f"{p} 1σ" for p in res["other_people"]) + " | s, alpha |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for v, r in res["variants"].items():
        c, i = r["held_out"], r["in_domain"]
        per = ", ".join(f"{c['per_person'][p]['coverage_1sigma']:.2f}" for p in people)
        worst = min(c["pooled"]["coverage_1sigma_per_joint"].items(), key=lambda kv: kv[1])
        oth = " | ".join(f"{r['others'][p]['coverage_1sigma']:.2f}" for p in res["other_people"])
        cal = r["calibration"]
        lines.append(f"| {v} | {c['pooled']['coverage_1sigma']:.3f} ({per}) | {worst[0]} {worst[1]:.2f} | "
                     f"{c['pooled']['coverage_2sigma']:.3f} | {i['coverage_1sigma']:.3f} / {i['coverage_2sigma']:.3f} | "
                     f"{oth} | {cal['scale']:.3f}, {cal['alpha']:.2f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
