"""BVH parser and SMPL-24 writer: channel orders, round trip, bad input."""

import numpy as np
import pytest

from imupose.core import errors
from imupose.io import retarget
from imupose.geometry import rotations_np
from imupose.io import bvh, mocap

from helpers.motions import random_motion
from helpers.rotations import angle_deg as _angle_deg

_TWO_JOINT = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -40 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
1 2 3 10 20 30 40 50 60
0 0 0 0 0 0 0 0 0
"""


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_round_trip(order):
    rng = np.random.default_rng(1)
    a = rng.uniform(-3, 3, (200, 3))
    a[:, 1] = rng.uniform(-1.5, 1.5, 200)
    a[:3, 1] = np.pi / 2  # gimbal lock
    R = rotations_np.euler_to_matrix(a, order)
    np.testing.assert_allclose(rotations_np.euler_to_matrix(rotations_np.matrix_to_euler(R, order), order), R, atol=1e-9)


def test_parse_channel_orders_and_positions():
    d = bvh.parse_bvh(_TWO_JOINT, name="two.bvh")
    assert d.skeleton.names == ("Hips", "Knee")
    assert d.skeleton.parents == (-1, 0)
    assert d.num_frames == 2 and d.fps == 30.0
    L = d.local_rotations()
    r = np.deg2rad
    np.testing.assert_allclose(L[0, 0], rotations_np.axis_rotation(r(10), 2) @ rotations_np.axis_rotation(r(20), 0)
                               @ rotations_np.axis_rotation(r(30), 1), atol=1e-12)
    np.testing.assert_allclose(L[0, 1], rotations_np.axis_rotation(r(40), 0) @ rotations_np.axis_rotation(r(50), 1)
                               @ rotations_np.axis_rotation(r(60), 2), atol=1e-12)
    np.testing.assert_allclose(L[1], np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-12)
    tr = d.translations()
    np.testing.assert_allclose(tr[0, 0], [1, 2, 3])
    np.testing.assert_allclose(tr[0, 1], [0, -40, 0])
    assert d.skeleton.has_end_site.tolist() == [False, True]


@pytest.mark.parametrize("skeleton", ["auto", "smpl"])
def test_smpl_round_trip(tmp_path, skeleton):
    m = random_motion(T=25)
    path = tmp_path / "smpl.bvh"
    bvh.write_smpl_bvh(m, path)
    d = bvh.read_bvh(path)
    rot, trans = retarget.retarget(d, skeleton)
    assert rot.shape == (25, 24, 3, 3)
    err = _angle_deg(rot.astype(np.float64), m.rot.astype(np.float64))
    assert err.max() < 0.1, err.max()
    np.testing.assert_allclose(trans, m.trans, atol=1e-4)
    assert d.fps == pytest.approx(30.0)


@pytest.mark.parametrize(
    "text, problem",
    [
        (_TWO_JOINT[: _TWO_JOINT.index("0 0 0 0 0 0 0 0 0")], "truncated"),
        (_TWO_JOINT.replace("MOTION", "").replace("Frames", "X"), "no MOTION"),
        (_TWO_JOINT[:60], "no MOTION"),
        (_TWO_JOINT.replace("40 50 60", "40 nan 60"), "NaN"),
        (_TWO_JOINT.replace("40 50 60", "40 abc 60"), "non-numeric"),
        (_TWO_JOINT.replace("Frames: 2", "Frames: 0"), "zero-length"),
        (_TWO_JOINT.replace("OFFSET 0 -40 0\n    CHANNELS", "OFFSET 0 -40\n    CHANNELS"), "malformed"),
        (_TWO_JOINT.replace("  }\n}\nMOTION", "  }\nMOTION"), "unbalanced"),
        (_TWO_JOINT.replace("Xrotation Yrotation Zrotation", "Xrotation Yrotation Wrotation"), "unknown channel"),
        ("hello world", "no MOTION"),
    ],
)
def test_bad_bvh(text, problem):
    with pytest.raises(errors.InputError) as e:
        bvh.parse_bvh(text, name="bad.bvh")
    msg = str(e.value)
    assert msg.startswith("bad.bvh: ") and problem in msg and "\n" not in msg


def test_read_missing_file(tmp_path):
    with pytest.raises(errors.InputError, match="cannot read"):
        bvh.read_bvh(tmp_path / "nope.bvh")


def test_crlf_and_tabs():
    d = bvh.parse_bvh(_TWO_JOINT.replace("\n", "\r\n").replace(" ", "\t"), name="crlf.bvh")
    assert d.skeleton.names == ("Hips", "Knee") and d.values.shape == (2, 9)
    assert d.values[0, 8] == 60.0


def test_read_motion_resamples(tmp_path):
    m = random_motion(T=11, fps=30.0)
    bvh.write_smpl_bvh(m, tmp_path / "a.bvh")
    out = mocap.read_motion(tmp_path / "a.bvh", fps=60.0)
    assert out.num_frames == 21 and out.fps == 60.0 and out.source_fps == 30.0
    assert _angle_deg(out.rot[::2], m.rot).max() < 0.1
    same = mocap.read_motion(tmp_path / "a.bvh")
    assert same.num_frames == 11 and same.fps == 30.0
