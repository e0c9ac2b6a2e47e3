"""BVH skeletons of the common naming families, generated from a known SMPL-24 motion (for the detection tests).

A family is a list of (joint, parent, SMPL joint it follows or None, T-pose offset in metres, SMPL world). A joint
with None (fingers, twist bones, end nubs, eyes, "HipJoint"-like intermediates) moves rigidly with its parent, so
the family's BVH carries exactly the SMPL motion of the joints it maps. `family_bvh` writes it in a chosen unit,
with a namespace prefix, with every joint's local axes turned by a random rotation (the zero pose then is no
T-pose and the channels follow another axis convention) and in a Z-up world.
"""

import numpy as np

from imupose.core import smpl
from imupose.geometry import rotations_np
from imupose.io.motion import Motion
from imupose.simulation import synth


def _leg(side, names, toe=True, extra_top=None, twist=None):
    """names: (hip, knee, ankle, toe[, toe end]); side 'l'/'r'."""
    s = 1.0 if side == "l" else -1.0
    full = "left" if side == "l" else "right"
    out = []
    top = "PELVIS"
    if extra_top:
        out.append((extra_top, top, None, (s * 0.05, -0.02, 0.0)))
        top = extra_top
        hip_off = (s * 0.04, -0.06, 0.0)
    else:
        hip_off = (s * 0.09, -0.08, 0.0)
    out.append((names[0], top, f"{full}_hip", hip_off))
    if twist:
        out.append((twist, names[0], None, (0.0, -0.2, 0.0)))
    out.append((names[1], names[0], f"{full}_knee", (0.0, -0.42, 0.0)))
    out.append((names[2], names[1], f"{full}_ankle", (0.0, -0.41, 0.0)))
    if toe:
        out.append((names[3], names[2], f"{full}_foot", (0.0, -0.06, 0.13)))
        if len(names) > 4:
            out.append((names[4], names[3], None, (0.0, 0.0, 0.05)))
    return out


def _arm(side, names, chest, fingers=(), twist=None):
    """names: (collar, shoulder, elbow, wrist)."""
    s = 1.0 if side == "l" else -1.0
    full = "left" if side == "l" else "right"
    out = [(names[0], chest, f"{full}_collar", (s * 0.03, 0.12, 0.0)),
           (names[1], names[0], f"{full}_shoulder", (s * 0.14, 0.0, 0.0)),
           (names[2], names[1], f"{full}_elbow", (s * 0.27, 0.0, 0.0)),
           (names[3], names[2], f"{full}_wrist", (s * 0.25, 0.0, 0.0))]
    if twist:
        out.append((twist, names[2], None, (s * 0.12, 0.0, 0.0)))
    for i, f in enumerate(fingers):  # each finger: 2 joints
        out.append((f"{f}1", names[3], None, (s * 0.08, 0.0, 0.03 * (i - 1))))
        out.append((f"{f}2", f"{f}1", None, (s * 0.03, 0.0, 0.0)))
    return out


def _spine(pelvis, spine, neck_head, lengths=None):
    """spine: [(name, smpl joint or None)], the last one the chest; neck_head: [(name, smpl or None)]."""
    out = [(pelvis, None, "pelvis", (0.0, 0.0, 0.0))]
    parent = pelvis
    n = len(spine)
    for i, (name, k) in enumerate(spine):
        out.append((name, parent, k, (0.0, 0.1 if i == 0 else 0.36 / n, 0.0)))
        parent = name
    chest = parent
    for i, (name, k) in enumerate(neck_head):
        out.append((name, parent, k, (0.0, 0.12 if i == 0 else 0.08, 0.0)))
        parent = name
    return out, chest


def _family(pelvis, spine, neck_head, legs, arms, extra=()):
    trunk, chest = _spine(pelvis, spine, neck_head)
    out = trunk
    for side in ("l", "r"):
        out += [tuple(x if x != "PELVIS" else pelvis for x in j) for j in legs(side)]
    for side in ("l", "r"):
        out += arms(side, chest)
    return out + list(extra)


def _lr(side, left, right):
    return left if side == "l" else right


FAMILIES = {
    "mixamo": _family(
        "Hips", [("Spine", "spine1"), ("Spine1", "spine2"), ("Spine2", "spine3")],
        [("Neck", "neck"), ("Head", "head"), ("HeadTop_End", None)],
        lambda s: _leg(s, [f"{_lr(s, 'Left', 'Right')}{n}" for n in ("UpLeg", "Leg", "Foot", "ToeBase", "Toe_End")]),
        lambda s, c: _arm(s, [f"{_lr(s, 'Left', 'Right')}{n}" for n in ("Shoulder", "Arm", "ForeArm", "Hand")], c,
                          fingers=[f"{_lr(s, 'Left', 'Right')}Hand{f}" for f in ("Index", "Middle", "Thumb")])),
    "daz": _family(
        "hip", [("abdomen", "spine1"), ("chest", "spine3")], [("neck", "neck"), ("head", "head")],
        lambda s: _leg(s, [f"{s}{n}" for n in ("Thigh", "Shin", "Foot")], toe=False, extra_top=f"{s}Buttock"),
        lambda s, c: _arm(s, [f"{s}{n}" for n in ("Collar", "Shldr", "ForeArm", "Hand")], c,
                          fingers=[f"{s}{f}" for f in ("Thumb", "Index", "Mid")]),
        extra=[("leftEye", "head", None, (0.03, 0.04, 0.08)), ("rightEye", "head", None, (-0.03, 0.04, 0.08))]),
    "unreal": _family(
        "pelvis", [("spine_01", "spine1"), ("spine_02", "spine2"), ("spine_03", "spine3")],
        [("neck_01", "neck"), ("head", "head")],
        lambda s: _leg(s, [f"{n}_{s}" for n in ("thigh", "calf", "foot", "ball")], twist=f"thigh_twist_01_{s}"),
        lambda s, c: _arm(s, [f"{n}_{s}" for n in ("clavicle", "upperarm", "lowerarm", "hand")], c,
                          fingers=[f"{f}_{s}_" for f in ("index", "middle", "thumb")], twist=f"lowerarm_twist_01_{s}")),
    "rokoko": _family(
        "Hips", [("Spine1", "spine1"), ("Spine2", "spine2"), ("Spine3", None), ("Spine4", "spine3")],
        [("Neck", "neck"), ("Head", "head")],
        lambda s: _leg(s, [f"{_lr(s, 'Left', 'Right')}{n}" for n in ("Thigh", "Shin", "Foot", "Toe")]),
        lambda s, c: _arm(s, [f"{_lr(s, 'Left', 'Right')}{n}" for n in ("Shoulder", "Arm", "ForeArm", "Hand")], c,
                          fingers=[f"{_lr(s, 'Left', 'Right')}Finger{i}" for i in (1, 2, 3)])),
    "neuron": _family(
        "Hips", [("Spine", "spine1"), ("Spine1", "spine2"), ("Spine2", None), ("Spine3", "spine3")],
        [("Neck", "neck"), ("Head", "head")],
        lambda s: _leg(s, [f"{_lr(s, 'Left', 'Right')}{n}" for n in ("UpLeg", "Leg", "Foot")], toe=False),
        lambda s, c: _arm(s, [f"{_lr(s, 'Left', 'Right')}{n}" for n in ("Shoulder", "Arm", "ForeArm", "Hand")], c,
                          fingers=[f"{_lr(s, 'Left', 'Right')}InHand{f}" for f in ("Index", "Middle", "Ring")])),
}


def mapped(family: str) -> set[str]:
    return {k for _, _, k, _ in FAMILIES[family] if k is not None}


def known_motion(seconds=4.0, fps=30.0, seed=0) -> Motion:
    """A plausible SMPL motion with bent knees (a walk) and bent elbows (waving)."""
    walk = synth.generate(seed, "walk", seconds, fps)
    rot = np.array(walk.rot)
    for side, wave_seed in (("left", 3), ("right", 1)):  # these seeds wave that side's hand
        wave = synth.generate(wave_seed, "wave", seconds, fps)
        arm = [smpl.JOINT_INDEX[f"{side}_{k}"] for k in ("collar", "shoulder", "elbow", "wrist")]
        rot[:, arm] = wave.rot[:, arm]
    return Motion(rot=rot, fps=fps, name="known", trans=walk.trans, source_fps=fps)


def family_motion(m: Motion, family: str) -> np.ndarray:
    """The motion's rotations with the SMPL joints the family does not map set to identity (what it can carry)."""
    rot = np.array(m.rot, np.float64)
    keep = mapped(family)
    for k, n in enumerate(smpl.JOINT_NAMES):
        if k and n not in keep:
            rot[:, k] = np.eye(3)
    return rot


def _end_site(k: str, incoming) -> np.ndarray:
    """T-pose End Site offset of a leaf that follows SMPL joint k: feet forward, else along the incoming bone."""
    if k.endswith(("ankle", "foot")):
        return np.array([0.0, -0.03, 0.1])
    v = np.asarray(incoming, float)
    return 0.3 * v if np.linalg.norm(v) > 0 else np.array([0.0, 0.05, 0.0])


def _random_rotations(n, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return rotations_np.quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def family_bvh(family: str, m: Motion, *, unit=0.01, prefix="", bind_seed=None, z_up=False,
               joints=None) -> str:
    """BVH text of `m` on the family's skeleton (see the module doc); `unit` = metres per file unit."""
    joints = joints if joints is not None else FAMILIES[family]
    rot = family_motion(m, family)
    T = rot.shape[0]
    D = np.empty_like(rot)
    for k, p in enumerate(smpl.PARENTS):
        D[:, k] = rot[:, k] if p < 0 else D[:, p] @ rot[:, k]
    names = [j[0] for j in joints]
    parent = {j[0]: j[1] for j in joints}
    follows = {}
    for name, par, k, _ in joints:
        follows[name] = smpl.JOINT_INDEX[k] if k is not None else follows[par]
    Q = _random_rotations(len(joints), bind_seed) if bind_seed is not None else np.broadcast_to(
        np.eye(3), (len(joints), 3, 3))
    Qi = {n: Q[i] for i, n in enumerate(names)}
    W = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]) if z_up else np.eye(3)  # SMPL world -> file world
    Wf = W.T
    G = {n: Wf @ D[:, follows[n]] @ Qi[n] for n in names}  # file-world global orientation of each joint
    pelvis_pos = (np.asarray(m.trans, np.float64) + smpl.OFFSETS[0]) @ Wf.T / unit
    kids = {}
    for n in names:
        kids.setdefault(parent[n], []).append(n)
    off = {n: (Qi[parent[n]].T @ np.asarray(o, float) / unit if parent[n] else np.zeros(3))
           for n, _, _, o in joints}
    lines = ["HIERARCHY"]
    order = []

    def emit(n, depth):
        order.append(n)
        ind = "  " * depth
        lines.append(f"{ind}{'ROOT' if parent[n] is None else 'JOINT'} {prefix}{n}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {off[n][0]:.9f} {off[n][1]:.9f} {off[n][2]:.9f}")
        chans = "Zrotation Xrotation Yrotation"
        head = "6 Xposition Yposition Zposition " if parent[n] is None else "3 "
        lines.append(f"{ind}  CHANNELS {head}{chans}")
        for c in kids.get(n, []):
            emit(c, depth + 1)
        if not kids.get(n):
            e = Qi[n].T @ _end_site(smpl.JOINT_NAMES[follows[n]], next(o for j, _, _, o in joints if j == n)) / unit
            lines.extend([f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET {e[0]:.9f} {e[1]:.9f} {e[2]:.9f}",
                          f"{ind}  }}"])
        lines.append(f"{ind}}}")

    emit(names[0], 0)
    cols = [pelvis_pos]
    for n in order:
        L = G[n] if parent[n] is None else np.swapaxes(G[parent[n]], -1, -2) @ G[n]
        cols.append(np.rad2deg(rotations_np.matrix_to_euler(L, "ZXY")))
    values = np.concatenate(cols, axis=1)
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / m.fps:.8f}"]
    lines += [" ".join(f"{v:.9f}" for v in row) for row in values]
    return "\n".join(lines) + "\n"
