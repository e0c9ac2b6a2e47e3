"""Root translation from the pose alone (`imupose.geometry.root_motion`) against the bank's truth translation.

On the test clips of the walking and running contents (walk, walk-turn-*, run) of a Bandai ds2 bank, the
pelvis path is estimated (a) from the truth rotations and (b) from the shipped model's predicted pose
(virtual IMUs, offline, dropout off; root orientation from the pelvis sensor, as `imupose predict` has it),
both on the neutral SMPL template's legs. Compared with the truth pelvis path in the horizontal plane, both
starting at the same point:

- position error: mean horizontal distance over the frames (m), raw and after scaling the estimate by the
  leg-length ratio actor / SMPL template (the actors are about 1.5 m tall, the template's legs longer);
- drift: end-point error / truth path length x 10 m (pooled: sum of end errors / sum of path lengths).

    python experiments/root_motion.py --bank runs/bank-ds2 --workdir runs/exp/root_motion
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import time

import numpy as np

from imupose.apps import hugepages
from imupose.data import pipeline as data
from imupose.geometry import root_motion, skeleton
from imupose.io import archives, bvh

CONTENTS = ("walk", "walk-turn-left", "walk-turn-right", "run")


def content_of(name: str) -> str:
    m = re.search(r"dataset-\d_(.+?)_[^_]+_\d+\.bvh$", name)
    return m.group(1) if m else ""


def actor_leg_lengths(names: list[str]) -> dict[str, float]:
    """{clip name: hip-to-ankle length (m) of its BVH skeleton} (UpperLeg -> LowerLeg -> Foot offsets, left)."""
    wanted = set(names)
    tars = sorted({n.split(":", 1)[0] for n in names if ":" in n})
    out = {}
    files = [n for n in names if ":" not in n]  # clips prepared from loose BVH files
    for m in archives.iter_members(tars + files):
        if getattr(m, "name", None) in wanted:
            sk = bvh.parse_bvh(m.data, m.name).skeleton
            if not all(j in sk.names for j in ("LowerLeg_L", "Foot_L")):
                continue  # not a Bandai skeleton: no leg-length ratio (scaled rows are NaN)
            leg = sum(float(np.linalg.norm(sk.offsets[sk.index(j)])) for j in ("LowerLeg_L", "Foot_L"))
            out[m.name] = leg / 100.0  # cm -> m
    return out


def template_leg_length() -> float:
    return float(np.linalg.norm(skeleton.OFFSETS[4]) + np.linalg.norm(skeleton.OFFSETS[7]))


def errors(est: np.ndarray, truth: np.ndarray) -> dict:
    """Horizontal errors of a (T, 3) estimate against the (T, 3) truth, both moved to start at 0."""
    e = (est - est[0])[:, [0, 2]]
    t = (truth - truth[0])[:, [0, 2]]
    path = float(np.sum(np.linalg.norm(np.diff(t, axis=0), axis=1)))
    return {"mean_error_m": float(np.mean(np.linalg.norm(e - t, axis=1))),
            "end_error_m": float(np.linalg.norm(e[-1] - t[-1])), "path_m": path,
            "est_path_m": float(np.sum(np.linalg.norm(np.diff(e, axis=0), axis=1)))}


def predicted_rotations(loaded, motion) -> np.ndarray:
    """(T, 24, 3, 3) the model's pose on virtual IMUs of `motion`, root from the pelvis sensor."""
    from imupose.apps import predict
    from imupose.simulation import sensors

    ori = np.asarray(sensors.synthesize(motion.rot, motion.fps).ori, np.float32)
    pred = predict.predict_recording(loaded, ori, motion.fps, mc_samples=1)
    return predict.global_pose(pred)


def summarise(rows: list[dict], key: str) -> dict:
    out = {}
    for c in CONTENTS + ("walks", "all"):
        sel = [r for r in rows if c == "all" or r["content"] == c
               or (c == "walks" and r["content"].startswith("walk"))]
        if not sel:
            continue
        s = {"clips": len(sel)}
        for v in ("raw", "scaled"):
            s[f"{v}_mean_error_m"] = float(np.mean([r[key][v]["mean_error_m"] for r in sel]))
            s[f"{v}_drift_per_10m"] = float(10 * sum(r[key][v]["end_error_m"] for r in sel)
                                            / sum(r[key][v]["path_m"] for r in sel))
            s[f"{v}_path_ratio"] = float(sum(r[key][v]["est_path_m"] for r in sel) / sum(r[key][v]["path_m"] for r in sel))
        out[c] = s
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True)
    p.add_argument("--workdir", required=True)
    p.add_argument("--checkpoint", default="paper6", help="model for the predicted-pose rows ('' to skip)")
    p.add_argument("--max-predicted", type=int, default=40,
                   help="predicted-pose rows on at most this many clips, evenly spread (CPU time; 0 = all)")
    a = p.parse_args(argv)
    t0 = time.time()
    bank = data.open_bank(a.bank)
    idx = [i for i in bank.split("test") if content_of(bank.names[i]) in CONTENTS]
    names = [bank.names[i] for i in idx]
    legs = actor_leg_lengths(names)
    tmpl = template_leg_length()
    loaded = None
    if a.checkpoint:
        from imupose.inference import loading

        loaded = loading.load_model(a.checkpoint)
    rows = []
    every = idx if not a.max_predicted or len(idx) <= a.max_predicted else \
        [idx[k] for k in np.linspace(0, len(idx) - 1, a.max_predicted).round().astype(int)]
    for n, i in enumerate(idx):
        m = bank.motion(i)
        ratio = legs.get(m.name, float("nan")) / tmpl
        row = {"name": m.name, "content": content_of(m.name), "frames": m.num_frames, "leg_ratio": ratio}
        sources = {"truth_pose": m.rot}
        if loaded is not None and i in every:
            sources["predicted_pose"] = predicted_rotations(loaded, m)
            print(f"[{n + 1}/{len(idx)}] {m.name.rsplit('/', 1)[-1]}", flush=True)
        for key, rot in sources.items():
            est = root_motion.root_translation(rot, m.fps).astype(np.float64)
            row[key] = {"raw": errors(est, m.trans), "scaled": errors(est * ratio, m.trans)}
        rows.append(row)
    res = {"bank": a.bank, "checkpoint": a.checkpoint, "clips": len(rows),
           "template_leg_m": tmpl, "actor_leg_m": sorted({round(v, 3) for v in legs.values()}),
           "seconds": time.time() - t0, "rows": rows}
    lines = ["| pose | content | clips | error raw (m) | error scaled (m) | drift raw (m / 10 m) | "
             "drift scaled (m / 10 m) | path est / truth (scaled) |", "|---|---|---|---|---|---|---|---|"]
    for key in ("truth_pose", "predicted_pose"):
        if not any(key in r for r in rows):
            continue
        res[key] = summarise([r for r in rows if key in r], key)
        for c, s in res[key].items():
            lines.append(f"| {key.replace('_', ' ')} | {c} | {s['clips']} | {s['raw_mean_error_m']:.2f} | "
                         f"{s['scaled_mean_error_m']:.2f} | {s['raw_drift_per_10m']:.2f} | "
                         f"{s['scaled_drift_per_10m']:.2f} | {s['scaled_path_ratio']:.2f} |")
    out = pathlib.Path(a.workdir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(res, indent=2))
    table = "\n".join(lines)
    (out / "table.md").write_text(table + "\n")
    print(f"leg length: actors {res['actor_leg_m']} m, SMPL template {tmpl:.3f} m; {len(rows)} clips, "
          f"{res['seconds']:.0f} s")
    print(table)


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
