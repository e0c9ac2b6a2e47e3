"""`imupose doctor RECORDING`: finds what is wrong with a recording (timing, conventions, sensor order, units,
heading, calibration pose) and names the fix; exit status 0 nothing wrong, 3 problems found (2: bad input).

The physical checks are `imupose.io.conventions`; this module reads the recording as `imupose predict` does, applies
`--calibration` and `--fix` names, adds the model's input-novelty distance as supporting evidence (never as the
deciding cue: paper6's inputs are relative to the pelvis and blind to whole-body rotations, and a swap of symmetric
sensors can stay in-distribution), and prints the report (text, or JSON with `--json`).
"""

from __future__ import annotations

import json
import pathlib
import sys
import warnings

import numpy as np

from imupose.core import fileio
from imupose.core.errors import InputError
from imupose.io import conventions, formats, recording

EXIT_OK, EXIT_PROBLEMS = 0, 3


def read(input, format="auto", sensor_map=None, calibration=None, fps=None):
    """(Recording, notes): the recording as `predict` reads it (calibration applied), and the reader's warnings
    (orientations re-orthonormalised, quaternions normalised, arrays ignored) as notes."""
    notes = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            rec = formats.read_recording(input, format, sensor_map=sensor_map, fps=fps)
        except InputError as e:
            if "NaN or inf" not in str(e) or pathlib.Path(str(input)).suffix.lower() != ".npz":
                raise
            rec, finding = _read_non_finite(input, format, fps)
            notes.append(finding)
        if calibration is not None:
            from imupose.io import sensor_calibration as cal

            rec = cal.apply(cal.load(calibration), rec)
    notes += [conventions.Finding("reading", False, f"the reader fixed up the input: {w.message}",
                                  fix="fix your exporter (unit quaternions, orthonormal matrices)") for w in caught]
    return rec, notes


def _read_non_finite(path, format, fps):
    """(Recording, Finding) for an npz with NaN or inf values: each bad frame held from the last good one (the
    first good one for leading frames), so the other checks still run; the finding names the frames."""
    import tempfile

    data = dict(recording.load_npz_arrays(path))
    keys = [k for k in ("ori", "quat", "acc", "gyro", "mag") if k in data and np.issubdtype(data[k].dtype, np.number)]
    T = len(data[keys[0]])
    bad = np.zeros(T, bool)
    per = {}
    for k in keys:
        b = ~np.isfinite(data[k].reshape(len(data[k]), -1)).all(axis=1)
        per[k], bad = int(b.sum()), bad | b
    good = np.flatnonzero(~bad)
    if good.size == 0:
        raise InputError(f"{path}: every frame has NaN or inf values")
    src = good[np.clip(np.searchsorted(good, np.arange(T), side="right") - 1, 0, None)]  # last good frame
    src = np.where(np.arange(T) < good[0], good[0], src)
    for k in keys:
        data[k] = data[k][src]
    with tempfile.TemporaryDirectory() as tmp:
        fixed = pathlib.Path(tmp) / pathlib.Path(str(path)).name
        np.savez(fixed, **data)
        rec = formats.read_recording(fixed, format, fps=fps)
    frames = np.flatnonzero(bad)
    what = ", ".join(f"{k}: {n}" for k, n in per.items() if n)
    return rec, conventions.Finding(
        "non_finite", True, f"{frames.size} frame(s) with NaN or inf values ({what}), first at frame {int(frames[0])}; "
        f"the checks below ran with each held from the frame before", {"frames": frames[:100].tolist()},
        "drop or interpolate those frames in your exporter; `--write-fixed OUT.npz` writes the held copy")


def input_distance(loaded, rec) -> float:
    """Median input-novelty distance of the recording's frames (1 = a typical calibration frame), NaN without a
    novelty calibration."""
    from imupose.geometry import features
    from imupose.inference import novelty, rates

    nov = loaded.meta.get("novelty")
    if nov is None:
        return float("nan")
    cfg = loaded.config
    ori, acc = rates.sensors_to_model_rate(np.asarray(rec.ori, np.float32), rec.acc if cfg.data.use_acc else None,
                                           rec.fps, rates.model_fps(loaded))
    if cfg.data.use_acc and acc is None:
        return float("nan")
    x = features.model_inputs(np.asarray(ori)[None], cfg.data, rates.model_fps(loaded),
                              acc=None if acc is None else np.asarray(acc)[None])
    return float(np.median(np.asarray(novelty.distance(nov, np.asarray(x)[0]))))


BACKWARD_DEG = 10.0  # a knee or elbow bent this far the wrong way is implausible


def plausibility(loaded, rec) -> dict:
    """How plausible the model's pose for the recording is (one dropout pass, offline), as shares of frames:
    knees and elbows bent backwards by more than `BACKWARD_DEG` (knee flexion is +x of the knee's local axes, elbow
    flexion -y for the left and +y for the right), and the lowest foot at least 0.6 m below the pelvis in the world
    (the body upright, feet on the floor)."""
    from imupose.apps import predict
    from imupose.core.smpl import JOINT_INDEX
    from imupose.geometry import skeleton

    if loaded.config.data.use_acc and rec.acc is None:
        return {}
    pred = predict.predict_recording(loaded, np.asarray(rec.ori, np.float32), rec.fps, acc=rec.acc, mc_samples=1)
    deg = np.degrees(np.asarray(pred.pose, np.float64))
    j = JOINT_INDEX
    back = BACKWARD_DEG
    knees = (deg[:, j["left_knee"], 0] < -back) | (deg[:, j["right_knee"], 0] < -back)
    elbows = (deg[:, j["left_elbow"], 1] > back) | (deg[:, j["right_elbow"], 1] < -back)
    _, pos = skeleton.forward_kinematics(np.asarray(predict.global_pose(pred), np.float32))
    pos = np.asarray(pos)
    feet = np.minimum(pos[:, j["left_ankle"], 1], pos[:, j["right_ankle"], 1])
    upright = feet < pos[:, 0, 1] - 0.6
    return {"knees_backwards": round(float(knees.mean()), 3), "elbows_backwards": round(float(elbows.mean()), 3),
            "feet_below_pelvis": round(float(upright.mean()), 3)}


def _model_evidence(checkpoint, rec, findings) -> list[conventions.Finding]:
    """Adds the input distance and pose plausibility after each named fix to the findings; one note with the
    recording's own. Supporting evidence only: the findings' problems and fixes come from the physical checks."""
    from imupose.inference import loading

    loaded = loading.load_model(checkpoint)
    d0, p0 = input_distance(loaded, rec), plausibility(loaded, rec)
    for f in findings:
        if f.fixes and rec.calibrated:
            fixed = {name: conventions.apply_fix(rec, name) for name in f.fixes}
            f.evidence["input_distance_after_fix"] = {n: round(input_distance(loaded, r), 3) for n, r in fixed.items()}
            f.evidence["input_distance_as_is"] = round(d0, 3)
            f.evidence["plausibility_after_fix"] = {n: plausibility(loaded, r) for n, r in fixed.items()}
            f.evidence["plausibility_as_is"] = p0
    pl = "" if not p0 else (f"; predicted pose: knees bent backwards in {100 * p0['knees_backwards']:.0f}% of frames, "
                            f"elbows in {100 * p0['elbows_backwards']:.0f}%, feet 0.6 m below the pelvis in "
                            f"{100 * p0['feet_below_pelvis']:.0f}%")
    return [conventions.Finding(
        "model", False, f"{checkpoint} input distance: median {d0:.2f} (1 = a typical calibration frame; information "
        f"for the sigma, not a problem){pl}; supporting evidence only",
        {"checkpoint": str(checkpoint), "input_distance_median": round(d0, 3), "plausibility": p0})]


def _apply(rec, names):
    for n in names:
        rec = conventions.apply_fix(rec, n)
    return rec


def format_report(name: str, rec, findings) -> str:
    problems = [f for f in findings if f.problem]
    lines = [f"imupose doctor: {name}: {rec.num_frames} frames at {rec.fps:g} Hz ({rec.num_frames / rec.fps:.1f} s), "
             f"{'calibrated' if rec.calibrated else 'raw'} orientations"
             + ("" if rec.acc is None else f", accelerations ({rec.acc_frame})")]
    for f in findings:
        tag = "CANNOT TELL" if f.cannot_tell else "PROBLEM" if f.problem else "ok"
        lines.append(f"[{tag}] {f.check}: {f.message}")
        if f.problem and f.fix:
            lines.append(f"    fix: {f.fix}")
        d = f.evidence.get("input_distance_after_fix")
        if d:
            lines.append(f"    input distance (supporting evidence): {f.evidence['input_distance_as_is']:.2f} as is; "
                         + ", ".join(f"{v:.2f} after --fix {k}" for k, v in d.items()))
        p = f.evidence.get("plausibility_after_fix")
        if p and f.evidence.get("plausibility_as_is"):
            def share(x):
                return (f"knees/elbows backwards {100 * x['knees_backwards']:.0f}%/{100 * x['elbows_backwards']:.0f}%, "
                        f"feet below pelvis {100 * x['feet_below_pelvis']:.0f}%")
            lines.append(f"    predicted pose (supporting evidence): {share(f.evidence['plausibility_as_is'])} as is; "
                         + "; ".join(f"{share(v)} after --fix {k}" for k, v in p.items() if v))
    lines.append(f"{len(problems)} problem(s) found" if problems else "nothing wrong found")
    return "\n".join(lines)


def run_doctor(input, format="auto", sensor_map=None, calibration=None, fps=None, fixes=(), write_fixed=None,
               json_out=False, checkpoint="paper6", out=None) -> int:
    """`imupose doctor`: the report on stdout (text, or JSON with `json_out`); returns the exit status.

    fixes: names of `conventions.FIXES` applied in order before the checks (to try the fix a report named);
    write_fixed: an .npz path: the recording after `fixes` in the plain npz layout, for `imupose predict`;
    checkpoint: the model whose input-novelty distance is reported as supporting evidence (None: no model).

    Returns:
      0 when nothing is wrong, 3 when any check found a problem.

    Raises:
      InputError: an unreadable recording (also NaN/inf values outside npz files, which the readers refuse with
        the frames named; in an npz they are a finding), an unknown fix name, a --write-fixed path that is not .npz.
    """
    for name in fixes:
        if name not in conventions.FIXES:
            raise InputError(f"--fix: unknown fix {name!r}; choose from {', '.join(sorted(conventions.FIXES))}")
    if write_fixed is not None and pathlib.Path(write_fixed).suffix.lower() != ".npz":
        raise InputError(f"--write-fixed {write_fixed}: must be an .npz file")
    if write_fixed is not None:  # never one of the inputs (also through links), never a device node or FIFO
        fileio.check_output(write_fixed, inputs=(input, calibration, sensor_map), what="--write-fixed")
    rec, notes = read(input, format, sensor_map, calibration, fps)
    rec = _apply(rec, fixes)
    findings = notes + conventions.examine(rec)
    if checkpoint is not None:
        findings += _model_evidence(checkpoint, rec, findings)
    name = pathlib.Path(str(input)).name
    if fixes:
        name += " with --fix " + " --fix ".join(fixes)
    if write_fixed is not None:
        def write(tmp):
            with open(tmp, "wb") as f:  # a file object: np.savez would add .npz to the temporary name
                recording.write_npz(f, rec)

        fileio.atomic_write(pathlib.Path(write_fixed), write)
        print(f"imupose doctor: wrote {write_fixed}", file=sys.stderr)
    status = EXIT_PROBLEMS if any(f.problem for f in findings) else EXIT_OK
    stream = sys.stdout if out is None else out
    if json_out:
        stream.write(json.dumps({"recording": str(input), "fixes_applied": list(fixes), "frames": rec.num_frames,
                                 "fps": rec.fps, "status": status, "problems": sum(f.problem for f in findings),
                                 "findings": [f.to_dict() for f in findings]}, indent=2, default=_plain) + "\n")
    else:
        stream.write(format_report(name, rec, findings) + "\n")
    return status


def _plain(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)
