"""Trains a shippable model: clean phase, then augmented fine-tuning, then exports small weights.

One short script (bank, config, checkpoint out) that runs the same on a 2-core CPU or a GPU:

    imupose prepare ../shared/data/bandai-namco-ds2/ds2_bvh.tar.xz --out runs/bank-ds2
    python experiments/pretrain.py --bank runs/bank-ds2 --config paper6 --workdir runs/pretrain-paper6 \
        --clean-minutes 60 --finetune-minutes 25 --export imupose/weights/paper6

Each phase resumes from its own workdir after an interruption (re-run the same command); a phase whose
`result.json` exists is skipped. Progress goes to WORKDIR/PHASE/metrics.jsonl.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

from imupose import checkpoint, configs, data, train

# Sensor and motion augmentation of the fine-tuning phase (paper: Gaussian noise, impulses, yaw drift;
# plus mounting offsets and mirroring to widen the training distribution).
FINETUNE_AUGMENT = [
    "data.augment.noise_deg=1.0",
    "data.augment.impulse_prob=0.005",
    "data.augment.impulse_deg=8.0",
    "data.augment.drift_deg_per_s=0.5",
    "data.augment.mounting_deg=3.0",
    "data.augment.mirror_prob=0.5",
]
CLEAN_AUGMENT = ["data.augment.mirror_prob=0.5"]  # mirroring is motion-side, valid for clean data too


def _phase(name, cfg, workdir, bank, init_from=None) -> dict:
    out = pathlib.Path(workdir) / name
    done = out / "result.json"
    if done.exists():
        print(f"[{name}] already done: {done}")
        return json.loads(done.read_text())
    t0 = time.time()
    source = data.DataSource(cfg, bank)
    print(f"[{name}] {source.num_train_batches()} batches/epoch; workdir {out}", flush=True)
    res = train.train_and_evaluate(cfg, out, source, init_from=init_from)
    summary = {k: v for k, v in res.items() if k in ("best_step", "best_val_loss", "steps", "epochs", "stop_reason")}
    summary["last"] = {k: float(v) for k, v in res.get("last", {}).items() if isinstance(v, (int, float))}
    summary["wall_minutes_this_run"] = (time.time() - t0) / 60
    summary["config"] = configs.to_dict(cfg)
    done.write_text(json.dumps(summary, indent=2, sort_keys=True))
    return summary


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True)
    p.add_argument("--config", default="paper6")
    p.add_argument("--workdir", required=True)
    p.add_argument("--clean-minutes", type=float, default=60.0)
    p.add_argument("--finetune-minutes", type=float, default=25.0)
    p.add_argument("--eval-every", type=int, default=250, help="steps between validation passes")
    p.add_argument("--set", action="append", default=[], help="extra config overrides (both phases)")
    p.add_argument("--export", default=None, help="write fp16 weights + model card here")
    a = p.parse_args(argv)

    bank = data.open_bank(a.bank)
    common = [f"train.eval_every={a.eval_every}", *a.set]
    clean = configs.get_config(a.config, [*common, *CLEAN_AUGMENT, f"train.max_minutes={a.clean_minutes}"])
    r1 = _phase("clean", clean, a.workdir, bank)
    fine = configs.get_config(
        a.config, [*common, *FINETUNE_AUGMENT, f"train.max_minutes={a.finetune_minutes}",
                   "train.learning_rate=0.0005"]
    )
    r2 = _phase("finetune", fine, a.workdir, bank, init_from=str(pathlib.Path(a.workdir) / "clean"))
    print(json.dumps({"clean": {k: r1[k] for k in ("best_step", "best_val_loss")},
                      "finetune": {k: r2[k] for k in ("best_step", "best_val_loss")}}, indent=2))
    if a.export:
        out = checkpoint.export_weights(pathlib.Path(a.workdir) / "finetune", a.export, dtype="float16")
        print(f"exported weights to {out}")


if __name__ == "__main__":
    main()
