"""`--skeleton auto` for any humanoid: the SMPL joints found from the hierarchy and the motion, not from names.

Rules (docs/retargeting.md, "Detection by structure"):

1. A skeleton whose joint names match a built-in signature (`retarget.detect`) keeps that built-in map, so banks of
   Bandai, Xsens, CMU (cgspeed) and SMPL files stay bit-identical. Names are compared without a namespace prefix
   ("mixamorig:Hips" is "Hips").
2. Otherwise the tree is read as a graph whose edges are the bones (rest OFFSET lengths, End Sites included). A
   *limb branch* of a joint is a subtree (or the rest of the tree, through the parent) reaching at least
   `LIMB_FRACTION` of the skeleton's diameter. The legs' joint is the joint with three limb branches nearest the
   root, the arms' joint the other one (both legs and both arms meet at one joint in every common rig); the SMPL
   pelvis is their common ancestor. Fingers, toes, eyes, twist bones hanging off a limb, End Sites and props are
   too short to be limbs and are skipped.
3. Down a limb the chain follows the child that reaches farthest. Joints at the same place as the next one and
   joints named "twist"/"roll" in the chain are dropped (their rotation folds into the next mapped joint). The
   leg's thigh and shin are the two consecutive bones of the largest total length (hip, knee, ankle; the next
   joint is the foot/toe), so "HipJoint" intermediates are skipped. An arm chain starts with the collar when its
   first bone is shorter than the second; then shoulder, elbow, wrist. The spine joints are the path from the
   pelvis to the arms' joint (spine1 first, spine3 = the arms' joint, spine2 the second when there are three or
   more); the neck and head come from the remaining branch of the arms' joint (a joint named "head" is the head).
   When arms and head hang off the same joint with no neck joint of their own (CMU subject 69), that joint is the
   neck and the one below it spine3.
4. Up, forward and left come from the motion: up is the median pelvis-to-head direction (snapped to the nearest
   axis, which gives the `world` rotation to Y up), forward the median ankle-to-toe direction, left = up x forward
   (SMPL's convention). The leg and arm whose hip and shoulder lie on the left side in most frames are the left
   ones; names (Left/L/l/_l ...) decide only where the motion cannot.
5. The rest pose: when the zero-rotation pose already is a T-pose facing +Z (every bone within `TPOSE_TOL_DEG` of
   its canonical direction), the map says `rest: "tpose"`. Otherwise each mapped joint gets a `twist` rule read off
   the motion: its bone (median direction to the next mapped joint, in its own frame) goes to the canonical
   direction and a second local axis to a world direction: the knee's hinge axis (the mean rotation vector of the
   knee, sign = flexion) to +X for hip and knee, carried into the ankle and foot frames; the elbow's hinge axis to
   -Y (left) / +Y (right) for shoulder, elbow and wrist; the body's left (hip line for the pelvis and spine1, the
   shoulder line above) to +X for the trunk, neck and head; world up to +Y for the collars.

Where the structure is ambiguous, `detect_map` fails with one line naming what it found and what is missing.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

from imupose.core import errors, smpl
from imupose.geometry import rotations_np
from imupose.io import bvh as bvh_io
from imupose.io import retarget

LIMB_FRACTION = 0.2  # a limb branch reaches this fraction of the skeleton's diameter (head and hands reach < 0.15)
TPOSE_TOL_DEG = 2.0  # zero pose within this of the canonical T-pose directions: rest "tpose"
HINGE_MIN_DEG = 15.0  # frames with a knee/elbow bent at least this much define the hinge axis
HINGE_MIN_FRAMES = 5
ROUTE = ("pass --skeleton FILE with a joint map JSON (`imupose inspect FILE --write-map map.json` writes one to "
         "edit; see docs/retargeting.md)")
_TWIST_NAME = re.compile(r"twist|roll", re.IGNORECASE)
_HEAD_NAME = re.compile(r"head", re.IGNORECASE)
_NOT_HEAD = re.compile(r"end|top|nub|site|tip|eye|jaw", re.IGNORECASE)


@dataclasses.dataclass(frozen=True)
class Detection:
    """What `detect` found: the joint map and how it was reached (printed by `imupose inspect`)."""

    joint_map: retarget.JointMap
    method: str  # "built-in" or "structure"
    up_axis: str  # the file's up axis, e.g. "+Y"
    unit_name: str  # "cm", "m", ...
    notes: tuple[str, ...] = ()


def strip_namespace(name: str) -> str:
    """'mixamorig:LeftArm' -> 'LeftArm' (FBX namespaces survive into many BVH exports)."""
    return name.rsplit(":", 1)[-1].rsplit("|", 1)[-1]


def builtin_for(names) -> retarget.JointMap | None:
    """The built-in map whose signature the names carry (a namespace prefix allowed), or None."""
    names = tuple(names)
    try:
        return retarget.detect(names)
    except errors.InputError:
        pass
    bare = {strip_namespace(n): n for n in names}
    if len(bare) != len(names):
        return None
    try:
        jm = retarget.detect(tuple(bare))
    except errors.InputError:
        return None
    return dataclasses.replace(jm, name=f"{jm.name}-prefixed",
                               joints={k: bare[v] for k, v in jm.joints.items() if v in bare})


def side_from_name(name: str) -> str | None:
    """'left' / 'right' from naming conventions (LeftArm, lShldr, L_Hip, thigh_l, Arm.L, mixamorig:LeftArm)."""
    n = strip_namespace(name)
    if re.match(r"(left|lft)", n, re.IGNORECASE) or re.search(r"(left)$", n, re.IGNORECASE):
        return "left"
    if re.match(r"(right|rgt)", n, re.IGNORECASE) or re.search(r"(right)$", n, re.IGNORECASE):
        return "right"
    if re.match(r"l(?=[A-Z_.\- ])|L(?=[a-z]*[_.\- ]|[A-Z])", n) or re.search(r"[_.\- ][lL]$", n):
        return "left"
    if re.match(r"r(?=[A-Z_.\- ])|R(?=[a-z]*[_.\- ]|[A-Z])", n) or re.search(r"[_.\- ][rR]$", n):
        return "right"
    # ASF: lfemur, lhumerus, rradius
    if re.match(r"l[a-z]", n) and not re.match(r"(lower|low|leg|lip|lid)", n, re.IGNORECASE):
        return "left"
    if re.match(r"r[a-z]", n) and not re.match(r"(root|ring|rib)", n, re.IGNORECASE):
        return "right"
    return None


# --- the tree ------------------------------------------------------------------------------------------------------


class _Tree:
    def __init__(self, sk: bvh_io.BVHSkeleton):
        self.sk = sk
        J = len(sk.names)
        self.kids = [[] for _ in range(J)]
        for j, p in enumerate(sk.parents):
            if p >= 0:
                self.kids[p].append(j)
        self.blen = np.linalg.norm(sk.offsets, axis=1)  # incoming bone length
        self.reach = np.zeros(J)  # longest path down from j
        for j in reversed(range(J)):
            r = float(np.linalg.norm(sk.end_sites[j])) if sk.has_end_site[j] else 0.0
            for c in self.kids[j]:
                r = max(r, self.blen[c] + self.reach[c])
            self.reach[j] = r
        self.up = np.zeros(J)  # longest path from j through its parent
        for j in range(J):
            p = sk.parents[j]
            if p < 0:
                continue
            best = self.up[p]
            for s in self.kids[p]:
                if s != j:
                    best = max(best, self.blen[s] + self.reach[s])
            if sk.has_end_site[p]:
                best = max(best, float(np.linalg.norm(sk.end_sites[p])))
            self.up[j] = self.blen[j] + best
        self.diameter = float(np.max(self.reach + self.up)) if J else 0.0
        self.depth = [0] * J
        for j in range(J):
            p = sk.parents[j]
            self.depth[j] = 0 if p < 0 else self.depth[p] + 1

    def branches(self, j: int) -> list[tuple[float, int]]:
        """Limb branches of j: (length, child) per child subtree, (length, -1) for the way through the parent."""
        tau = LIMB_FRACTION * self.diameter
        out = [(self.blen[c] + self.reach[c], c) for c in self.kids[j] if self.blen[c] + self.reach[c] >= tau]
        if self.sk.parents[j] >= 0 and self.up[j] >= tau:
            out.append((self.up[j], -1))
        return out

    def ancestors(self, j: int) -> list[int]:
        out = []
        while j >= 0:
            out.append(j)
            j = self.sk.parents[j]
        return out

    def contains(self, root: int, j: int) -> bool:
        return root in self.ancestors(j)

    def chain(self, start: int) -> list[int]:
        """start, then down the child reaching farthest, to a leaf."""
        out = [start]
        while self.kids[out[-1]]:
            out.append(max(self.kids[out[-1]], key=lambda c: self.blen[c] + self.reach[c]))
        return out

    def clean(self, chain: list[int]) -> list[int]:
        """Drops twist/roll joints and joints at the same place as the next one (their rotation folds down)."""
        names = self.sk.names
        keep = [j for k, j in enumerate(chain) if k == 0 or not _TWIST_NAME.search(names[j])]
        out = []
        for k, j in enumerate(keep):
            if k + 1 < len(keep) and self._dist(j, keep[k + 1]) < 1e-6 * max(self.diameter, 1e-9):
                continue
            out.append(j)
        return out

    def _dist(self, a: int, b: int) -> float:
        """Rest distance from a to its descendant b (sum of the offsets in between, at the zero pose)."""
        P = _rest_positions(self.sk)
        return float(np.linalg.norm(P[b] - P[a]))

    def bone(self, chain: list[int], k: int) -> float:
        """Length of chain[k] -> chain[k + 1] (or chain[k]'s End Site for the last)."""
        if k + 1 < len(chain):
            return self._dist(chain[k], chain[k + 1])
        j = chain[k]
        return float(np.linalg.norm(self.sk.end_sites[j])) if self.sk.has_end_site[j] else 0.0


_REST_CACHE: dict = {}


def _rest_positions(sk: bvh_io.BVHSkeleton) -> np.ndarray:
    key = id(sk)
    hit = _REST_CACHE.get(key)
    if hit is not None and hit[0] is sk:
        return hit[1]
    J = len(sk.names)
    ident = np.broadcast_to(np.eye(3), (1, J, 3, 3)).copy()
    _, P0 = retarget._fk(ident, sk.offsets[None].copy(), sk.parents)
    if len(_REST_CACHE) > 64:
        _REST_CACHE.clear()
    _REST_CACHE[key] = (sk, P0[0])
    return P0[0]


def _fail(found: str, missing: str) -> errors.InputError:
    return errors.InputError(f"cannot detect the skeleton by structure: found {found}; {missing}; {ROUTE}")


def _label(tree: _Tree, js) -> str:
    return ", ".join(repr(tree.sk.names[j]) for j in js)


def find_joints(sk: bvh_io.BVHSkeleton) -> tuple[dict, dict]:
    """Structural joint assignment: ({SMPL name: BVH joint index} with sides still as 'a'/'b', limb roots).

    Returns (trunk, limbs): trunk maps pelvis/spine1-3/neck/head to joint indices; limbs = {"legs": [chainA,
    chainB], "arms": [chainA, chainB]}, each chain a dict {"hip"/"knee"/... : index} in no particular side.
    """
    tree = _Tree(sk)
    triples = [j for j in range(len(sk.names)) if len(tree.branches(j)) >= 3]
    if not triples:
        raise _fail(f"{len(sk.names)} joints but no joint where three limbs meet",
                    "a humanoid needs a pelvis (two legs and the spine) and an upper spine (two arms)")
    # Collapse runs of adjacent triple points (a zero-length joint under the real branch point).
    triples.sort(key=lambda j: tree.depth[j])
    legs_at = triples[0]
    others = [j for j in triples[1:] if tree.contains(legs_at, j) or tree.contains(j, legs_at)]
    others = [j for j in others if not _only_through(tree, legs_at, j)]
    if not others:
        raise _fail(f"one branch point {_label(tree, [legs_at])}",
                    "missing a second one (legs and arms must meet at two different joints)")
    arms_at = min(others, key=lambda j: tree.depth[j])
    # The two limbs at legs_at away from arms_at; the two at arms_at away from legs_at.
    leg_roots = _limb_children(tree, legs_at, away_from=arms_at)
    arm_roots = _limb_children(tree, arms_at, away_from=legs_at)
    if len(leg_roots) < 2 or len(arm_roots) < 2:
        raise _fail(f"branch points {_label(tree, [legs_at, arms_at])}",
                    "missing two leg or two arm chains off them")
    # SMPL pelvis: the common ancestor of the legs' joint and the arms' joint.
    anc_arms = set(tree.ancestors(arms_at))
    pelvis = next(j for j in tree.ancestors(legs_at) if j in anc_arms)
    spine_path = [j for j in reversed(tree.ancestors(arms_at)) if tree.depth[j] > tree.depth[pelvis]]
    spine_path = tree.clean(spine_path) if spine_path else []
    if not spine_path:
        raise _fail(f"pelvis {_label(tree, [pelvis])}", "missing spine joints between the legs and the arms")
    # Head chain: the farthest-reaching child of arms_at that is no arm.
    rest = [c for c in tree.kids[arms_at] if c not in arm_roots]
    head_chain = tree.clean(tree.chain(max(rest, key=lambda c: tree.blen[c] + tree.reach[c]))) if rest else []
    trunk = {"pelvis": pelvis}
    if head_chain:
        named = [j for j in head_chain if _HEAD_NAME.search(sk.names[j]) and not _NOT_HEAD.search(sk.names[j])]
        branching = [j for j in head_chain if len(tree.kids[j]) >= 2]
        head = named[0] if named else branching[0] if branching else head_chain[1] if len(head_chain) > 1 else None
        if head is None:
            head = head_chain[0]
        if head != head_chain[0]:
            trunk["neck"] = head_chain[0]
        trunk["head"] = head
    if "neck" not in trunk and len(spine_path) >= 3:
        # Arms and head off one joint with no neck joint of its own (CMU subject 69: Neck carries both).
        trunk["neck"] = spine_path[-1]
        spine_path = spine_path[:-1]
    trunk["spine3"] = spine_path[-1]
    if len(spine_path) >= 2:
        trunk["spine1"] = spine_path[0]
    if len(spine_path) >= 3:
        trunk["spine2"] = spine_path[1]
    legs = [_leg(tree, r) for r in leg_roots[:2]]
    arms = [_arm(tree, r) for r in arm_roots[:2]]
    for part, chains in (("leg", legs), ("arm", arms)):
        for c in chains:
            if c is None:
                raise _fail(f"pelvis {_label(tree, [pelvis])}, arms at {_label(tree, [arms_at])}",
                            f"a {part} chain has fewer than three joints")
    return trunk, {"legs": legs, "arms": arms}


def _only_through(tree: _Tree, a: int, b: int) -> bool:
    """True when b is a zero-length neighbour of a (the same branch point, split over two joints)."""
    lo, hi = (a, b) if tree.contains(a, b) else (b, a)
    return tree.contains(lo, hi) and tree._dist(lo, hi) < 1e-6 * max(tree.diameter, 1e-9)


def _limb_children(tree: _Tree, j: int, away_from: int) -> list[int]:
    """Children of j starting a limb branch that does not lead to `away_from`, longest first."""
    out = [(length, c) for length, c in tree.branches(j) if c >= 0 and not tree.contains(c, away_from)]
    out.sort(reverse=True)
    return [c for _, c in out]


def _leg(tree: _Tree, root: int) -> dict | None:
    ch = tree.clean(tree.chain(root))
    if len(ch) < 3:
        return None
    bones = [tree.bone(ch, k) for k in range(len(ch))]
    i = max(range(len(ch) - 2), key=lambda k: bones[k] + bones[k + 1]) if len(ch) >= 3 else 0
    leg = {"hip": ch[i], "knee": ch[i + 1], "ankle": ch[i + 2]}
    if i + 3 < len(ch):
        leg["foot"] = ch[i + 3]
    return leg


def _arm(tree: _Tree, root: int) -> dict | None:
    ch = tree.clean(tree.chain(root))
    if len(ch) < 3:
        return None
    bones = [tree.bone(ch, k) for k in range(len(ch))]
    i = 1 if len(ch) >= 4 and bones[0] < bones[1] else 0
    arm = {"shoulder": ch[i], "elbow": ch[i + 1], "wrist": ch[i + 2]}
    if i == 1:
        arm["collar"] = ch[0]
    return arm


# --- the motion ----------------------------------------------------------------------------------------------------


def _unit(v, axis=-1):
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.maximum(n, 1e-12)


def _rotvec(R: np.ndarray) -> np.ndarray:
    q = rotations_np.matrix_to_quat(R)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    return np.where(s > 1e-12, v / np.maximum(s, 1e-12) * ang, 2.0 * v)


_AXIS_NAMES = {(0, 1.0): "+X", (0, -1.0): "-X", (1, 1.0): "+Y", (1, -1.0): "-Y", (2, 1.0): "+Z", (2, -1.0): "-Z"}


def world_for_up(up: np.ndarray) -> tuple[np.ndarray, str]:
    """The axis nearest to `up` and a fixed rotation taking it to +Y (identity for +Y)."""
    a = int(np.argmax(np.abs(up)))
    s = 1.0 if up[a] > 0 else -1.0
    W = {
        (1, 1.0): np.eye(3),
        (1, -1.0): np.diag([1.0, -1.0, -1.0]),
        (2, 1.0): np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),  # Z up (AMASS, Blender): Y forward -> +Z
        (2, -1.0): np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
        (0, 1.0): np.array([[0, 1.0, 0], [1.0, 0, 0], [0, 0, -1.0]]),
        (0, -1.0): np.array([[0, -1.0, 0], [-1.0, 0, 0], [0, 0, -1.0]]),
    }[(a, s)]
    return W, _AXIS_NAMES[(a, s)]


UNITS = {0.001: "mm", 0.01: "cm", 0.0254 / 0.45: "CMU units (1/0.45 in)", 1.0: "m"}


def detect(data: bvh_io.BVHData) -> Detection:
    """The joint map for `data` (built-in by names where one fits, else by structure and motion).

    Raises:
      InputError: no humanoid structure found; one line naming what was found and what is missing.
    """
    sk = data.skeleton
    jm = builtin_for(sk.names)
    local = data.local_rotations()
    G, P = retarget._fk(local, data.translations(), sk.parents)
    if jm is not None:
        W = np.asarray(jm.world, float)
        up = _median_up(P, sk.index(jm.joints["pelvis"]), sk.index(jm.joints.get("head", jm.joints["pelvis"])))
        unit = jm.unit if jm.unit is not None else retarget._guess_unit(_rest_positions(sk))
        return Detection(jm, "built-in", world_for_up(up)[1] if up is not None else "+Y",
                         UNITS.get(unit, f"{unit:g} m"))
    trunk, limbs = find_joints(sk)
    names = sk.names
    pel = trunk["pelvis"]
    top = trunk.get("head", trunk.get("neck", trunk["spine3"]))
    up = _median_up(P, pel, top)
    if up is None:
        raise _fail(f"pelvis {names[pel]!r}", "the pelvis and head do not move apart (no up direction)")
    W, up_name = world_for_up(up)
    Pw = P @ W.T
    Gw = W @ G
    notes = []
    # Left / right.
    upv = np.array([0.0, 1.0, 0.0])
    fwd = _forward(Pw, Gw, sk, limbs["legs"], upv)
    legs = _assign_sides(Pw, limbs["legs"], "hip", fwd, upv, names, notes, "legs")
    arms = _assign_sides(Pw, limbs["arms"], "shoulder", fwd, upv, names, notes, "arms")
    found = {k: names[j] for k, j in trunk.items()}
    for side, leg in legs.items():
        for part, j in leg.items():
            found[f"{side}_{part}"] = names[j]
    for side, arm in arms.items():
        for part, j in arm.items():
            found[f"{side}_{part}"] = names[j]
    joints = {k: found[k] for k in smpl.JOINT_NAMES if k in found}
    # Units from the body's size in the motion (the zero pose may be folded up).
    mid = Pw[len(Pw) // 2]
    ext = float(np.max(np.linalg.norm(mid[:, None] - mid[None], axis=-1)))
    unit = retarget._guess_unit(np.concatenate([mid[:1], mid[:1] + [[0.0, ext, 0.0]]]))
    wt = tuple(map(tuple, W))
    base = retarget.JointMap("detected", joints, rest="tpose", unit=unit, world=wt)
    idx = {k: sk.index(b) for k, b in joints.items()}
    if _is_tpose(sk, base, idx):
        jm = base
        notes.append("zero pose is a T-pose facing +Z: rest tpose")
    else:
        twist = _twists(Gw, Pw, idx, notes)
        jm = dataclasses.replace(base, rest="construct", twist=twist)
    return Detection(jm, "structure", up_name, UNITS.get(unit, f"{unit:g} m"), tuple(notes))


def _median_up(P, pelvis: int, head: int):
    v = np.median(P[:, head] - P[:, pelvis], axis=0)
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else None


def _forward(Pw, Gw, sk, legs, upv):
    """(T, 3) forward per frame: mean ankle -> toe direction (the foot joint, else the ankle's End Site),
    horizontal; None without feet."""
    vs = []
    for leg in legs:
        if "foot" in leg:
            vs.append(Pw[:, leg["foot"]] - Pw[:, leg["ankle"]])
        elif sk.has_end_site[leg["ankle"]]:
            vs.append(np.einsum("tij,j->ti", Gw[:, leg["ankle"]], sk.end_sites[leg["ankle"]]))
    if not vs:
        return None
    f = np.mean(vs, axis=0)
    f = f - np.outer(f @ upv, upv)
    return _unit(f)


def _assign_sides(Pw, chains, key, fwd, upv, names, notes, what) -> dict:
    a, b = chains
    by_name = (side_from_name(names[a[key]]), side_from_name(names[b[key]]))
    if fwd is not None:
        left = np.cross(upv, fwd)  # SMPL: X = Y x Z
        d = Pw[:, a[key]] - Pw[:, b[key]]
        s = np.einsum("ti,ti->t", d, left)
        width = np.median(np.linalg.norm(d, axis=-1))
        score = float(np.median(s)) / max(float(width), 1e-9)
        if abs(score) > 0.3:
            geo = ("left", "right") if score > 0 else ("right", "left")
            if by_name[0] and by_name[1] and by_name != geo:
                notes.append(f"{what}: names say {by_name[0]}={names[a[key]]}, but the motion puts it on the "
                             f"{geo[0]}; the motion wins")
            return {geo[0]: a, geo[1]: b}
    if by_name in (("left", "right"), ("right", "left")):
        notes.append(f"{what}: sides from the names (the motion does not tell them apart)")
        return {by_name[0]: a, by_name[1]: b}
    raise _fail(f"{what} {names[a[key]]!r} and {names[b[key]]!r}",
                "cannot tell left from right (no feet to give the forward direction and no side in the names)")


def _rest_dirs(sk, jm: retarget.JointMap, idx: dict) -> dict:
    """SMPL name -> (world bone direction at the zero pose, its canonical direction) for the mapped chain joints."""
    W = np.asarray(jm.world, float)
    P0 = _rest_positions(sk) @ W.T
    out = {}
    for k, j in idx.items():
        c = retarget._CHAIN_CHILD.get(k)
        while c is not None and c not in idx:
            c = retarget._CHAIN_CHILD.get(c)
        if c is None:
            continue
        d = P0[idx[c]] - P0[j]
        if np.linalg.norm(d) > 1e-9:
            out[k] = (d / np.linalg.norm(d), np.asarray(retarget.CANONICAL_DIRECTIONS[k], float))
    return out


def _is_tpose(sk, jm, idx) -> bool:
    dirs = _rest_dirs(sk, jm, idx)
    need = {"left_hip", "right_hip", "left_knee", "right_knee", "left_shoulder", "right_shoulder", "left_elbow",
            "right_elbow"}
    if not need <= set(dirs):
        return False
    cos = np.cos(np.deg2rad(TPOSE_TOL_DEG))
    if any(float(d @ c) < cos for k, (d, c) in dirs.items() if k not in ("left_ankle", "right_ankle")):
        return False
    W = np.asarray(jm.world, float)
    P0 = _rest_positions(sk) @ W.T
    return float((P0[idx["left_hip"]] - P0[idx["right_hip"]])[0]) > 0


def _hinge(Gw, Pw, parent: int, child: int, end: int):
    """The flexion axis of the joint between `parent` and `child` (a hinge like the knee), as (axis in the parent's
    frame, axis in the child's frame), signed so that flexion is a positive rotation; None if it never bends.

    Geometric, so a twist about the bones (forearm pronation) and the frames' zero-pose offsets do not enter: in the
    frames bent more than HINGE_MIN_DEG, the axis is parent bone x child bone (`end` is the joint at the child
    bone's far end), which points along +x for a knee bending backwards and along -y / +y for a left / right elbow
    bending forwards, SMPL's flexion axes; the median of its direction in each frame.
    """
    u = _unit(Pw[:, child] - Pw[:, parent])
    v = _unit(Pw[:, end] - Pw[:, child])
    n = np.cross(u, v)
    s = np.linalg.norm(n, axis=-1)
    bent = s > np.sin(np.deg2rad(HINGE_MIN_DEG))
    if int(bent.sum()) < HINGE_MIN_FRAMES:
        return None
    aw = n[bent] / s[bent, None]
    a_parent = np.median(np.einsum("tji,tj->ti", Gw[bent, parent], aw), axis=0)
    a_child = np.median(np.einsum("tji,tj->ti", Gw[bent, child], aw), axis=0)
    return a_parent / np.linalg.norm(a_parent), a_child / np.linalg.norm(a_child)


def _median_local(Gw, j: int, world_vecs: np.ndarray):
    """Median over frames of world vectors (T, 3) expressed in joint j's frame, unit, or None."""
    loc = np.einsum("tji,tj->ti", Gw[:, j], world_vecs)
    v = np.median(_unit(loc), axis=0)
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else None


def _twists(Gw, Pw, idx: dict, notes: list) -> dict:
    """twist rules (local lateral axis, world direction, local bone axis) for every mapped joint, from the motion."""
    T = Gw.shape[0]
    rules = {}

    def bone_local(k):
        j = idx[k]
        c = retarget._CHAIN_CHILD.get(k)
        while c is not None and c not in idx:
            c = retarget._CHAIN_CHILD.get(c)
        if c is not None:
            return _median_local(Gw, j, Pw[:, idx[c]] - Pw[:, j])
        p = smpl.JOINT_NAMES[smpl.PARENTS[smpl.JOINT_NAMES.index(k)]]
        if k in ("head", "left_wrist", "right_wrist") and p in idx:
            # The end of a chain (eyes, fingers below): the incoming bone, which has the same T-pose direction.
            return _median_local(Gw, j, Pw[:, j] - Pw[:, idx[p]])
        return None

    def put(k, lateral_local, world_dir):
        if k not in idx or lateral_local is None:
            return
        b = bone_local(k)
        rule = (tuple(float(x) for x in lateral_local), tuple(float(x) for x in world_dir))
        if b is not None:
            rule = rule + (tuple(float(x) for x in b),)
        rules[k] = rule

    hips = Pw[:, idx["left_hip"]] - Pw[:, idx["right_hip"]]
    shoulders = (Pw[:, idx["left_shoulder"]] - Pw[:, idx["right_shoulder"]])
    for k, lat in (("pelvis", hips), ("spine1", hips), ("spine2", _unit(hips) + _unit(shoulders)),
                   ("spine3", shoulders), ("neck", shoulders), ("head", shoulders)):
        if k in idx:
            put(k, _median_local(Gw, idx[k], lat), (1.0, 0.0, 0.0))
    up = np.broadcast_to([0.0, 1.0, 0.0], (T, 3))
    for side in ("left", "right"):
        knee = _hinge(Gw, Pw, idx[f"{side}_hip"], idx[f"{side}_knee"], idx[f"{side}_ankle"])
        if knee is None:
            notes.append(f"{side} knee never bends {HINGE_MIN_DEG:g} deg: its twist is the zero pose's")
        else:
            put(f"{side}_hip", knee[0], (1.0, 0.0, 0.0))
            put(f"{side}_knee", knee[1], (1.0, 0.0, 0.0))
            axis_w = np.einsum("tij,j->ti", Gw[:, idx[f"{side}_knee"]], knee[1])
            for k in ("ankle", "foot"):
                if f"{side}_{k}" in idx:
                    put(f"{side}_{k}", _median_local(Gw, idx[f"{side}_{k}"], axis_w), (1.0, 0.0, 0.0))
        flex = (0.0, -1.0, 0.0) if side == "left" else (0.0, 1.0, 0.0)
        elbow = _hinge(Gw, Pw, idx[f"{side}_shoulder"], idx[f"{side}_elbow"], idx[f"{side}_wrist"])
        if elbow is None:
            notes.append(f"{side} elbow never bends {HINGE_MIN_DEG:g} deg: its twist is the zero pose's")
        else:
            put(f"{side}_shoulder", elbow[0], flex)
            put(f"{side}_elbow", elbow[1], flex)
            axis_w = np.einsum("tij,j->ti", Gw[:, idx[f"{side}_elbow"]], elbow[1])
            if f"{side}_wrist" in idx:
                put(f"{side}_wrist", _median_local(Gw, idx[f"{side}_wrist"], axis_w), flex)
        if f"{side}_collar" in idx:
            put(f"{side}_collar", _median_local(Gw, idx[f"{side}_collar"], up), (0.0, 1.0, 0.0))
    return rules


def resolve(skeleton, data: bvh_io.BVHData) -> retarget.JointMap:
    """The joint map for a `--skeleton` value and a parsed file: 'auto' detects (built-in or by structure)."""
    if skeleton in (None, "auto"):
        jm = builtin_for(data.skeleton.names)  # the common case, without forward kinematics
        return jm if jm is not None else detect(data).joint_map
    return retarget.resolve(skeleton, data.skeleton.names)
