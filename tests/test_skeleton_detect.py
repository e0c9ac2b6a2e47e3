"""`--skeleton auto` by structure (io/skeleton_detect.py) and the retargeting self-check (io/retarget_check.py)."""

import dataclasses
import tarfile

import numpy as np
import pytest
from helpers import families

from imupose.core import errors, smpl
from imupose.geometry import rotations_np
from imupose.io import bvh, mocap, retarget, retarget_check, skeleton_detect

BODY = list(range(22))  # SMPL's hands are identity for every skeleton


def _angle(A, B):
    """Geodesic angle (rad) in float64 (the trace formula loses ~1e-4 rad near zero)."""
    R = np.swapaxes(np.asarray(A, np.float64), -1, -2) @ np.asarray(B, np.float64)
    q = rotations_np.matrix_to_quat(R)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


@pytest.fixture(scope="module")
def known():
    return families.known_motion()


def _auto(text, name="x.bvh"):
    d = bvh.parse_bvh(text, name=name)
    det = skeleton_detect.detect(d)
    rot, trans = retarget.retarget(d, det.joint_map)
    return d, det, rot, trans


@pytest.mark.parametrize("family", sorted(families.FAMILIES))
@pytest.mark.parametrize("variant", ["plain", "prefix", "mm", "m"])
def test_families_retarget_exactly(known, family, variant):
    """Renamed joints (each family's own names), a namespace prefix, extra finger/twist/end joints, other units."""
    kw = {"plain": {}, "prefix": {"prefix": "mixamorig:"}, "mm": {"unit": 0.001}, "m": {"unit": 1.0}}[variant]
    d, det, rot, trans = _auto(families.family_bvh(family, known, **kw))
    assert det.method == "structure" and det.joint_map.rest == "tpose"
    ref = families.family_motion(known, family)
    assert _angle(rot[:, BODY], ref[:, BODY]).max() < 1e-4
    np.testing.assert_allclose(trans, known.trans, atol=1e-5)  # the unit is found from the body's size
    expected = families.mapped(family)
    assert set(det.joint_map.joints) == expected
    assert retarget_check.check(d, det.joint_map, rot).ok


@pytest.mark.parametrize("family", sorted(families.FAMILIES))
def test_families_other_rest_pose_and_axes(known, family):
    """Every joint's local axes turned at random (the zero pose is no T-pose) and a Z-up world: within 2 deg median."""
    d, det, rot, trans = _auto(families.family_bvh(family, known, bind_seed=7, z_up=True))
    assert det.joint_map.rest == "construct" and det.up_axis == "+Z"
    err = np.rad2deg(_angle(rot[:, BODY], families.family_motion(known, family)[:, BODY]))
    assert np.median(err) < 2.0
    # the hinges the reference is built from come out exact: knees and elbows
    for j in ("left_knee", "right_knee", "left_elbow", "right_elbow"):
        assert np.median(err[:, smpl.JOINT_INDEX[j]]) < 0.5, j
    np.testing.assert_allclose(trans, known.trans, atol=1e-5)
    assert retarget_check.check(d, det.joint_map, rot).ok


def test_written_map_reproduces_detection(known, tmp_path):
    text = families.family_bvh("daz", known, bind_seed=3)
    d, det, rot, _ = _auto(text)
    p = tmp_path / "map.json"
    p.write_text(__import__("json").dumps(retarget.joint_map_json(det.joint_map)))
    rot2, _ = retarget.retarget(d, str(p))
    assert _angle(rot2, rot).max() < 1e-6


def test_builtin_signature_keeps_builtin_map(known, tmp_path):
    """SMPL writer output and an Xsens-like rig keep their built-in maps (also with a namespace prefix)."""
    p = tmp_path / "smpl.bvh"
    bvh.write_smpl_bvh(known, p)
    text = p.read_text()
    d = bvh.parse_bvh(text)
    assert skeleton_detect.resolve("auto", d) is retarget.BUILTIN["smpl"]
    for n in sorted(smpl.JOINT_NAMES, key=len, reverse=True):
        text = text.replace(f" {n}\n", f" rig:{n}\n")
    d2 = bvh.parse_bvh(text)
    jm = skeleton_detect.resolve("auto", d2)
    assert jm.name == "smpl-prefixed" and jm.joints["left_knee"] == "rig:left_knee"
    r1, _ = retarget.retarget(d, "smpl")
    r2, _ = retarget.retarget(d2, jm)
    assert np.array_equal(r1, r2)


def test_side_from_names():
    for n, s in [("LeftArm", "left"), ("mixamorig:RightUpLeg", "right"), ("lShldr", "left"), ("rThigh", "right"),
                 ("thigh_l", "left"), ("upperarm_r", "right"), ("L_Hip", "left"), ("lfemur", "left"),
                 ("rhumerus", "right"), ("Arm.L", "left"), ("Hips", None), ("LowerBack", None), ("root", None)]:
        assert skeleton_detect.side_from_name(n) == s, n


def test_ambiguous_structure_fails_with_one_line():
    joints = [("Root", None, (0, 0, 0)), ("A", "Root", (0, -40, 0)), ("B", "A", (0, -40, 0)),
              ("C", "Root", (0, 40, 0)), ("D", "C", (0, 40, 0))]  # a stick: no branch points
    from test_retarget import _bvh_text

    d = bvh.parse_bvh(_bvh_text(joints, np.zeros((3, 3 + 15))), name="stick.bvh")
    with pytest.raises(errors.InputError) as e:
        skeleton_detect.detect(d)
    msg = str(e.value)
    assert "\n" not in msg and "found" in msg and "--skeleton FILE" in msg and "inspect" in msg
    with pytest.raises(errors.InputError, match="stick.bvh: cannot detect"):
        mocap.load_motion("stick.bvh", _bvh_text(joints, np.zeros((3, 3 + 15))).encode())


def test_sides_from_the_motion_when_names_say_nothing(known):
    """Joints named J0, J1, ...: left and right come from the motion (ankle End Sites point forward)."""
    joints = [j for j in families.FAMILIES["neuron"]]
    ren = {n: f"J{i}" for i, (n, _, _, _) in enumerate(joints)}
    joints = [(ren[n], ren.get(p) if p else None, k, o) for n, p, k, o in joints]
    text = families.family_bvh("neuron", known, joints=joints)
    _, det, rot, _ = _auto(text)
    assert det.joint_map.joints["left_knee"] == ren["LeftLeg"]
    assert det.joint_map.joints["right_elbow"] == ren["RightForeArm"]
    assert _angle(rot[:, BODY], families.family_motion(known, "neuron")[:, BODY]).max() < 1e-4


# --- the self-check fails on wrong maps --------------------------------------------------------------------------


def _swap(jm):
    sw = {}
    for k, v in jm.joints.items():
        o = k.replace("left", "RIGHT").replace("right", "left").replace("RIGHT", "right")
        sw[o] = v
    return dataclasses.replace(jm, name="swapped", joints=sw,
                               twist={k.replace("left", "RIGHT").replace("right", "left").replace("RIGHT", "right"): v
                                      for k, v in jm.twist.items()})


def _twisted_forearm(jm, side="left", deg=90.0):
    """The map with the forearm's reference turned about the forearm bone (rest tpose -> explicit twist rules)."""
    c = np.cos(np.deg2rad(deg))
    s = np.sin(np.deg2rad(deg))
    twist = dict(jm.twist)
    flex = (0.0, -1.0, 0.0) if side == "left" else (0.0, 1.0, 0.0)
    twist[f"{side}_elbow"] = ((0.0, c * flex[1], s), flex)  # local y -> turned by deg about the bone (x)
    return dataclasses.replace(jm, name="twisted", rest="construct", twist=twist)


def test_check_fails_on_swapped_and_twisted_maps(known):
    d, det, rot, _ = _auto(families.family_bvh("mixamo", known))
    assert retarget_check.check(d, det.joint_map, rot).ok
    for bad, what in ((_swap(det.joint_map), "left_elbow"), (_twisted_forearm(det.joint_map), "left_elbow")):
        r, _ = retarget.retarget(d, bad)
        res = retarget_check.check(d, bad, r)
        assert not res.ok and any(what in p for p in res.problems), res.problems
        assert res.reason().startswith("retarget self-check failed")


def test_check_fails_on_a_joint_mapped_off_its_chain(known):
    d, det, _, _ = _auto(families.family_bvh("unreal", known))
    joints = dict(det.joint_map.joints)
    joints["left_elbow"] = joints["left_wrist"]  # the elbow mapped one joint too far down
    del joints["left_wrist"]
    bad = dataclasses.replace(det.joint_map, joints=joints)
    r, _ = retarget.retarget(d, bad)
    res = retarget_check.check(d, bad, r)
    assert not res.ok and any("left_elbow" in p for p in res.problems)


# --- real data ---------------------------------------------------------------------------------------------------


def _ds3(shared_data):
    path = shared_data / "cmu-subsets/ds3_cmu_bvh.tar.xz"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    with tarfile.open(path, "r|xz") as tf:
        for ti in tf:
            if ti.isfile() and ti.name.endswith(".bvh"):
                yield ti.name, tf.extractfile(ti).read()


@pytest.mark.slow
def test_cmu_subsets_all_detect_and_pass_the_check(shared_data):
    """All 107 takes of the three CMU skeletons: detected with no map, the self-check passes on every take."""
    seen = {}
    for name, data in _ds3(shared_data):
        d = bvh.parse_bvh(data, name=name)
        jm = skeleton_detect.resolve("auto", d)
        rot, _ = retarget.retarget(d, jm)
        res = retarget_check.check(d, jm, rot)
        assert res.ok, (name, res.problems)
        folder = name.split("/")[-2]
        seen.setdefault(folder, set()).add(jm.name)
        for h, c in res.hinges.items():
            assert c is None or c > 0.8, (name, h, c)
    assert seen == {"subject69_walk_turn": {"detected"}, "subject94_indian_dance": {"cmu"},
                    "subjects60_61_salsa": {"detected"}}


@pytest.mark.slow
def test_cmu_subject69_and_daz_mapping(shared_data):
    """The detected maps of the two new families name the joints a person would (pinned)."""
    got = {}
    for name, data in _ds3(shared_data):
        key = name.split("/")[-2]
        if key in got or key == "subject94_indian_dance":
            continue
        d = bvh.parse_bvh(data, name=name)
        det = skeleton_detect.detect(d)
        got[key] = det
        if len(got) == 2:
            break
    j69 = got["subject69_walk_turn"].joint_map.joints
    assert (j69["pelvis"], j69["spine1"], j69["spine2"], j69["spine3"], j69["neck"], j69["head"]) == (
        "Hips", "Spine", "Spine1", "Spine2", "Neck", "Head")
    assert (j69["left_hip"], j69["left_knee"], j69["left_ankle"], j69["left_foot"]) == (
        "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe")
    assert (j69["right_collar"], j69["right_shoulder"], j69["right_elbow"], j69["right_wrist"]) == (
        "RightShoulder", "RightArm", "RightForeArm", "RightHand")
    jd = got["subjects60_61_salsa"].joint_map.joints
    assert (jd["pelvis"], jd["spine1"], jd["spine3"], jd["neck"], jd["head"]) == ("hip", "abdomen", "chest", "neck",
                                                                                   "head")
    assert (jd["left_hip"], jd["left_knee"], jd["left_ankle"]) == ("lThigh", "lShin", "lFoot")
    assert (jd["left_collar"], jd["left_shoulder"], jd["left_elbow"], jd["left_wrist"]) == (
        "lCollar", "lShldr", "lForeArm", "lHand")
    assert "spine2" not in jd and "left_foot" not in jd
    assert got["subjects60_61_salsa"].unit_name == "m" and got["subject69_walk_turn"].unit_name == "cm"


def _ds2_members(shared_data, n):
    path = shared_data / "bandai-namco-ds2/ds2_bvh.tar.xz"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    out = []
    with tarfile.open(path, "r|xz") as tf:
        for ti in tf:
            if ti.isfile() and ti.name.endswith(".bvh"):
                out.append((ti.name, tf.extractfile(ti).read()))
                if len(out) == n:
                    break
    return out


def test_builtin_banks_stay_bit_identical(shared_data):
    """ds2 clips: `auto` (now with detection by structure and the self-check) gives main's arrays byte for byte."""
    for name, data in _ds2_members(shared_data, 3):
        d = bvh.parse_bvh(data, name=name)
        old_rot, old_trans = retarget.retarget(d, retarget.detect(d.skeleton.names))  # main's code path
        q, trans, _, skel, check = mocap.convert_checked(name, data, "auto", 60.0)
        old_q = rotations_np.resample_quats(rotations_np.matrix_to_quat(old_rot), d.fps, 60.0)
        old_t = rotations_np.resample_linear(np.asarray(old_trans, np.float64), d.fps, 60.0)
        assert skel == "bandai" and check.ok
        assert q.tobytes() == old_q.tobytes() and trans.tobytes() == old_t.tobytes()
