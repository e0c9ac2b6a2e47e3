"""Which input features let the novelty term see unfamiliar motion (issue 18, held-out coverage).

The stored calibration widens sigma by max(d, 1)^alpha with d the Mahalanobis distance of each frame's model
input from the calibration (val) inputs (`imupose.inference.novelty`). On experiment 6e's held-out run and dash
that d is only 1.65 (median; 1.03 in-domain) while the error is 3.5x: a single frame's orientations look
familiar when the motion is not. This script predicts once, for a model trained without --content (e.g. 6e's
base), its seen val split and the held-out content's test clips, and then compares distance features, each
with (s, alpha) fitted on the seen val frames only, as a shipped model's calibration is:

- `frame`: the frame's input vector (what is shipped);
- `frame+vel`: the input and its time derivative (per second, central differences), so speed counts;
- `vel`: the derivative alone;
- `*-1s`: the same distance averaged over a centred 1 s window (slowly varying, as most held-out error is).

    python experiments/novelty_features.py --bank runs/bank-both30 --workdir runs/exp/novelty-features \
        --content run,dash --checkpoint runs/exp/loco18/models/paper6-no-run+dash-572563440a
"""

from __future__ import annotations

import pathlib
import sys

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common
import domain_shift

from imupose.apps import hugepages
from imupose.evaluation import evaluate, metrics
from imupose.data import subsets
from imupose.inference import novelty

FEATURES = ("frame", "frame+vel", "vel", "frame-1s", "frame+vel-1s")


def features(x: np.ndarray, kind: str, fps: float) -> np.ndarray:
    """(T, D') distance features of one clip's (T, D) model inputs."""
    base = kind.removesuffix("-1s")
    vel = np.gradient(x, axis=0) * fps if len(x) > 1 else np.zeros_like(x)
    return {"frame": x, "vel": vel, "frame+vel": np.concatenate([x, vel], axis=1)}[base]


def window_mean(d: np.ndarray, n: int) -> np.ndarray:
    """Centred moving mean of (T,) values over n frames (shorter at the clip's ends)."""
    c = np.concatenate([[0.0], np.cumsum(d)])
    i = np.arange(len(d))
    lo, hi = np.maximum(i - n // 2, 0), np.minimum(i + n // 2 + 1, len(d))
    return (c[hi] - c[lo]) / (hi - lo)


class Preds:
    """One prediction pass kept for the analysis: err and unscaled sigma (N, O) of all frames, the model inputs
    (N, D) and the clip lengths (to split them back into clips)."""

    def __init__(self, err, sigma, x, lengths):
        self.err, self.sigma, self.x_all, self.lengths = err, sigma, x, np.asarray(lengths, int)

    @property
    def x(self):
        return np.split(self.x_all, np.cumsum(self.lengths)[:-1])

    @classmethod
    def of(cls, seqs):
        return cls(*evaluate.sequence_errors(seqs), np.concatenate(seqs.x), [len(x) for x in seqs.x])


def predict(model, bank, split, key, mc, path: pathlib.Path, source: str) -> Preds:
    """MC-dropout predictions of a bank split, cached in `path` (npz) so the analysis can be re-run; `source`
    (the checkpoint, M, the clips) must match the cached one, else it is predicted again."""
    source = f"{source}; M={mc}; clips {bank.split(split)}"
    if path.is_file():
        z = np.load(path)
        if "source" in z.files and str(z["source"]) == source:
            return Preds(z["err"], z["sigma"], z["x"], z["lengths"])
    common.say(f"predicting {path.stem} ({len(bank.split(split))} clips, MC M={mc})")
    seqs = evaluate.predict_split(model, evaluate.default_pairs()(model.config, bank, split), mc_samples=mc, key=key)
    p = Preds.of(seqs)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, err=p.err, sigma=p.sigma, x=p.x_all, lengths=p.lengths, source=np.array(source))
    return p


def clip_features(p: Preds, kind: str, fps: float) -> list[np.ndarray]:
    """Each clip's (T, D') distance features."""
    return [features(np.asarray(x, np.float64), kind, fps) for x in p.x]


def distances(nov, feats, kind, fps):
    """All frames' distances of per-clip features (1 s means for the `-1s` kinds)."""
    out = []
    for f in feats:
        d = np.asarray(novelty.distance(nov, f), np.float64)
        out.append(window_mean(d, int(round(fps))) if kind.endswith("-1s") else d)
    return np.concatenate(out)


def fitted(val: Preds, kind: str, fps: float):
    """Input statistics of the val features and the val frames' distances."""
    feats = clip_features(val, kind, fps)
    nov = novelty.fit_stats(np.concatenate(feats))
    return nov, distances(nov, feats, kind, fps)


def metrics_under(p: Preds, d, s, alpha) -> dict:
    """Uncertainty metrics of p under the calibration s * sigma * max(d, 1)^alpha."""
    return metrics.uncertainty_metrics(p.err, s * p.sigma * np.asarray(novelty.factor_from_distance(d, alpha))[:, None])


def compare(val: Preds, held: Preds, fps: float, transfer=None) -> list[list]:
    """One row per feature kind: distance medians, (s, alpha) fitted on val, coverage on val and held out;
    with `transfer` = (val, unseen) Preds of a model trained without one more family, also the cross-content
    alpha of that feature (`novelty.fit_transfer_alpha`) and the held-out coverage under it."""
    rows = []
    log_ratio = np.log(np.abs(held.err).mean(axis=1) / held.sigma.mean(axis=1))  # per frame, any feature
    for kind in FEATURES:
        nov, dv = fitted(val, kind, fps)
        dh = distances(nov, clip_features(held, kind, fps), kind, fps)
        s, alpha = novelty.fit_calibration(val.err, val.sigma, dv)
        mv, mh = metrics_under(val, dv, s, alpha), metrics_under(held, dh, s, alpha)
        row = [kind, float(np.median(dv)), float(np.median(dh)), float(np.percentile(dh, 90)), alpha, s,
               mv["coverage_1sigma"], mh["coverage_1sigma"], mh["spearman_sigma_error"],
               float(np.corrcoef(np.log(np.maximum(dh, 1e-9)), log_ratio)[0, 1])]
        if transfer is not None:
            tv, tu = transfer
            tnov, tdv = fitted(tv, kind, fps)
            tdu = distances(tnov, clip_features(tu, kind, fps), kind, fps)
            a_t = novelty.fit_transfer_alpha((tv.err, tv.sigma, tdv), (tu.err, tu.sigma, tdu))
            s_t = novelty.scale_for_alpha(val.err, val.sigma, dv, a_t)
            row += [float(np.median(tdu)), a_t, metrics_under(held, dh, s_t, a_t)["coverage_1sigma"]]
        rows.append(row)
    return rows


def main(argv=None) -> dict:
    p = common.parser(__doc__)
    domain_shift.add_hold_out_args(p)
    p.add_argument("--transfer-checkpoint", default=None,
                   help="a model trained without --content and without --transfer-family (experiment 6's "
                        "--calibration-holdouts model): adds each feature's cross-content alpha")
    p.add_argument("--transfer-family", default="walk")
    p.add_argument("--transfer-max-clips", type=int, default=None,
                   help="clips of the family to score it on (default: all, as experiment 6)")
    a = p.parse_args(argv)
    if not a.checkpoint:
        raise SystemExit("--checkpoint: a model trained without --content (e.g. experiment 6e's base model)")
    bank = common.open_bank(a)
    seen, unseen = domain_shift.held_out_views(bank, a)
    model = common.load(a.checkpoint)
    fps = float(model.config.data.fps)
    # The keys of `evaluate.evaluate_model` (val 1, evaluated split 2) and `studies.transfer_alpha` (val 1,
    # unseen 3): the `frame` row is then experiment 6's stored-style calibration and cross-content alpha exactly.
    wd, key = pathlib.Path(a.workdir), jax.random.key(a.seed)
    val = predict(model, seen, "val", jax.random.fold_in(key, 1), a.mc, wd / "pred-seen-val.npz",
                  f"{a.checkpoint}, seed {a.seed}")
    held = predict(model, unseen, "test", jax.random.fold_in(key, 2), a.mc, wd / "pred-held-out-test.npz",
                   f"{a.checkpoint}, seed {a.seed}")
    transfer, extra = None, []
    if a.transfer_checkpoint:
        names = subsets.family(seen, a.transfer_family)
        tmodel = common.load(a.transfer_checkpoint)
        tval = predict(tmodel, subsets.exclude_contents(seen, names), "val", jax.random.fold_in(key, 1), a.mc,
                       wd / f"pred-no-{a.transfer_family}-val.npz", f"{a.transfer_checkpoint}, seed {a.seed}")
        tun = predict(tmodel, subsets.content_clips(seen, names, a.transfer_max_clips), "test",
                      jax.random.fold_in(key, 3), a.mc, wd / f"pred-no-{a.transfer_family}-on-it.npz",
                      f"{a.transfer_checkpoint}, seed {a.seed}")
        transfer = (tval, tun)
        extra = [f"d median ({a.transfer_family}, transfer model)", "alpha (cross-content)",
                 "1σ cov (held out, cross-content alpha)"]
    rows = compare(val, held, fps, transfer)
    headers = ["distance feature", "d median (seen val)", "d median (held out)", "d p90 (held out)", "alpha",
               "s", "1σ cov (seen val)", "1σ cov (held out)", "Spearman σ-error (held out)",
               "corr(log d, log err/σ) (held out)", *extra]
    table = common.md_table(headers, rows)
    table += (f"\n\nHeld out: {a.content} ({len(unseen.split('test'))} test clips); (s, alpha) fitted on the "
              f"{len(seen.split('val'))} seen val clips (alpha by Gaussian NLL, s for the nominal 1σ coverage), "
              f"as a shipped model's calibration. Model: {a.checkpoint}.")
    if transfer:
        table += (f" Cross-content: {a.transfer_checkpoint}, trained without {a.content} and {a.transfer_family}*, "
                  f"scored on {len(transfer[1].lengths)} {a.transfer_family}* clips (its scale from its own val "
                  f"clips); that alpha is then fixed and only s refitted on the seen val clips.")
    res = {"bank": common.bank_info(bank, a), "content": a.content, "checkpoint": str(a.checkpoint),
           "transfer_checkpoint": a.transfer_checkpoint, "views": {"seen": seen.summary(), "unseen": unseen.summary()},
           "rows": [dict(zip(headers, r)) for r in rows]}
    common.write_results(a, "novelty_features", res, table)
    return res


if __name__ == "__main__":
    hugepages.maybe_reexec()
    main()
