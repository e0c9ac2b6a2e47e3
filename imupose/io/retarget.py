"""Retargeting BVH skeletons to SMPL-24 local rotations through joint maps and T-pose references.

How it works (the assumptions are spelled out in docs/retargeting.md):

1. Forward kinematics of the BVH gives each joint's global orientation G_j(t) (world <- joint
   frame). The BVH world is assumed Y up (a map may give a `world` rotation otherwise).
2. Each mapped BVH joint j gets a T-pose reference orientation A_j: the orientation its frame
   would have if the skeleton stood in the canonical SMPL T-pose (Y up, facing +Z, left = +X).
   - `rest: "tpose"` (SMPL, Xsens MVN): the BVH zero pose already is that T-pose, A_j = G0_j.
   - `rest: "construct"` (Bandai, CMU, default for user maps): from the skeleton's bone
     directions plus a twist rule. The bone (from j to the BVH joint of the next mapped SMPL joint
     down the chain, else its first child or End Site, else the incoming bone) is turned onto the
     canonical T-pose direction of that SMPL segment (`CANONICAL_DIRECTIONS`). The twist about
     the bone is fixed by, in order: an explicit `twist` rule in the map (a local axis of the
     joint that should point along a world direction, e.g. the knee's hinge axis along +X), the
     left-right line of the children for the branch joints (pelvis: hips, spine3: collars), or
     else the minimal swing from the zero pose (no added twist).
3. The SMPL segment's global rotation relative to the T-pose is D_k = W G_j A_j^T (W the world
   rotation), and SMPL local rotations are L_k = D_parent(k)^T D_k; L_0 = D_0 is the root.
   SMPL joints the map leaves out get L = identity (D_k = D_parent(k)): they are either folded
   into the next mapped joint (a BVH joint between two mapped ones adds its rotation to the
   lower one) or treated as rigid (fingers, toes, the Xsens upper-body set's static legs).
4. `trans` is the BVH position of the pelvis joint in metres minus SMPL's rest pelvis position,
   so SMPL FK puts the pelvis where the BVH has it (skeleton proportions are not retargeted).

Built-in maps: `bandai`, `xsens`, `cmu`, `smpl` (the output of `io.bvh.write_smpl_bvh`), and
JSON files (see `load_joint_map`). `detect` picks a built-in map from the joint names.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from imupose.core import errors, fileio, smpl
from imupose.io import bvh as bvh_io

SMPL = smpl.JOINT_NAMES
_SIDE = {"left": 1.0, "right": -1.0}

# Canonical T-pose direction of each SMPL segment (from the joint to the next one down the
# chain), world frame Y up, facing +Z, left = +X. Idealised rather than SMPL's own rest offsets:
# SMPL's spine curvature and tilted neck are properties of its template, not of a T-pose.
_FOOT = np.array([0.0, -0.44, 0.9]) / np.linalg.norm([0.0, -0.44, 0.9])
CANONICAL_DIRECTIONS = {
    "pelvis": (0, 1, 0), "spine1": (0, 1, 0), "spine2": (0, 1, 0), "spine3": (0, 1, 0),
    "neck": (0, 1, 0), "head": (0, 1, 0),
    "left_hip": (0, -1, 0), "left_knee": (0, -1, 0), "left_ankle": tuple(_FOOT),
    "left_foot": (0, 0, 1),
    "right_hip": (0, -1, 0), "right_knee": (0, -1, 0), "right_ankle": tuple(_FOOT),
    "right_foot": (0, 0, 1),
    "left_collar": (1, 0, 0), "left_shoulder": (1, 0, 0), "left_elbow": (1, 0, 0),
    "left_wrist": (1, 0, 0), "left_hand": (1, 0, 0),
    "right_collar": (-1, 0, 0), "right_shoulder": (-1, 0, 0), "right_elbow": (-1, 0, 0),
    "right_wrist": (-1, 0, 0), "right_hand": (-1, 0, 0),
}  # fmt: skip
# Next joint down the chain used for a segment's direction (SMPL children; pelvis and spine3 branch).
_CHAIN_CHILD = {
    "pelvis": "spine1", "spine1": "spine2", "spine2": "spine3", "spine3": "neck", "neck": "head",
    "left_hip": "left_knee", "left_knee": "left_ankle", "left_ankle": "left_foot",
    "right_hip": "right_knee", "right_knee": "right_ankle", "right_ankle": "right_foot",
    "left_collar": "left_shoulder", "left_shoulder": "left_elbow", "left_elbow": "left_wrist",
    "left_wrist": "left_hand",
    "right_collar": "right_shoulder", "right_shoulder": "right_elbow",
    "right_elbow": "right_wrist", "right_wrist": "right_hand",
}
_LATERAL = {"pelvis": [("left_hip", "right_hip")],
            "spine3": [("left_collar", "right_collar"), ("left_shoulder", "right_shoulder")]}


@dataclasses.dataclass(frozen=True)
class JointMap:
    """How one BVH skeleton maps onto SMPL-24.

    Attributes:
      name: label (recorded in the bank).
      joints: SMPL joint name -> BVH joint name (missing SMPL joints stay identity).
      rest: "tpose" (zero pose = SMPL T-pose) or "construct" (build it, see module doc).
      twist: SMPL joint name -> (local axis (3,), world direction (3,)[, local bone axis (3,)]) twist rules: the
        local axis goes as near the world direction as the bone allows; the bone axis, when given, replaces the
        bone direction read from the zero pose's joint positions.
      unit: metres per BVH unit, or None to guess from the skeleton size.
      world: (3, 3) rotation from the BVH world to the Y-up SMPL world.
    """

    name: str
    joints: dict
    rest: str = "construct"
    twist: dict = dataclasses.field(default_factory=dict)
    unit: float | None = None
    world: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


_BANDAI_JOINTS = {
    "pelvis": "Hips", "spine1": "Spine", "spine3": "Chest", "neck": "Neck", "head": "Head",
    "left_collar": "Shoulder_L", "left_shoulder": "UpperArm_L", "left_elbow": "LowerArm_L",
    "left_wrist": "Hand_L",
    "right_collar": "Shoulder_R", "right_shoulder": "UpperArm_R", "right_elbow": "LowerArm_R",
    "right_wrist": "Hand_R",
    "left_hip": "UpperLeg_L", "left_knee": "LowerLeg_L", "left_ankle": "Foot_L", "left_foot": "Toes_L",
    "right_hip": "UpperLeg_R", "right_knee": "LowerLeg_R", "right_ankle": "Foot_R",
    "right_foot": "Toes_R",
}


def _bandai_twist() -> dict:
    # Every Bandai segment's bone lies along its local +-X. Its local Y is the flexion axis of the
    # limbs (walk clips: knee and elbow rotations are almost purely about local Y, with the same
    # sign on both sides), so local Y goes to SMPL's flexion axes: +X for the legs, +Y / -Y for
    # the left / right arm. The torso carries a constant 90 deg twist in Spine, which leaves the
    # torso's local Z pointing to the body's left: local Z -> +X. Hips: its left hip is at -Y.
    t = {}
    for k in ("spine1", "spine3", "neck", "head"):
        t[k] = ((0, 0, 1), (1, 0, 0))
    t["pelvis"] = ((0, -1, 0), (1, 0, 0))
    for side in ("left", "right"):
        for k in ("hip", "knee", "ankle", "foot"):
            t[f"{side}_{k}"] = ((0, 1, 0), (1, 0, 0))
        for k in ("collar", "shoulder", "elbow", "wrist"):
            t[f"{side}_{k}"] = ((0, 1, 0), (0, _SIDE[side], 0))
    return t


_XSENS_JOINTS = {
    "pelvis": "Hips", "spine1": "Chest", "spine2": "Chest2", "spine3": "Chest4", "neck": "Neck",
    "head": "Head",
    "left_collar": "LeftCollar", "left_shoulder": "LeftShoulder", "left_elbow": "LeftElbow",
    "left_wrist": "LeftWrist",
    "right_collar": "RightCollar", "right_shoulder": "RightShoulder", "right_elbow": "RightElbow",
    "right_wrist": "RightWrist",
    "left_hip": "LeftHip", "left_knee": "LeftKnee", "left_ankle": "LeftAnkle", "left_foot": "LeftToe",
    "right_hip": "RightHip", "right_knee": "RightKnee", "right_ankle": "RightAnkle",
    "right_foot": "RightToe",
}

_CMU_JOINTS = {
    "pelvis": "Hips", "spine1": "LowerBack", "spine2": "Spine", "spine3": "Spine1",
    "neck": "Neck", "head": "Head",
    "left_collar": "LeftShoulder", "left_shoulder": "LeftArm", "left_elbow": "LeftForeArm",
    "left_wrist": "LeftHand",
    "right_collar": "RightShoulder", "right_shoulder": "RightArm", "right_elbow": "RightForeArm",
    "right_wrist": "RightHand",
    "left_hip": "LeftUpLeg", "left_knee": "LeftLeg", "left_ankle": "LeftFoot",
    "left_foot": "LeftToeBase",
    "right_hip": "RightUpLeg", "right_knee": "RightLeg", "right_ankle": "RightFoot",
    "right_foot": "RightToeBase",
}

BUILTIN = {
    "bandai": JointMap("bandai", _BANDAI_JOINTS, rest="construct", twist=_bandai_twist(), unit=0.01),
    "xsens": JointMap("xsens", _XSENS_JOINTS, rest="tpose", unit=0.01),
    # CMU BVH (cgspeed conversion): units of 1/0.45 inch, rest pose near a T-pose facing +Z.
    "cmu": JointMap("cmu", _CMU_JOINTS, rest="construct", unit=0.0254 / 0.45),
    "smpl": JointMap("smpl", {n: n for n in SMPL}, rest="tpose", unit=0.01),
}
# Joints whose presence identifies a built-in skeleton in `detect`.
_SIGNATURES = {
    "smpl": ("pelvis", "left_hip", "right_knee", "spine3", "left_elbow", "right_wrist"),
    "bandai": ("Hips", "UpperLeg_L", "LowerLeg_R", "Chest", "LowerArm_L", "Hand_R"),
    "xsens": ("Hips", "Chest4", "RightCollar", "LeftCollar", "LeftElbow", "RightWrist"),
    "cmu": ("Hips", "LHipJoint", "LeftUpLeg", "RightLeg", "LowerBack", "LeftForeArm"),
}


def detect(names) -> JointMap:
    """Built-in joint map whose signature joints all appear in `names`.

    Raises:
      InputError: no built-in map fits; the message lists the joints found.
    """
    present = set(names)
    for key, sig in _SIGNATURES.items():
        if all(s in present for s in sig):
            return BUILTIN[key]
    raise errors.InputError(
        f"unknown skeleton (not bandai, xsens, cmu or smpl); joints found: {', '.join(names)}; "
        "pass --skeleton FILE with a joint map JSON"
    )


def load_joint_map(path: str | os.PathLike) -> JointMap:
    """Reads a joint map JSON file.

    Format: {"name": "mine", "joints": {"pelvis": "Hips", "left_knee": "LKnee", ...},
    "rest": "construct"|"tpose", "unit": "cm"|"m"|"mm"|"in"|<metres per unit>,
    "twist": {"left_knee": {"local": [0,1,0], "world": [1,0,0]}, ...},
    "world": [[1,0,0],[0,1,0],[0,0,1]]}. Only "joints" (with "pelvis") is required.
    """
    path = os.fspath(path)
    d = fileio.read_json(path, "a joint-map JSON file")
    if not isinstance(d, dict) or not isinstance(d.get("joints"), dict):
        raise errors.InputError(f"{path}: joint map needs a 'joints' object (SMPL name -> BVH name)")
    bad = [k for k in d["joints"] if k not in SMPL]
    if bad:
        raise errors.InputError(f"{path}: unknown SMPL joint names {bad}; valid: {', '.join(SMPL)}")
    if "pelvis" not in d["joints"]:
        raise errors.InputError(f"{path}: the joint map must map 'pelvis'")
    unit = d.get("unit")
    units = {"cm": 0.01, "m": 1.0, "mm": 0.001, "in": 0.0254}
    if isinstance(unit, str):
        if unit not in units:
            raise errors.InputError(f"{path}: unit must be one of {list(units)} or a number")
        unit = units[unit]
    twist = {}
    for k, v in d.get("twist", {}).items():
        try:
            rule = (_vec3(v["local"]), _vec3(v["world"]))
            if v.get("bone") is not None:
                rule = rule + (_vec3(v["bone"]),)
            twist[k] = rule
        except (KeyError, TypeError, ValueError, AttributeError):
            raise errors.InputError(f"{path}: twist for {k!r} needs 'local' and 'world' 3-vectors "
                                    "(and optionally 'bone')") from None
        if k not in SMPL:
            raise errors.InputError(f"{path}: twist for unknown SMPL joint {k!r}")
    rest = d.get("rest", "construct")
    if rest not in ("construct", "tpose"):
        raise errors.InputError(f"{path}: rest must be 'construct' or 'tpose'")
    world = d.get("world", JointMap.world)
    return JointMap(name=d.get("name", os.path.basename(path)), joints=dict(d["joints"]),
                    rest=rest, twist=twist, unit=unit, world=tuple(map(tuple, world)))


def _vec3(v) -> tuple:
    out = tuple(float(x) for x in v)
    if len(out) != 3 or not all(np.isfinite(out)):
        raise ValueError("not a 3-vector")
    return out


def joint_map_json(jm: JointMap) -> dict:
    """A `JointMap` as the JSON object `load_joint_map` reads (for `imupose inspect --write-map`)."""
    d = {"name": jm.name, "joints": dict(jm.joints), "rest": jm.rest}
    if jm.unit is not None:
        d["unit"] = float(jm.unit)
    if jm.twist:
        d["twist"] = {}
        for k, rule in jm.twist.items():
            r = {"local": [float(x) for x in rule[0]], "world": [float(x) for x in rule[1]]}
            if len(rule) > 2:
                r["bone"] = [float(x) for x in rule[2]]
            d["twist"][k] = r
    d["world"] = [[float(x) for x in row] for row in jm.world]
    return d


def resolve(skeleton_arg, names) -> JointMap:
    """Joint map for a `--skeleton` value: a JointMap, 'auto', a built-in name or a JSON path."""
    if isinstance(skeleton_arg, JointMap):
        return skeleton_arg
    if skeleton_arg in (None, "auto"):
        return detect(names)
    if skeleton_arg in BUILTIN:
        return BUILTIN[skeleton_arg]
    if isinstance(skeleton_arg, (str, os.PathLike)) and os.path.isfile(skeleton_arg):
        return load_joint_map(skeleton_arg)
    raise errors.InputError(
        f"--skeleton {skeleton_arg!r}: expected auto, {', '.join(BUILTIN)} or a joint map JSON file"
    )


# --- geometry ---------------------------------------------------------------------------------


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else None


def _swing(a, b) -> np.ndarray:
    """Minimal rotation taking unit vector a onto unit vector b."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-9:  # opposite: 180 deg about any axis perpendicular to a
        axis = _unit(np.cross(a, [1.0, 0.0, 0.0]))
        if axis is None:
            axis = _unit(np.cross(a, [0.0, 1.0, 0.0]))
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _frame(primary, secondary) -> np.ndarray | None:
    """Orthonormal basis (columns) with x along primary and y in the primary-secondary plane."""
    x = _unit(np.asarray(primary, float))
    if x is None:
        return None
    y = _unit(np.asarray(secondary, float) - np.dot(secondary, x) * x)
    if y is None:
        return None
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _fk(local: np.ndarray, trans: np.ndarray, parents) -> tuple[np.ndarray, np.ndarray]:
    """(T, J, 3, 3), (T, J, 3) -> global rotations and positions (numpy, float64)."""
    G = np.empty_like(local)
    P = np.empty(trans.shape, local.dtype)
    for j, p in enumerate(parents):
        if p < 0:
            G[:, j] = local[:, j]
            P[:, j] = trans[:, j]
        else:
            G[:, j] = G[:, p] @ local[:, j]
            P[:, j] = P[:, p] + np.einsum("tij,tj->ti", G[:, p], trans[:, j])
    return G, P


def _guess_unit(pos0: np.ndarray) -> float:
    """Metres per file unit from the rest skeleton's size (humans are 1-2 m)."""
    ext = float(np.max(np.linalg.norm(pos0 - pos0[:1], axis=-1))) if len(pos0) > 1 else 1.0
    if ext > 300:
        return 0.001
    if ext > 20:
        return 0.01
    if ext > 4:
        return 0.0254 / 0.45  # CMU-style units
    return 1.0


def tpose_reference(sk: bvh_io.BVHSkeleton, jm: JointMap) -> dict[str, np.ndarray]:
    """T-pose reference orientations A_j (in the SMPL world) of the mapped joints, by SMPL name."""
    W = np.asarray(jm.world, float)
    J = len(sk.names)
    ident = np.broadcast_to(np.eye(3), (1, J, 3, 3))
    G0, P0 = _fk(ident.copy(), sk.offsets[None].copy(), sk.parents)
    G0 = W @ G0[0]
    P0 = P0[0] @ W.T
    idx = {n: sk.index(b) for n, b in jm.joints.items()}
    if jm.rest == "tpose":
        return {n: G0[j] for n, j in idx.items()}
    out = {}
    for k, j in idx.items():
        # Bone direction in the world at the zero pose, and its canonical T-pose direction.
        target = np.asarray(CANONICAL_DIRECTIONS[k], float)
        bone = None
        c = _CHAIN_CHILD.get(k)
        while c is not None and bone is None:  # next mapped joint down the chain at a distance
            if c in idx:
                bone = _unit(P0[idx[c]] - P0[j])
            c = _CHAIN_CHILD.get(c)
        if bone is None:
            kids = [i for i, p in enumerate(sk.parents) if p == j]
            for i in kids:
                bone = _unit(P0[i] - P0[j])
                if bone is not None:
                    break
            if bone is None and sk.has_end_site[j]:
                bone = _unit(G0[j] @ sk.end_sites[j])
        if bone is None and sk.parents[j] >= 0:
            bone = _unit(P0[j] - P0[sk.parents[j]])
            par = SMPL[smpl.PARENTS[SMPL.index(k)]] if k != "pelvis" else "pelvis"
            target = np.asarray(CANONICAL_DIRECTIONS[par], float)
        if bone is None:
            raise errors.InputError(f"joint map {jm.name}: cannot find a bone direction for "
                                    f"{sk.names[j]!r} (zero-length bones)")
        Q = None
        if k in jm.twist:
            loc, wdir = (np.asarray(v, float) for v in jm.twist[k][:2])
            if len(jm.twist[k]) > 2:  # an explicit bone axis (local), e.g. read off the motion by detection
                b = _unit(G0[j] @ np.asarray(jm.twist[k][2], float))
                if b is not None:
                    bone = b
                    target = np.asarray(CANONICAL_DIRECTIONS[k], float)
            Fb = _frame(bone, G0[j] @ loc)
            Ft = _frame(target, wdir)
            if Fb is not None and Ft is not None:
                Q = Ft @ Fb.T
        if Q is None and k in _LATERAL:
            for left, right in _LATERAL[k]:
                if left in idx and right in idx:
                    Fb = _frame(bone, P0[idx[left]] - P0[idx[right]])
                    Ft = _frame(target, (1.0, 0.0, 0.0))
                    if Fb is not None and Ft is not None:
                        Q = Ft @ Fb.T
                        break
        if Q is None:
            Q = _swing(bone, _unit(target))
        out[k] = Q @ G0[j]
    return out


_REF_CACHE: dict = {}


def _cached_reference(sk: bvh_io.BVHSkeleton, jm: JointMap) -> dict[str, np.ndarray]:
    # A data set shares a handful of skeletons; the reference is ~10 ms of small-vector NumPy.
    key = (repr(jm), sk.names, sk.parents, sk.offsets.tobytes(), sk.end_sites.tobytes(),
           sk.has_end_site.tobytes())
    ref = _REF_CACHE.get(key)
    if ref is None:
        if len(_REF_CACHE) > 256:
            _REF_CACHE.clear()
        ref = _REF_CACHE[key] = tpose_reference(sk, jm)
    return ref


def retarget(data: bvh_io.BVHData, joint_map: JointMap | str = "auto"):
    """BVH motion -> SMPL-24 local rotations and root translation.

    Returns:
      rot (T, 24, 3, 3) float32 local rotations (joint 0 global), trans (T, 3) float32 metres.

    Raises:
      InputError: unknown skeleton, mapped joints missing from the file.
    """
    sk = data.skeleton
    jm = resolve(joint_map, sk.names)
    missing = [b for b in jm.joints.values() if b not in sk.names]
    if (missing and jm.name in BUILTIN and BUILTIN[jm.name] is jm
            and all(n in sk.names for n in _SIGNATURES[jm.name])):
        # Built-in maps tolerate absent joints (e.g. an Xsens upper-body export without legs):
        # they become unmapped, i.e. identity. User maps are explicit, so a typo is an error.
        jm = dataclasses.replace(jm, joints={k: b for k, b in jm.joints.items() if b in sk.names})
        missing = []
    if missing:
        raise errors.InputError(
            f"{data.name}: joints {missing} of joint map {jm.name!r} not in the file; "
            f"joints found: {', '.join(sk.names)}"
        )
    A = _cached_reference(sk, jm)
    W = np.asarray(jm.world, float)
    local = data.local_rotations()
    tr = data.translations()
    G, P = _fk(local, tr, sk.parents)
    T = data.num_frames
    D = np.empty((T, 24, 3, 3))
    for k, name in enumerate(SMPL):
        if name in jm.joints:
            D[:, k] = W @ G[:, sk.index(jm.joints[name])] @ A[name].T
        elif k == 0:
            raise errors.InputError(f"joint map {jm.name}: pelvis is not mapped")
        else:
            D[:, k] = D[:, smpl.PARENTS[k]]
    L = np.empty_like(D)
    L[:, 0] = D[:, 0]
    par = np.asarray(smpl.PARENTS[1:])
    L[:, 1:] = np.swapaxes(D[:, par], -1, -2) @ D[:, 1:]
    unit = jm.unit
    if unit is None:
        ident = np.broadcast_to(np.eye(3), (1, len(sk.names), 3, 3)).copy()
        _, P0 = _fk(ident, sk.offsets[None].copy(), sk.parents)
        unit = _guess_unit(P0[0])
    pelvis = P[:, sk.index(jm.joints["pelvis"])] @ W.T * unit
    trans = pelvis - np.asarray(smpl.OFFSETS[0], np.float64)
    return L.astype(np.float32), trans.astype(np.float32)
