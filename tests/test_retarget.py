"""Retargeting: skeleton detection, joint maps, CMU/Xsens/Bandai skeletons, user map files."""

import json
import tarfile

import numpy as np
import pytest

from imupose.core import errors
from imupose.io import retarget
from imupose.geometry import skeleton
from imupose.io import bvh
from helpers.motions import random_motion
from helpers.rotations import angle_deg as _angle_deg

J = skeleton.JOINT_INDEX


def _rotvec_deg(R):
    from scipy.spatial.transform import Rotation

    return np.rad2deg(Rotation.from_matrix(np.asarray(R, np.float64)).as_rotvec())


def _bvh_text(joints, frames, frame_time=1 / 30):
    """joints: list of (name, parent_name|None, offset); all get ZXY rotation channels, the root
    also positions. frames: (T, 3 + 3 J) channel values."""
    kids = {}
    for name, parent, _ in joints:
        kids.setdefault(parent, []).append(name)
    off = {n: o for n, _, o in joints}
    lines = ["HIERARCHY"]

    def emit(n, root):
        lines.append(("ROOT " if root else "JOINT ") + n)
        lines.append("{")
        lines.append("OFFSET %g %g %g" % tuple(off[n]))
        lines.append(("CHANNELS 6 Xposition Yposition Zposition " if root else "CHANNELS 3 ")
                     + "Zrotation Xrotation Yrotation")
        for c in kids.get(n, []):
            emit(c, False)
        if not kids.get(n):
            e = np.asarray(off[n], float)
            e = e / max(np.linalg.norm(e), 1e-9)  # End Site continues the last bone
            lines.extend(["End Site", "{", "OFFSET %g %g %g" % tuple(e), "}"])
        lines.append("}")

    emit(joints[0][0], True)
    lines += ["MOTION", f"Frames: {len(frames)}", f"Frame Time: {frame_time}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in frames]
    return "\n".join(lines) + "\n"


def _dfs(joints):
    kids = {}
    for name, parent, _ in joints:
        kids.setdefault(parent, []).append(name)
    out = []

    def walk(n):
        out.append(n)
        for c in kids.get(n, []):
            walk(c)

    walk(joints[0][0])
    return out


_CMU = [
    ("Hips", None, (0, 0, 0)),
    ("LHipJoint", "Hips", (0, 0, 0)), ("LeftUpLeg", "LHipJoint", (1.6, -1.8, 0)),
    ("LeftLeg", "LeftUpLeg", (0, -7, 0)), ("LeftFoot", "LeftLeg", (0, -7, 0)),
    ("LeftToeBase", "LeftFoot", (0, -0.6, 1.3)),
    ("RHipJoint", "Hips", (0, 0, 0)), ("RightUpLeg", "RHipJoint", (-1.6, -1.8, 0)),
    ("RightLeg", "RightUpLeg", (0, -7, 0)), ("RightFoot", "RightLeg", (0, -7, 0)),
    ("RightToeBase", "RightFoot", (0, -0.6, 1.3)),
    ("LowerBack", "Hips", (0, 0, 0)), ("Spine", "LowerBack", (0, 2.1, 0)),
    ("Spine1", "Spine", (0, 2.1, 0)), ("Neck", "Spine1", (0, 0, 0)), ("Neck1", "Neck", (0, 1.6, 0)),
    ("Head", "Neck1", (0, 1.6, 0)),
    ("LeftShoulder", "Spine1", (0, 0, 0)), ("LeftArm", "LeftShoulder", (3.3, 0, 0)),
    ("LeftForeArm", "LeftArm", (5, 0, 0)), ("LeftHand", "LeftForeArm", (3.5, 0, 0)),
    ("RightShoulder", "Spine1", (0, 0, 0)), ("RightArm", "RightShoulder", (-3.3, 0, 0)),
    ("RightForeArm", "RightArm", (-5, 0, 0)), ("RightHand", "RightForeArm", (-3.5, 0, 0)),
]  # fmt: skip


def test_cmu_skeleton_knee_and_elbow():
    order = _dfs(_CMU)
    T = 4
    frames = np.zeros((T, 3 + 3 * len(order)))
    frames[:, 1] = 17.0  # hips height, CMU units
    knee = np.linspace(0, 60, T)
    col = lambda name: 3 + 3 * order.index(name)  # noqa: E731  (Z X Y per joint)
    frames[:, col("LeftLeg") + 1] = knee  # X rotation
    frames[:, col("RightForeArm") + 2] = 45.0  # Y rotation
    d = bvh.parse_bvh(_bvh_text(_CMU, frames), name="cmu.bvh")
    assert retarget.detect(d.skeleton.names).name == "cmu"
    rot, trans = retarget.retarget(d, "auto")
    rv = _rotvec_deg(rot[:, J["left_knee"]])
    np.testing.assert_allclose(rv[:, 0], knee, atol=1e-3)
    np.testing.assert_allclose(rv[:, 1:], 0, atol=1e-3)
    np.testing.assert_allclose(_rotvec_deg(rot[:, J["right_elbow"]]), [[0, 45, 0]] * T, atol=1e-3)
    # (toes excluded: this synthetic toe's End Site continues the inclined foot bone)
    others = [k for k in range(22) if k not in (J["left_knee"], J["right_elbow"], 10, 11)]
    assert _angle_deg(rot[:, others], np.eye(3)).max() < 2  # near-T-pose rest: small offsets
    np.testing.assert_allclose(trans[:, 1] + skeleton.OFFSETS[0, 1], 17.0 * 0.0254 / 0.45, atol=1e-5)


def test_unknown_skeleton_lists_joints():
    joints = [("Root", None, (0, 0, 0)), ("ThighL", "Root", (0, -1, 0))]
    d = bvh.parse_bvh(_bvh_text(joints, np.zeros((2, 9))), name="odd.bvh")
    with pytest.raises(errors.InputError, match="unknown skeleton.*Root, ThighL"):
        retarget.retarget(d, "auto")
    with pytest.raises(errors.InputError, match="not in the file"):
        retarget.retarget(d, "bandai")
    with pytest.raises(errors.InputError, match="--skeleton"):
        retarget.resolve("nonsense", d.skeleton.names)


def test_user_joint_map_file(tmp_path):
    m = random_motion(T=10, seed=3)
    p = tmp_path / "smpl.bvh"
    bvh.write_smpl_bvh(m, p)
    text = p.read_text()
    for n in sorted(skeleton.JOINT_NAMES, key=len, reverse=True):
        text = text.replace(f" {n}\n", f" my_{n}\n")
    (tmp_path / "mine.bvh").write_text(text)
    mapping = {"name": "mine", "rest": "tpose", "unit": "cm",
               "joints": {n: f"my_{n}" for n in skeleton.JOINT_NAMES if n not in ("left_hand", "right_hand")}}
    (tmp_path / "map.json").write_text(json.dumps(mapping))
    d = bvh.read_bvh(tmp_path / "mine.bvh")
    with pytest.raises(errors.InputError, match="unknown skeleton"):
        retarget.retarget(d, "auto")
    rot, trans = retarget.retarget(d, str(tmp_path / "map.json"))
    body = list(range(22))
    assert _angle_deg(rot[:, body], m.rot[:, body]).max() < 0.1
    assert _angle_deg(rot[:, 22:], np.eye(3)).max() < 1e-4  # unmapped -> identity
    (tmp_path / "bad.json").write_text(json.dumps({"joints": {"kneecap": "x"}}))
    with pytest.raises(errors.InputError, match="unknown SMPL joint"):
        retarget.load_joint_map(tmp_path / "bad.json")


def test_xsens_mvn_bvh(shared_data):
    d = bvh.read_bvh(shared_data / "real-imu/blender_mvnx_upperbody/test_mocap.bvh")
    jm = retarget.detect(d.skeleton.names)
    assert jm.name == "xsens"
    rot, trans = retarget.retarget(d, jm)
    assert rot.shape == (112, 24, 3, 3) and np.all(np.isfinite(rot)) and np.all(np.isfinite(trans))
    legs = [J[n] for n in ("left_knee", "right_knee", "left_ankle", "right_ankle", "left_foot", "right_foot")]
    assert _angle_deg(rot[:, legs], np.eye(3)).max() < 10  # upper-body take: legs ~static
    assert _rotvec_deg(rot[:, J["left_shoulder"]]).std(axis=0).max() > 3  # arms move
    # upright pelvis: its up axis stays within 30 deg of world up
    assert np.all(rot[:, 0, 1, 1] > np.cos(np.deg2rad(30)))


_XSENS_UPPER = [
    ("Hips", None, (0, 0, 0)), ("Chest", "Hips", (0, 11, 0)), ("Chest2", "Chest", (0, 9, 0)),
    ("Chest3", "Chest2", (0, 8, 0)), ("Chest4", "Chest3", (0, 8, 0)), ("Neck", "Chest4", (0, 12, 0)),
    ("Head", "Neck", (0, 9, 0)),
    ("LeftCollar", "Chest4", (3, 7, 0)), ("LeftShoulder", "LeftCollar", (14, 0, 0)),
    ("LeftElbow", "LeftShoulder", (26, 0, 0)), ("LeftWrist", "LeftElbow", (22, 0, 0)),
    ("RightCollar", "Chest4", (-3, 7, 0)), ("RightShoulder", "RightCollar", (-14, 0, 0)),
    ("RightElbow", "RightShoulder", (-26, 0, 0)), ("RightWrist", "RightElbow", (-22, 0, 0)),
]  # fmt: skip


def test_xsens_without_legs_gives_identity_legs():
    order = _dfs(_XSENS_UPPER)
    frames = np.zeros((3, 3 + 3 * len(order)))
    frames[:, 3 + 3 * order.index("LeftElbow") + 2] = -70.0  # Y rotation: left elbow flexion
    d = bvh.parse_bvh(_bvh_text(_XSENS_UPPER, frames), name="upper.bvh")
    rot, _ = retarget.retarget(d, "auto")
    np.testing.assert_allclose(_rotvec_deg(rot[:, J["left_elbow"]]), [[0, -70, 0]] * 3, atol=1e-3)
    legs = [J[n] for n in ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle")]
    assert _angle_deg(rot[:, legs], np.eye(3)).max() < 1e-4
    with pytest.raises(errors.InputError, match="not in the file"):  # too few joints for bandai
        retarget.retarget(d, "bandai")


def _bandai_member(tar_path, member):
    with tarfile.open(tar_path, "r|xz") as tf:
        for ti in tf:
            if ti.name == member:
                return tf.extractfile(ti).read()
    raise AssertionError(member)


@pytest.mark.slow
def test_bandai_walk_sanity(shared_data):
    """Knee flexion = +x of the knee, elbow flexion mostly about y (-left, +right), little twist."""
    data = _bandai_member(shared_data / "bandai-namco-ds2/ds2_bvh.tar.xz",
                          "data/dataset-2_walk_active_001.bvh")
    d = bvh.parse_bvh(data, name="walk_active_001.bvh")
    assert retarget.detect(d.skeleton.names).name == "bandai"
    rot, trans = retarget.retarget(d, "auto")
    for knee in ("left_knee", "right_knee"):
        rv = _rotvec_deg(rot[:, J[knee]])
        assert rv[:, 0].max() > 50 and rv[:, 0].min() > -5  # flexes, never hyperextends
        assert np.abs(rv[:, 1:]).max() < 3  # twist / abduction leakage
    for elbow, sign in (("left_elbow", -1), ("right_elbow", 1)):
        rv = _rotvec_deg(rot[:, J[elbow]])
        assert sign * rv[:, 1].mean() > 45
        assert np.abs(rv[:, 1]).mean() > 3 * np.abs(rv[:, [0, 2]]).mean(axis=0).max()
    # upright and walking forward along the facing direction (+z of the pelvis)
    assert np.all(rot[:, 0, 1, 1] > np.cos(np.deg2rad(25)))
    step = trans[-1] - trans[0]
    fwd = rot[:, 0, :, 2].mean(axis=0)
    assert np.dot(step, fwd) / np.linalg.norm(step) > 0.9
    hip = _rotvec_deg(rot[:, J["left_hip"]])
    assert hip[:, 0].min() < -20  # hip flexion is negative about x in SMPL
