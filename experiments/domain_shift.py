"""Domain shift and fine-tuning: hold one motion content out, evaluate on it, fine-tune on a little of it.

1. Train --config on every clip except those of --content (its own train/val split), or take that
   model from --init-from.
2. Evaluate it offline (MC M = --mc) on the seen test split and on the held-out content's test clips,
   both with the sigma scale fitted on the seen val split (the honest case: no unseen data to calibrate on).
3. Unless --no-finetune: fine-tune it (--init-from, --finetune-budget) on --finetune-fraction of the
   held-out clips, early-stopped on another --val-fraction of them; evaluate again on the same held-out test
   clips (scale fitted on that val part) and on the seen test split (forgetting).
The held-out split (`subsets.hold_out`, seeded) is the one experiment 8 (ensemble.py) uses.
With --calibration-holdouts (e.g. `wave,walk`), the novelty exponent is also estimated by cross-content
calibration, without the held-out content: for each content family F, a model of the same config and
budget is trained on the seen contents minus F; alpha_F is the exponent that best predicts its errors on
F's clips (`studies.transfer_alpha`); the base model's evaluation (same predictions) also reports the
calibration with alpha = mean(alpha_F) and only the scale fitted on its seen val split.

    python experiments/domain_shift.py --bank runs/bank-ds2 --workdir runs/exp/domain --content run \
        --budget 60m --finetune-budget 10m
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common

from imupose.apps import hugepages
from imupose.evaluation import evaluate
from imupose.data import subsets


def content_tag(content: str) -> str:
    """--content as a folder-name part: "run, dash" -> "run+dash"."""
    return "+".join(subsets.content_names(content))


def held_out_views(bank, a):
    """(seen, unseen) views of experiment 6 (and 8), cut to --max-clips for evaluation."""
    seen, unseen = subsets.hold_out(bank, a.content, a.finetune_fraction, a.val_fraction, seed=a.seed)
    if a.max_clips:
        unseen = subsets.limit(unseen, a.max_clips, splits=("val", "test"))
    return seen, unseen


def add_hold_out_args(p) -> None:
    p.add_argument("--content", default="run",
                   help="motion content to hold out (e.g. run, walk, wave-left-hand), or several held out together, "
                        "comma-separated (run,dash on a bank of both Bandai sets)")
    p.add_argument("--finetune-fraction", type=float, default=0.2, help="share of held-out clips to fine-tune on")
    p.add_argument("--val-fraction", type=float, default=0.1, help="share of held-out clips to early-stop on")


def main(argv=None) -> dict:
    p = common.parser(__doc__, models=False)
    add_hold_out_args(p)
    p.add_argument("--config", default="paper6")
    p.add_argument("--init-from", default=None, help="a model already trained on the seen contents (skips step 1)")
    p.add_argument("--finetune-budget", default="10m", help="fine-tuning budget (" + common.BUDGET_HELP + ")")
    p.add_argument("--no-finetune", action="store_true",
                   help="steps 1-2 only: train (or take --init-from) and evaluate, no fine-tuning (the held-out "
                        "coverage of a model trained without the content needs nothing more)")
    p.add_argument("--finetune-lr", type=float, default=5e-4)
    p.add_argument("--calibration-holdouts", default="",
                   help="comma-separated content families (a content or its prefix, e.g. wave,walk) for the "
                        "cross-content novelty exponent; one extra model each")
    a = p.parse_args(argv)
    bank = common.open_bank(a)
    seen, unseen = held_out_views(bank, a)
    if not unseen.split("train") or not unseen.split("test"):
        raise SystemExit(f"--content {a.content}: too few clips to fine-tune and test on ({unseen.summary()})")
    if a.init_from:
        base_info = {"workdir": a.init_from, "trained_here": False}
    else:
        base_info = common.train_model(common.make_config(a.config, a, seen), seen, a, tag=f"{a.config}-no-{content_tag(a.content)}")
    base = common.load(base_info)
    ev = {"mc_samples": a.mc, "seed": a.seed, "novelty": True}
    cross = common.cross_content_alpha(a, seen, a.calibration_holdouts, f"{a.config}-no-{content_tag(a.content)}") \
        if a.calibration_holdouts else None
    ev_before = {**ev, "cross_alpha": cross["alpha"] if cross else None}
    before_seen, _ = evaluate.evaluate_model(base, seen, "test", **ev_before)
    before_unseen, _ = evaluate.evaluate_model(base, unseen, "test", val_bank=seen, **ev_before)
    cases = [("before fine-tuning", "seen test", before_seen), ("before fine-tuning", f"held-out {a.content}", before_unseen)]
    ft_info = None
    if not a.no_finetune:
        ft_info, after_unseen, after_seen = finetune(a, base, base_info, unseen, seen, ev)
        cases += [("after fine-tuning", f"held-out {a.content}", after_unseen),
                  ("after fine-tuning", "seen test", after_seen)]
    rows = [[m, d, *common.mpjae_cells(r), r["sigma_mean_deg"], r["sigma_unscaled_mean_deg"], r["coverage_1sigma"],
             r["unscaled"]["coverage_1sigma"], r["novelty"]["distance_median"], r["novelty"]["sigma_mean_deg"],
             r["novelty"]["coverage_1sigma"]] for m, d, r in cases]
    headers = ["model", "data", *common.MPJAE_HEADERS, "σ mean (deg, scaled)", "σ mean (unscaled)",
               "1σ cov (scaled)", "1σ cov (unscaled)", "input distance (median)", "σ mean (deg, novelty)",
               "1σ cov (novelty)"]
    if cross:
        headers += ["σ mean (deg, cross-content α)", "1σ cov (cross-content α)"]
        for row, (_, _, r) in zip(rows, cases):
            x = r.get("novelty_cross")
            row += [x["sigma_mean_deg"], x["coverage_1sigma"]] if x else ["–", "–"]
    table = common.md_table(headers, rows)
    ratio = before_unseen["sigma_unscaled_mean_deg"] / max(before_seen["sigma_unscaled_mean_deg"], 1e-12)
    table += (f"\n\nHeld out: {a.content} ({len(unseen.split('train'))} fine-tune / {len(unseen.split('val'))} val / "
              f"{len(unseen.split('test'))} test clips). Unscaled sigma on unseen / seen content: {ratio:.2f}x. "
              f"Before fine-tuning the scale is fitted on the seen val split"
              f"{'' if a.no_finetune else '; after, on the held-out val clips'}. "
              f"Novelty: sigma x max(d, 1)^alpha with the input distance d and (s, alpha) fitted on the same val "
              f"frames (`imupose.inference.novelty`; alpha {before_unseen['novelty']['alpha']:.2f} before fine-tuning).")
    split = "; ".join(f"{d}: {r['posture_split']['offset_deg']['all']:.2f} of {r['posture_split']['component_deg']['all']:.2f} "
                      f"(residual {r['posture_split']['residual_deg']['all']:.2f})" for _, d, r in cases[:2])
    table += (f" Posture, not motion (before fine-tuning; exp-map component error of all joints, deg): each clip's "
              f"constant part {split}.")
    if cross:
        per = ", ".join(f"{f} {c['alpha']:.2f} (input distance {c['distance_median_unseen']:.2f}, coverage "
                        f"{c['coverage_1sigma_unseen_plain']:.2f} -> {c['coverage_1sigma_unseen']:.2f})"
                        for f, c in cross["families"].items())
        table += (f" Cross-content α {cross['alpha']:.2f}: the mean over models trained without {a.content} and "
                  f"without one more family each, fitted on that family's clips: {per}; the scale is refitted "
                  f"on the seen val split. {a.content} itself is never used to calibrate.")
    res = {"bank": common.bank_info(bank, a), "content": a.content, "views": {"seen": seen.summary(),
           "unseen": unseen.summary()}, "base_model": base_info, "finetune_model": ft_info,
           "finetune_budget": a.finetune_budget, "sigma_ratio_unseen_over_seen": ratio, "cross_content": cross,
           "results": {f"{m} / {d}": common.brief(r) for m, d, r in cases}}
    common.write_results(a, "domain_shift", res, table)
    return res


def finetune(a, base, base_info, unseen, seen, ev):
    """Step 3: fine-tune the base model on the held-out train clips; (info, held-out result, seen result)."""
    limits, _ = common.parse_budget(a.finetune_budget)
    # The base model's own model and data settings, with the fine-tuning budget and learning rate.
    train_cfg = common.make_config(a.config, a, unseen, extra=[*limits, f"train.learning_rate={a.finetune_lr}"]).train
    ft_cfg = dataclasses.replace(base.config, train=train_cfg)
    ft_info = common.train_model(ft_cfg, unseen, a, tag=f"finetune-{content_tag(a.content)}", init_from=base_info["workdir"])
    ft = common.load(ft_info)
    after_unseen, _ = evaluate.evaluate_model(ft, unseen, "test", **ev)
    after_seen, _ = evaluate.evaluate_model(ft, seen, "test", **ev)
    return ft_info, after_unseen, after_seen


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
