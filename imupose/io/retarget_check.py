"""The retargeting self-check run at prepare time: does the SMPL motion still look like the source?

Two tests per file, both on the source frames (before resampling):

1. **Positions.** Each mapped segment (from a joint's nearest mapped SMPL ancestor to the joint), rebuilt by SMPL
   forward kinematics from the retargeted rotations: the segment's canonical T-pose direction (`retarget`) turned
   by the ancestor's global rotation, times the source's length (median over the frames), against the source's
   own vector. The deviation is the 90th-percentile distance over the frames divided by the body's height
   (pelvis-to-head plus the leg); over `POSITION_TOL` fails. The hips hang off the pelvis at offsets that differ
   between rigs: for them only the side is tested (the left hip at +x of the pelvis frame, by at least `SIDE_TOL`
   of its length); the collars' place on the chest is not tested (their bone to the shoulder is). This catches a
   joint mapped to the wrong place in a chain, a chain on the wrong limb, a bad reference, the hips swapped.
2. **Hinges.** In the frames where a knee or elbow is bent more than `HINGE_BENT_DEG`, the median share of the
   bend about the anatomical axis: knees about +x (SMPL local), the left elbow about -y and the right about +y.
   Under `HINGE_TOL` fails: a twisted thigh or forearm moves the bend to another axis, a left/right label swap or a
   body turned backwards flips its sign. A clip without such frames is reported as untested, not failed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from imupose.core import smpl
from imupose.geometry import rotations_np
from imupose.io import retarget

POSITION_TOL = 0.05  # of the body's height, per segment
SIDE_TOL = 0.2  # a hip or collar lies at least this share of its length on its own side
HINGE_TOL = 0.5  # median cosine between the bend axis and the anatomical axis
HINGE_BENT_DEG = 20.0
HINGE_MIN_FRAMES = 5
POLICIES = ("auto", "skip", "keep")
_HINGES = {"left_knee": (1.0, 0.0, 0.0), "right_knee": (1.0, 0.0, 0.0),
           "left_elbow": (0.0, -1.0, 0.0), "right_elbow": (0.0, 1.0, 0.0)}
_BRANCH = {"left_hip", "right_hip"}  # off the pelvis: only their side is tested
_UNTESTED = {"left_collar", "right_collar"}  # spine3 -> collar: rigs put the collar joint anywhere near the chest


@dataclasses.dataclass(frozen=True)
class CheckResult:
    ok: bool
    position_dev: dict  # SMPL joint -> deviation (fraction of height)
    hinges: dict  # SMPL joint -> median cosine, or None where untested
    problems: tuple[str, ...]

    def summary(self) -> dict:
        worst = sorted(self.position_dev.items(), key=lambda kv: -kv[1])[:3]
        return {"ok": bool(self.ok), "position_dev_max": round(float(max(self.position_dev.values(), default=0.0)), 4),
                "worst_joints": {k: round(float(v), 4) for k, v in worst},
                "hinges": {k: (None if v is None else round(float(v), 3)) for k, v in self.hinges.items()},
                "problems": list(self.problems)}

    def reason(self) -> str:
        return "retarget self-check failed: " + "; ".join(self.problems)


def _rotvec(R):
    q = rotations_np.matrix_to_quat(R)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    return q[..., 1:] / np.maximum(s, 1e-12) * ang


def _smpl_globals(rot: np.ndarray) -> np.ndarray:
    D = np.empty_like(rot, dtype=np.float64)
    for k, p in enumerate(smpl.PARENTS):
        D[:, k] = rot[:, k] if p < 0 else D[:, p] @ rot[:, k]
    return D


def check(data, jm: retarget.JointMap, rot: np.ndarray) -> CheckResult:
    """Checks SMPL local rotations `rot` (T, 24, 3, 3) retargeted from `data` (a BVHData) with joint map `jm`."""
    sk = data.skeleton
    rot = np.asarray(rot, np.float64)
    W = np.asarray(jm.world, float)
    _, P = retarget._fk(data.local_rotations(), data.translations(), sk.parents)
    Pw = P @ W.T
    idx = {k: sk.index(b) for k, b in jm.joints.items() if b in sk.names}
    D = _smpl_globals(rot)
    names = smpl.JOINT_NAMES
    # Each mapped segment (from the nearest mapped SMPL ancestor a to joint k), in the source's file units (the
    # ratio to the height needs no unit): SMPL's T-pose direction turned by a's global rotation, times the source's
    # length, against the source's own vector.
    seg, side = {}, {}
    for k, name in enumerate(names):
        if k == 0 or name not in idx or name in _UNTESTED:
            continue
        a = smpl.PARENTS[k]
        while a > 0 and names[a] not in idx:
            a = smpl.PARENTS[a]
        v = Pw[:, idx[name]] - Pw[:, idx[names[a]]]
        length = float(np.median(np.linalg.norm(v, axis=-1)))
        if name in _BRANCH:  # hips off the pelvis, collars off spine3: only the side is SMPL's (template offsets vary)
            lat = np.einsum("tji,tj->ti", D[:, a], v)[:, 0] / max(length, 1e-12)
            side[name] = float(np.median(lat))
            continue
        u = np.asarray(retarget.CANONICAL_DIRECTIONS[names[a]], float)
        seg[name] = (length * np.einsum("tij,j->ti", D[:, a], u / np.linalg.norm(u)), v)
    height = _height(Pw, idx)
    dev = {n: float(np.percentile(np.linalg.norm(p - q, axis=-1), 90)) / max(height, 1e-9)
           for n, (p, q) in seg.items()}
    problems = []
    bad = [n for n, d in dev.items() if d > POSITION_TOL]
    if bad:
        problems.append("joint positions off by more than {:.0%} of the height at {}".format(
            POSITION_TOL, ", ".join(f"{n} ({dev[n]:.0%})" for n in sorted(bad, key=lambda n: -dev[n]))))
    for name, x in side.items():
        want = 1.0 if name.startswith("left") else -1.0
        if x * want < SIDE_TOL:
            problems.append(f"{name} lies on the body's {'left' if x > 0 else 'right'} (x = {x:+.2f} of its length)")
    hinges = {}
    for name, axis in _HINGES.items():
        if name not in idx:
            continue
        rv = _rotvec(rot[:, names.index(name)])
        ang = np.linalg.norm(rv, axis=-1)
        bent = ang > np.deg2rad(HINGE_BENT_DEG)
        if int(bent.sum()) < HINGE_MIN_FRAMES:
            hinges[name] = None
            continue
        c = float(np.median((rv[bent] @ np.asarray(axis)) / ang[bent]))
        hinges[name] = c
        if c < HINGE_TOL:
            ax = "".join(("+" if v > 0 else "-") + "xyz"[i] for i, v in enumerate(axis) if v)
            problems.append(f"{name} bends about {ax} in only {c:.2f} (cosine, median; needs {HINGE_TOL})")
    return CheckResult(ok=not problems, position_dev=dev, hinges=hinges, problems=tuple(problems))


def _height(Pw, idx) -> float:
    """Pelvis to head plus the longer leg (hip-knee-ankle), median over the frames; a rough body height."""
    def seg(a, b):
        if a not in idx or b not in idx:
            return 0.0
        return float(np.median(np.linalg.norm(Pw[:, idx[a]] - Pw[:, idx[b]], axis=-1)))

    top = max(seg("pelvis", k) for k in ("head", "neck", "spine3"))
    legs = max(seg("left_hip", "left_knee") + seg("left_knee", "left_ankle"),
               seg("right_hip", "right_knee") + seg("right_knee", "right_ankle"))
    return top + legs


def skips(policy: str, skeleton_name: str) -> bool:
    """Whether a file retargeted with the map `skeleton_name` is skipped when it fails, under `policy` ("auto" skips
    detected and user maps and keeps the built-in ones, whose retargeting was checked by eye)."""
    if policy == "auto":
        return skeleton_name.removesuffix("-prefixed") not in retarget.BUILTIN
    return policy == "skip"
