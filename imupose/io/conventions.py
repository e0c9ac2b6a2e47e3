"""Physical checks of a sensor recording's conventions, and the fixes they name (the back-end of `imupose doctor`).

Every check reads a `Recording` and returns `Finding`s: what it measured (evidence), whether that is a problem,
and the fix that would change it. A fix has a name in `FIXES` and `apply_fix(rec, name)` applies it, so "the named
fix restores the clean result" can be checked (`imupose doctor FILE --fix NAME`, `--write-fixed OUT.npz`).

The cues are physical first (docs/own_sensors.md, "When it does not work"):

- timing: the sample rate from the timestamps, gaps, frames repeated unchanged (a dropout held by the driver);
- the world's up axis: the pelvis and head sensors' up axes (segment +Y) average to the world's up over a
  recording of a person standing or walking; gravity in the accelerations, where they include it;
- R versus R^T and the quaternion order: these corrupt every frame differently (no constant world rotation undoes
  them), so they show as (a) segment up axes that do not stay near any one world direction, and (b) accelerations
  that disagree with the orientations: the head-minus-pelvis acceleration must follow the second derivative of the
  spine's direction times its length (`spine_kinematics`), whose sign also tells the head from the pelvis;
- left and right: a calibrated forearm's bone axis (+X for the left, -X for the right in SMPL's T-pose frame)
  points down or forward of the pelvis most of the time; a forearm whose bone points up and back is the other
  side's (sensors swapped) or the whole world is mirrored (a left-handed frame): the lower legs, whose bone points
  down on either side, cannot tell those two apart, so the finding says "cannot tell" and names both fixes;
- acceleration units and gravity from their magnitude (gravity-included: about 9.81 m/s^2 or 1 g on average; free
  acceleration: the spine fit's scale, about 10x small when in g);
- heading: the sensors' headings relative to the pelvis over time (a drifting or disagreeing heading);
- whether the recording starts in a still T-pose or I-pose that `imupose calibrate --pose` could use.

Conventions (the project's): world Y up, the body faces +Z, its left is +X; rotations R_world_segment.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from imupose.core.smpl import GRAVITY, SENSOR_NAMES
from imupose.geometry import rotations_np
from imupose.io.recording import Recording

PELVIS, HEAD = SENSOR_NAMES.index("pelvis"), SENSOR_NAMES.index("head")
L_ARM, R_ARM = SENSOR_NAMES.index("left_forearm"), SENSOR_NAMES.index("right_forearm")
L_LEG, R_LEG = SENSOR_NAMES.index("left_lower_leg"), SENSOR_NAMES.index("right_lower_leg")
# A segment's bone axis in its own (SMPL T-pose) frame: the forearms point sideways, the lower legs down.
BONE_AXIS = {L_ARM: np.array([1.0, 0, 0]), R_ARM: np.array([-1.0, 0, 0]), L_LEG: np.array([0, -1.0, 0]),
             R_LEG: np.array([0, -1.0, 0])}
SPINE_LENGTH = 0.55  # m, pelvis sensor to head sensor of an adult (the spine fit's scale is relative to it)

UPRIGHT_MIN = 0.8  # mean cos of the pelvis/head up axes to the world's up: below, the up axis is wrong
COHERENCE_MIN = 0.7  # length of the mean up axis (1 = always the same direction)
HELD_MIN_S = 0.1  # a run of identical frames at least this long is a dropout
GAP_FACTOR = 1.5  # a timestamp step this many times the median is a gap
SPINE_CORR_MIN = 0.08  # |correlation| of the spine fit needed to read anything from it
SPINE_SCALE_G = (0.02, 0.12)  # spine-fit scale of free acceleration stored in g (m/s^2 data: ~0.2-2)
FOREARM_SIDE_MIN = 0.15  # |side score| of a forearm needed to call it mirrored
LEG_DOWN_MIN = 0.5  # mean cos of a lower leg's bone to the pelvis's down
HEADING_MAX_DEG = 45.0  # |heading of head or lower legs relative to the pelvis| above this: disagreement
DRIFT_MAX_DEG_PER_MIN = 20.0
STILL_DEG_S = 20.0  # angular speed below which a sensor is still
GRAVITY_SPREAD_MAX = 5.0  # deg: gravity's direction in a raw sensor's world over its still moments


@dataclasses.dataclass
class Finding:
    """One result of the doctor.

    check: which check ("timing", "up_axis", "orientation_convention", ...); problem: True when something is wrong
    (the exit status is 3 when any is); message: one or two sentences; evidence: the numbers behind it; fix: what
    to change (option or code); fixes: names in `FIXES` that `apply_fix` applies (several when it cannot tell);
    cannot_tell: True when the cues cannot decide between the `fixes`.
    """

    check: str
    problem: bool
    message: str
    evidence: dict = dataclasses.field(default_factory=dict)
    fix: str = ""
    fixes: list[str] = dataclasses.field(default_factory=list)  # "a,b": fix a, then b
    cannot_tell: bool = False

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ------------------------------------------------------------------------------------------------ fixes


def _axis_to_y(axis: str) -> np.ndarray:
    """The rotation taking world `axis` ("+z", "-x", ...) onto +Y by the shortest turn (180 deg about Z for -y)."""
    sign = 1.0 if axis[0] == "+" else -1.0
    a = np.zeros(3)
    a["xyz".index(axis[1])] = sign
    y = np.array([0.0, 1.0, 0.0])
    if axis == "-y":
        return np.diag([-1.0, -1.0, 1.0])
    v = np.cross(a, y)
    ang = math.acos(float(np.clip(a @ y, -1, 1)))
    return rotations_np.axis_angle_to_matrix(v / np.linalg.norm(v) * ang)


MIRROR_X = np.diag([-1.0, 1.0, 1.0])


def _world(rec: Recording, C: np.ndarray) -> Recording:
    """`rec` with its world frame changed by C (a rotation, or the mirror: then R -> C R C)."""
    ori = np.einsum("ij,tsjk->tsik", C, rec.ori.astype(np.float64))
    if np.linalg.det(C) < 0:
        ori = np.einsum("tsij,jk->tsik", ori, C)
    acc = rec.acc
    if acc is not None and rec.acc_frame == "world":
        acc = np.einsum("ij,tsj->tsi", C, acc.astype(np.float64))
    return dataclasses.replace(rec, ori=ori, acc=acc)


def _swap(a: int, b: int) -> Callable[[Recording], Recording]:
    def fix(rec: Recording) -> Recording:
        order = list(range(len(SENSOR_NAMES)))
        order[a], order[b] = b, a
        kw = {k: getattr(rec, k)[:, order] for k in ("ori", "acc", "gyro", "mag") if getattr(rec, k) is not None}
        if rec.present is not None:
            kw["present"] = np.asarray(rec.present)[order]
        return dataclasses.replace(rec, **kw)
    return fix


def _xyzw(rec: Recording) -> Recording:
    """Quaternions stored x, y, z, w but read as w, x, y, z: undo the reading and take them in the right order."""
    q = rotations_np.matrix_to_quat(rec.ori)  # the (permuted) quaternion as it was read
    return dataclasses.replace(rec, ori=rotations_np.quat_to_matrix(np.roll(q, 1, axis=-1)))


def _transpose(rec: Recording) -> Recording:
    return dataclasses.replace(rec, ori=np.swapaxes(rec.ori, -1, -2))


def _acc_scale(rec: Recording) -> Recording:
    return rec if rec.acc is None else dataclasses.replace(rec, acc=rec.acc.astype(np.float64) * GRAVITY)


def _acc_remove_gravity(rec: Recording) -> Recording:
    if rec.acc is None:
        return rec
    return dataclasses.replace(rec, acc=rec.acc.astype(np.float64) - np.array([0.0, GRAVITY, 0.0]))


def held_runs(ori: np.ndarray, fps: float, min_s: float = HELD_MIN_S) -> list[tuple[int, int]]:
    """[start, stop) frame ranges where every sensor repeats the frame before `start` unchanged, >= min_s long."""
    same = np.all(np.abs(np.diff(ori.reshape(ori.shape[0], -1), axis=0)) < 1e-7, axis=1)  # frame t+1 == frame t
    runs, t, n = [], 0, len(same)
    while t < n:
        if same[t]:
            u = t
            while u < n and same[u]:
                u += 1
            if (u - t) / fps >= min_s:
                runs.append((t + 1, u + 1))
            t = u
        else:
            t += 1
    return runs


def _interpolate_held(rec: Recording) -> Recording:
    """Held frames replaced by slerp (orientations) and linear interpolation (the rest) across each run."""
    T = rec.num_frames
    ori = rec.ori.astype(np.float64).copy()
    q = rotations_np.matrix_to_quat(ori)
    vecs = {k: getattr(rec, k).astype(np.float64).copy() for k in ("acc", "gyro", "mag")
            if getattr(rec, k) is not None}
    for start, stop in held_runs(rec.ori, rec.fps):
        a, b = start - 1, min(stop, T - 1)
        if b <= a or stop >= T:
            continue  # held to the end: nothing to interpolate towards
        t = (np.arange(start, stop) - a) / (b - a)
        qq = rotations_np.quat_slerp(np.broadcast_to(q[a], (len(t),) + q[a].shape),
                                     np.broadcast_to(q[b], (len(t),) + q[b].shape), t[:, None])
        ori[start:stop] = rotations_np.quat_to_matrix(qq)
        for v in vecs.values():
            v[start:stop] = v[a] + (v[b] - v[a]) * t[:, None, None]
    return dataclasses.replace(rec, ori=ori, **vecs)


FIXES: dict[str, tuple[Callable[[Recording], Recording], str]] = {
    "xyzw": (_xyzw, "the quaternions are x, y, z, w (scalar last): reorder them to w, x, y, z"),
    "transpose": (_transpose, "the matrices are R_sensor_world: use their transposes (R_world_sensor = R^T)"),
    "mirror-x": (lambda r: _world(r, MIRROR_X), ("the world frame is left-handed: mirror it (R -> M R M, "
                                                 "acc -> M acc, M = diag(-1, 1, 1))")),
    "swap-forearms": (_swap(L_ARM, R_ARM), "swap the left and right forearm sensors"),
    "swap-lower-legs": (_swap(L_LEG, R_LEG), "swap the left and right lower-leg sensors"),
    "swap-head-pelvis": (_swap(HEAD, PELVIS), "swap the head and pelvis sensors"),
    "swap-arms-legs": (lambda r: _swap(R_ARM, R_LEG)(_swap(L_ARM, L_LEG)(r)),
                       "swap each forearm sensor with the lower-leg sensor of its side"),
    "acc-g": (_acc_scale, "the accelerations are in g: multiply them by 9.81 (m/s^2)"),
    "acc-remove-gravity": (_acc_remove_gravity, ("the world-frame accelerations include gravity: subtract "
                                                 "(0, 9.81, 0)")),
    "interpolate-held": (_interpolate_held, "interpolate across the held (repeated) frames"),
}


def _up_fix(axis: str) -> Callable[[Recording], Recording]:
    def fix(rec: Recording) -> Recording:
        return _world(rec, _axis_to_y(axis))
    return fix


for _ax in ("+x", "-x", "+z", "-z", "-y"):
    FIXES[f"up{_ax}"] = (_up_fix(_ax),
                         f"the world's up is {_ax.upper()}: rotate the world so that it is +Y (R -> C R, acc -> C acc)")


def apply_fix(rec: Recording, name: str) -> Recording:
    """`rec` with the fix `name` applied: a key of `FIXES`, or several joined by "," (a finding's `fixes` entry for
    a pair, applied in order); raises KeyError for an unknown name."""
    for n in name.split(","):
        rec = FIXES[n][0](rec)
    return rec


# ------------------------------------------------------------------------------------------------ measurements


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over axis 0 (edges: the shorter window)."""
    if n <= 1:
        return x
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), x], axis=0), axis=0)
    T = x.shape[0]
    lo = np.clip(np.arange(T) - n // 2, 0, T)
    hi = np.clip(np.arange(T) + n - n // 2, 0, T)
    return (c[hi] - c[lo]) / (hi - lo).reshape((-1,) + (1,) * (x.ndim - 1))


def up_axes(ori: np.ndarray) -> np.ndarray:
    """(T, 2, 3): the world direction of the pelvis's and the head's up axis (segment +Y) per frame."""
    return np.stack([ori[:, PELVIS, :, 1], ori[:, HEAD, :, 1]], axis=1).astype(np.float64)


def spine_kinematics(ori: np.ndarray, acc: np.ndarray, fps: float) -> tuple[float, float]:
    """(scale, correlation) of the head-minus-pelvis acceleration against the spine's kinematics.

    The head sensor sits about `SPINE_LENGTH` above the pelvis sensor along the mean of their up axes, so
    a_head - a_pelvis ~ d^2/dt^2 [L (u_pelvis + u_head) / 2] (world-frame free or gravity-included
    accelerations alike: gravity cancels in the difference). Both sides are smoothed over 0.1 s; the scale is the
    least-squares factor (about 0.4-1 for m/s^2 and correct conventions, 10x smaller in g, negative with the head and
    pelvis swapped), the correlation says how much of the signal it explains (a few tenths: the model is rough).
    """
    ori = ori.astype(np.float64)
    d = SPINE_LENGTH * (ori[:, PELVIS, :, 1] + ori[:, HEAD, :, 1]) / 2
    dd = np.gradient(np.gradient(d, 1 / fps, axis=0), 1 / fps, axis=0)
    rel = acc[:, HEAD].astype(np.float64) - acc[:, PELVIS]
    n = max(round(0.1 * fps), 1)
    dd, rel = _smooth(dd, n), _smooth(rel, n)
    den = float(np.sqrt((dd * dd).sum() * (rel * rel).sum()))
    if den == 0:
        return 0.0, 0.0
    return float((dd * rel).sum() / max((dd * dd).sum(), 1e-12)), float((dd * rel).sum() / den)


def relative(ori: np.ndarray, s: int) -> np.ndarray:
    """(T, 3, 3) R_pelvis^T R_s: sensor s in the pelvis's frame."""
    return np.einsum("tji,tjk->tik", ori[:, PELVIS].astype(np.float64), ori[:, s].astype(np.float64))


def forearm_side(ori: np.ndarray, s: int) -> float:
    """Mean over frames of (down + forward) component of forearm s's bone in the pelvis frame: > 0 for a forearm
    on its own side (hands hang or work in front), < 0 for the other side's (its bone axis points up and back)."""
    bone = relative(ori, s) @ BONE_AXIS[s]
    return float(np.mean(-bone[:, 1] + bone[:, 2]))


def heading_deg(R: np.ndarray) -> np.ndarray:
    """(T,) heading (deg, about world +Y, 0 = facing +Z) of the forward axis (+Z) of rotations R (T, 3, 3)."""
    f = R[:, :, 2]
    return np.degrees(np.arctan2(f[:, 0], f[:, 2]))


def angular_speed(ori: np.ndarray, fps: float) -> np.ndarray:
    """(T - 1, S) angular speed (deg/s) of each sensor between frames."""
    rel = np.einsum("tsji,tsjk->tsik", ori[:-1].astype(np.float64), ori[1:].astype(np.float64))
    c = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(c)) * fps


def _circ_mean_deg(h: np.ndarray) -> float:
    return float(np.degrees(np.angle(np.mean(np.exp(1j * np.radians(h))))))


# ------------------------------------------------------------------------------------------------ checks


def timing(rec: Recording) -> list[Finding]:
    """Sample rate from the timestamps, gaps, and runs of frames repeated unchanged (held dropouts)."""
    out = []
    T = rec.num_frames
    if rec.timestamps is not None and T > 2:
        dt = np.diff(rec.timestamps)
        med = float(np.median(dt))
        gaps = np.flatnonzero(dt > GAP_FACTOR * med)
        ev = {"rate_hz": round(1 / med, 3), "stated_fps": rec.fps, "gaps": len(gaps)}
        if len(gaps):
            g = int(gaps[np.argmax(dt[gaps])])
            out.append(Finding("timing", True, f"{len(gaps)} gap(s) in the timestamps, the longest "
                               f"{dt[g]:.3f} s after t = {rec.timestamps[g]:.3f} s (frame {g}); the model assumes "
                               f"evenly spaced frames", ev | {"longest_gap_s": round(float(dt[g]), 4)},
                               "re-record, or cut the recording at the gap; small gaps: resample the file to even "
                               "timestamps"))
        else:
            out.append(Finding("timing", False, f"timestamps: {1 / med:.2f} Hz, no gaps", ev))
    else:
        out.append(Finding("timing", False, f"no timestamps: {rec.fps:g} Hz as stated by the file or its format",
                           {"stated_fps": rec.fps}))
    runs = held_runs(rec.ori, rec.fps)
    if runs:
        longest = max(runs, key=lambda r: r[1] - r[0])
        frames = sum(b - a for a, b in runs)
        out.append(Finding(
            "dropouts", True,
            f"{len(runs)} run(s) of frames repeated unchanged in all sensors ({frames} frames); the longest "
            f"{(longest[1] - longest[0]) / rec.fps:.2f} s from frame {longest[0]} (t = {longest[0] / rec.fps:.2f} s): "
            f"a dropout the driver held",
            {"runs": [[int(a), int(b)] for a, b in runs]},
            "interpolate across them (`--fix interpolate-held`), or re-record with a steadier link",
            ["interpolate-held"]))
    else:
        out.append(Finding("dropouts", False, f"no held frames (no run of {HELD_MIN_S:g} s repeated unchanged)"))
    return out


def _orientation_failures(rec: Recording) -> dict[str, str]:
    """The physical orientation checks that fail on `rec`: name -> why (empty when all pass)."""
    fail = {}
    ori = rec.ori.astype(np.float64)
    up = up_axes(ori).mean(0)  # (2, 3)
    for i, who in enumerate(("pelvis", "head")):
        if up[i, 1] < UPRIGHT_MIN:
            fail[f"{who}_upright"] = (f"the {who}'s up axis averages ({up[i, 0]:+.2f}, {up[i, 1]:+.2f}, "
                                      f"{up[i, 2]:+.2f}) in the world, not +Y")
    if rec.acc is not None and rec.acc_frame == "world":
        _, corr = spine_kinematics(ori, rec.acc, rec.fps)
        if corr < SPINE_CORR_MIN:
            fail["spine"] = (f"the head-minus-pelvis acceleration does not follow the orientations (correlation "
                             f"{corr:+.2f}, expected > {SPINE_CORR_MIN:g})")
    for s, who in ((L_ARM, "left forearm"), (R_ARM, "right forearm")):
        side = forearm_side(ori, s)
        if side < FOREARM_SIDE_MIN:
            fail[f"side_{s}"] = (f"the {who}'s bone points up and back of the pelvis on average (side score "
                                 f"{side:+.2f}, expected > {FOREARM_SIDE_MIN:g}): it looks like the other side's")
    for s, who in ((L_LEG, "left lower leg"), (R_LEG, "right lower leg")):
        down = float(np.mean((relative(ori, s) @ BONE_AXIS[s])[:, 1] * -1))
        if down < LEG_DOWN_MIN:
            fail[f"leg_{s}"] = f"the {who}'s bone points down only {down:+.2f} on average (cos to the pelvis's down)"
    return fail


ORIENTATION_FIXES = ("xyzw", "transpose", "up+z", "up-z", "up+x", "up-x", "up-y", "mirror-x", "swap-forearms",
                     "swap-head-pelvis", "swap-arms-legs")
# Fixes the cues cannot tell apart, and why (checked when several fixes pass).
_WHY = {frozenset({"mirror-x", "swap-forearms"}): (
    "a mirrored (left-handed) world and swapped forearm sensors look the same to every cue here: physics is "
    "mirror-symmetric, and the lower legs, whose bones point down on either side, do not show which side they are "
    "on; apply the one that matches your setup")}


def orientation(rec: Recording) -> list[Finding]:
    """Up axis, handedness, R versus R^T, quaternion order and sensor order, by trying the single fixes (and pairs
    of a convention fix with an up-axis fix) on the failing physical checks."""
    if not rec.calibrated:
        return [Finding("orientation", False, "raw sensor orientations (calibrated=false): the body-frame checks "
                        "need a calibration; pass --calibration FILE from `imupose calibrate` to run them")]
    fail = _orientation_failures(rec)
    up = up_axes(rec.ori).mean(0).mean(0)
    ev = {"mean_up_axis": np.round(up, 3).tolist()}
    if rec.acc is not None and rec.acc_frame == "world":
        k, corr = spine_kinematics(rec.ori, rec.acc, rec.fps)
        ev.update(spine_scale=round(k, 3), spine_correlation=round(corr, 3))
    ev.update(forearm_side=[round(forearm_side(rec.ori, s), 3) for s in (L_ARM, R_ARM)])
    if not fail:
        return [Finding("orientation", False, "orientations: the world is Y up, the pelvis and head stay upright, "
                        "the forearms are on their own sides"
                        + (", and the accelerations agree with the orientations" if "spine_scale" in ev else ""), ev)]
    ev["failed"] = fail
    cands = [(f,) for f in ORIENTATION_FIXES]
    passing = [c for c in cands if not _orientation_failures(_apply_all(rec, c))]
    if not passing:
        ups = [f for f in ORIENTATION_FIXES if f.startswith("up")]
        pairs = [(a, u) for a in ("xyzw", "transpose", "mirror-x", "swap-forearms", "swap-head-pelvis") for u in ups]
        passing = [c for c in pairs if not _orientation_failures(_apply_all(rec, c))]
    names = [",".join(c) for c in passing]
    why = "; ".join(fail.values())
    if not passing:
        return [Finding("orientation", True, f"the orientations fail physical checks and no single convention fix "
                        f"explains it: {why}", ev,
                        "check the quaternion order, R vs R^T, the world axes and the sensor order in your exporter "
                        "(docs/own_sensors.md, 'When it does not work')")]
    texts = "; or ".join(" and ".join(FIXES[f][1] for f in c) + f" (`--fix {' --fix '.join(c)}`)" for c in passing)
    if len(passing) == 1:
        return [Finding("orientation", True, f"{why}. One fix explains it (below)", ev, texts, names)]
    reason = _WHY.get(frozenset(names), "several fixes pass the same checks")
    return [Finding("orientation", True, f"{why}. Cannot tell which of {len(passing)} fixes it is (below): {reason}",
                    ev, texts, names, cannot_tell=True)]


def _apply_all(rec: Recording, names) -> Recording:
    for n in names:
        rec = apply_fix(rec, n)
    return rec


def accelerations(rec: Recording) -> list[Finding]:
    """Units and gravity from the magnitudes (and, for free world acceleration, the spine fit's scale)."""
    if rec.acc is None:
        return [Finding("accelerations", False, "no accelerations in the recording")]
    acc = rec.acc.astype(np.float64)
    mag = np.linalg.norm(acc, axis=-1)
    if rec.acc_frame == "world":
        m = acc.mean(axis=(0, 1))
        ev = {"mean_m_s2": np.round(m, 3).tolist(), "p95_magnitude": round(float(np.percentile(mag, 95)), 3)}
        if np.linalg.norm(m) > 0.5 * GRAVITY and m[1] > 0.8 * np.linalg.norm(m):
            return [Finding("accelerations", True, f"the world-frame accelerations average {m[1]:.2f} m/s^2 up: "
                            f"gravity is included (free acceleration averages about 0)", ev,
                            FIXES["acc-remove-gravity"][1] + " (`--fix acc-remove-gravity`)", ["acc-remove-gravity"])]
        if 0.5 < np.linalg.norm(m) < 1.5 and m[1] > 0.8 * np.linalg.norm(m):
            return [Finding("accelerations", True, f"the world-frame accelerations average {m[1]:.2f} up: gravity "
                            f"included and in g", ev, "multiply by 9.81 and subtract gravity "
                            "(`--fix acc-g --fix acc-remove-gravity`)", ["acc-g,acc-remove-gravity"])]
        k, corr = spine_kinematics(rec.ori, acc, rec.fps)
        ev.update(spine_scale=round(k, 3), spine_correlation=round(corr, 3))
        if corr >= SPINE_CORR_MIN and SPINE_SCALE_G[0] <= k <= SPINE_SCALE_G[1] and ev["p95_magnitude"] < 3.0:
            return [Finding("accelerations", True, f"the accelerations look like g, not m/s^2: the spine fit's scale "
                            f"is {k:.3f} (m/s^2 data: about 0.2-2) and 95% of magnitudes are below "
                            f"{ev['p95_magnitude']:.2f}", ev, FIXES["acc-g"][1] + " (`--fix acc-g`)", ["acc-g"])]
        if corr < SPINE_CORR_MIN:
            return [Finding("accelerations", False, "free accelerations (about 0 on average); their units cannot be "
                            "checked against the orientations here (the spine fit explains too little)", ev)]
        return [Finding("accelerations", False, f"free accelerations in m/s^2 (mean about 0; spine fit scale "
                        f"{k:.2f})", ev)]
    still = _still_frames(rec)
    ev = {"still_frames": int(still.sum())}
    if still.sum() < 10:
        return [Finding("accelerations", False, "sensor-frame accelerations, but too few still frames to check "
                        "their units", ev)]
    rest = float(np.median(mag[still]))
    ev["median_at_rest"] = round(rest, 3)
    if 0.7 < rest < 1.3:
        return [Finding("accelerations", True, f"at rest the accelerometers read {rest:.2f}: the unit is g",
                        ev, FIXES["acc-g"][1] + " (`--fix acc-g`)", ["acc-g"])]
    if rest < 0.3 * GRAVITY:
        return [Finding("accelerations", True, f"at rest the accelerometers read {rest:.2f}: gravity is removed, "
                        f"but acc_frame says sensor (gravity included)", ev,
                        "store acc_frame='inertial' for free acceleration, or the raw accelerometer")]
    return [Finding("accelerations", False, f"at rest the accelerometers read {rest:.2f} m/s^2 (gravity "
                    f"included, m/s^2)", ev)]


def _still_frames(rec: Recording) -> np.ndarray:
    sp = angular_speed(rec.ori, rec.fps)
    return np.concatenate([[False], np.all(sp < STILL_DEG_S, axis=1)])


def gravity_convention(rec: Recording) -> list[Finding]:
    """Raw recordings with accelerometer readings: R versus R^T and the quaternion order from whether R f (the
    specific force turned into the world) stays one direction (up) over the still moments, in whatever orientation
    each sensor had then (a sensor still: turning under `STILL_DEG_S`, |f| within 5% of its median). Needs still
    moments in several orientations: one still pose fits any convention."""
    if rec.calibrated or rec.acc is None or rec.acc_frame != "sensor":
        return []
    f = rec.acc.astype(np.float64)
    mag = np.linalg.norm(f, axis=-1)
    speed = angular_speed(rec.ori, rec.fps)
    speed = np.concatenate([speed[:1], np.maximum(speed[1:], speed[:-1]), speed[-1:]])  # (T, S), both neighbours
    quiet = (np.abs(mag - np.median(mag, axis=0)) < 0.05 * np.median(mag, axis=0)) & (speed < STILL_DEG_S)
    if quiet.sum(axis=0).min() < 10:
        return [Finding("gravity_convention", False, "too few quiet frames to check R against gravity")]
    scores = {}
    for name in ("as-is", "transpose", "xyzw"):
        R = (rec if name == "as-is" else apply_fix(rec, name)).ori.astype(np.float64)
        g = np.einsum("tsij,tsj->tsi", R, f)
        g /= np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-9)
        # spread: the angle whose cosine is the mean resultant length of the unit gravity directions, per sensor
        res = np.mean([np.linalg.norm(g[quiet[:, s], s].mean(0)) for s in range(f.shape[1])])
        scores[name] = float(np.degrees(np.arccos(min(res, 1.0))))
    best = min(scores, key=scores.get)
    ev = {"gravity_spread_deg": {k: round(v, 2) for k, v in scores.items()}}
    if best == "as-is" or scores["as-is"] < GRAVITY_SPREAD_MAX or scores[best] > 0.5 * scores["as-is"]:
        return [Finding("gravity_convention", False, f"gravity stays one direction in the sensors' world frames "
                        f"(spread {scores['as-is']:.1f} deg over the still moments): R maps sensor to world", ev)]
    return [Finding("gravity_convention", True, f"gravity in the sensors' world frames stays one direction only with "
                    f"`--fix {best}` (spread {scores[best]:.1f} deg against {scores['as-is']:.1f} as read)", ev,
                    FIXES[best][1] + f" (`--fix {best}`)", [best])]


def heading(rec: Recording) -> list[Finding]:
    """The head's and lower legs' headings relative to the pelvis: a constant offset or a drift between the first
    and the last fifth of the recording (magnetic disturbance, or a 6-axis fusion's heading)."""
    if not rec.calibrated:
        return []
    ori = rec.ori.astype(np.float64)
    T = rec.num_frames
    n = max(T // 5, 1)
    ev, bad = {}, []
    for s, who in ((HEAD, "head"), (L_LEG, "left lower leg"), (R_LEG, "right lower leg")):
        h = heading_deg(relative(ori, s))
        mean = _circ_mean_deg(h)
        drift = (_circ_mean_deg(h[-n:]) - _circ_mean_deg(h[:n]) + 180) % 360 - 180
        ev[who] = {"mean_deg": round(mean, 1), "drift_deg": round(drift, 1)}
        if abs(mean) > HEADING_MAX_DEG:
            bad.append(f"the {who} faces {mean:+.0f} deg from the pelvis on average")
        elif abs(drift) > HEADING_MAX_DEG:
            bad.append(f"the {who}'s heading relative to the pelvis drifts {drift:+.0f} deg from the first to the "
                       f"last fifth")
    hp = np.unwrap(np.radians(heading_deg(ori[:, PELVIS])))
    ev["pelvis_heading_range_deg"] = round(float(np.degrees(np.ptp(hp))), 1)
    if bad:
        return [Finding("heading", True, "; ".join(bad) + ": the sensors disagree about north", ev,
                        "reset the heading (re-run `imupose calibrate` at the start), move away from steel and "
                        "magnets, or use the heading-free model (`--checkpoint pitchroll3`)")]
    return [Finding("heading", False, f"the head and lower legs face the pelvis's way (within {HEADING_MAX_DEG:g} "
                    f"deg, no drift past it); the pelvis turns over {ev['pelvis_heading_range_deg']:.0f} deg (turning "
                    f"and heading drift of all sensors together cannot be told apart without a reference)", ev)]


def start_pose(rec: Recording, seconds: float = 1.0) -> list[Finding]:
    """Whether the recording starts in a still T-pose or I-pose that `imupose calibrate --pose` could use."""
    n = max(round(seconds * rec.fps), 2)
    if rec.num_frames < n + 1:
        return [Finding("start_pose", False, f"shorter than {seconds:g} s: no calibration pose to look for")]
    sp = angular_speed(rec.ori[: n + 1], rec.fps)
    still = bool(np.all(np.median(sp, axis=0) < STILL_DEG_S))
    ev = {"median_speed_deg_s": np.round(np.median(sp, axis=0), 1).tolist()}
    need = not rec.calibrated
    if not still:
        return [Finding("start_pose", need, f"the first {seconds:g} s are not still (median angular speeds up to "
                        f"{max(ev['median_speed_deg_s']):.0f} deg/s): no calibration pose there"
                        + ("; raw orientations need one" if need else ""), ev,
                        "start the recording with 1-2 s of a still I-pose (arms down) or T-pose" if need else "")]
    if rec.calibrated:
        bones = [float(np.mean(relative(rec.ori[:n], s) @ BONE_AXIS[s] @ np.array([0, -1.0, 0])))
                 for s in (L_ARM, R_ARM)]
        side = [float(np.mean(relative(rec.ori[:n], s) @ BONE_AXIS[s] @ BONE_AXIS[s])) for s in (L_ARM, R_ARM)]
        pose = "ipose" if min(bones) > 0.8 else "tpose" if min(side) > 0.8 else None
        ev.update(forearm_down=np.round(bones, 2).tolist(), forearm_sideways=np.round(side, 2).tolist())
    else:
        pose = "ipose"  # raw sensor axes say nothing about the pose; the user knows which they held
    if pose is None:
        return [Finding("start_pose", False, f"the first {seconds:g} s are still, but neither a T-pose nor an "
                        f"I-pose", ev)]
    return [Finding("start_pose", False, f"starts with {seconds:g} s still"
                    + (f" in a {'T' if pose == 'tpose' else 'I'}-pose" if rec.calibrated else "")
                    + f": `imupose calibrate --pose {pose if rec.calibrated else 'ipose|tpose'} --seconds {seconds:g}` "
                    f"could use it", ev)]


def body_rates(ori: np.ndarray, fps: float) -> np.ndarray:
    """(T - 1, S, 3) angular velocity in each sensor's own axes (rad/s) from consecutive orientations:
    log(R_t^T R_t+1) * fps, what a gyroscope in those axes measures."""
    rel = np.einsum("tsji,tsjk->tsik", ori[:-1].astype(np.float64), ori[1:].astype(np.float64))
    q = rotations_np.matrix_to_quat(rel)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    ang = 2 * np.arctan2(s, q[..., :1])
    return np.where(s > 1e-12, q[..., 1:] / np.maximum(s, 1e-12) * ang, 2 * q[..., 1:]) * fps


def gyro_fit(ori: np.ndarray, gyro: np.ndarray, fps: float) -> np.ndarray:
    """(S,) share of each gyroscope's signal explained by the orientations' body rates (1 - residual / signal):
    about 1 when R maps sensor axes to the world, much less for R^T (whose rates are the world-frame ones, negated)
    or another quaternion order. Raw orientations only: a calibrated segment's axes differ from its sensor's."""
    w_r = body_rates(ori, fps)
    w_g = (gyro[:-1].astype(np.float64) + gyro[1:]) / 2
    res = np.sum((w_r - w_g) ** 2, axis=(0, 2))
    return 1 - res / np.maximum(np.sum(w_g ** 2, axis=(0, 2)), 1e-12)


GYRO_FIT_MIN = 0.8


def gyro_convention(rec: Recording) -> list[Finding]:
    """With gyroscopes: R versus R^T and the quaternion order from how well the orientations' own rotation rates
    match the gyroscopes (`gyro_fit`)."""
    if rec.gyro is None or rec.num_frames < 10:
        return []
    if rec.calibrated:
        return [Finding("gyro_convention", False, "gyroscopes not compared: calibrated segment axes differ from the "
                        "sensors' own by the mounting (the check runs on raw recordings)")]
    scores = {name: float(np.median(gyro_fit(rec.ori if name == "as-is" else apply_fix(rec, name).ori, rec.gyro,
                                             rec.fps))) for name in ("as-is", "transpose", "xyzw")}
    ev = {"gyro_fit": {k: round(v, 3) for k, v in scores.items()}}
    best = max(scores, key=scores.get)
    if scores["as-is"] >= GYRO_FIT_MIN or best == "as-is":
        return [Finding("gyro_convention", False, f"the orientations turn as the gyroscopes say (fit "
                        f"{scores['as-is']:.2f}, median over sensors)", ev)]
    if scores[best] < GYRO_FIT_MIN:
        return [Finding("gyro_convention", True, f"the orientations do not turn as the gyroscopes say (fit "
                        f"{scores['as-is']:.2f}; {best}: {scores[best]:.2f}): check the gyroscope units (rad/s) and "
                        f"axes", ev, "gyroscopes in rad/s, in the sensor's own axes")]
    return [Finding("gyro_convention", True, f"the orientations turn as the gyroscopes say only after `--fix {best}` "
                    f"(fit {scores[best]:.2f} against {scores['as-is']:.2f} as read)", ev,
                    FIXES[best][1] + f" (`--fix {best}`)", [best])]


CHECKS = (timing, orientation, gravity_convention, gyro_convention, accelerations, heading, start_pose)


def examine(rec: Recording) -> list[Finding]:
    """Every check on `rec`, in report order. The heading check reads the body frames, so it waits for a failed
    orientation check to be fixed first (its result would only echo that problem)."""
    out = []
    for check in CHECKS:
        if check is heading and any(f.problem for f in out if f.check in ("orientation", "gyro_convention")):
            out.append(Finding("heading", False, "not checked: fix the orientation problem first"))
            continue
        out += check(rec)
    return out
