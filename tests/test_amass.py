"""AMASS npz reader: Z-up -> Y-up, key variants, bad input."""

import io

import numpy as np
import pytest

from imupose.core import errors
from imupose.geometry import rotations_np, skeleton
from imupose.io import amass


def _npz(path, **arrays):
    np.savez(path, **arrays)
    return path


def _poses(T, width=156, seed=0):
    return np.random.default_rng(seed).normal(0, 0.3, (T, width))


@pytest.mark.parametrize("width, rate_key", [(156, "mocap_framerate"), (72, "mocap_frame_rate"),
                                             (165, "mocap_frame_rate")])
def test_read_amass(tmp_path, width, rate_key):
    T = 7
    poses = _poses(T, width)
    trans = np.random.default_rng(1).normal(0, 1, (T, 3))
    p = _npz(tmp_path / "a.npz", poses=poses, trans=trans, betas=np.zeros(16), **{rate_key: 120.0})
    m = amass.read_amass(p)
    assert m.rot.shape == (T, 24, 3, 3) and m.rot.dtype == np.float32
    assert m.fps == 120.0 and m.source_fps == 120.0 and str(p) in m.name
    R_body = rotations_np.axis_angle_to_matrix(poses[:, 3:66].reshape(T, 21, 3))
    np.testing.assert_allclose(m.rot[:, 1:22], R_body, atol=1e-6)
    R_root = rotations_np.axis_angle_to_matrix(poses[:, :3])
    np.testing.assert_allclose(m.rot[:, 0], amass.R_YUP_ZUP @ R_root, atol=1e-6)
    if width == 72:
        np.testing.assert_allclose(m.rot[:, 22], rotations_np.axis_angle_to_matrix(poses[:, 66:69]), atol=1e-6)
    else:
        np.testing.assert_allclose(m.rot[:, 22:], np.broadcast_to(np.eye(3), (T, 2, 3, 3)), atol=1e-7)
    # the pelvis lands at C (J0 + trans): SMPL's trans semantics in the rotated world
    j0 = skeleton.OFFSETS[0].astype(np.float64)
    np.testing.assert_allclose(m.trans + j0, (j0 + trans) @ amass.R_YUP_ZUP.T, atol=1e-5)


def test_zup_to_yup_is_upright():
    # AMASS subjects stand with their body's up axis (SMPL +y) along world +z: the root pose
    # Rx(+90 deg) in Z-up becomes identity-like upright in Y-up.
    root = np.array([[np.pi / 2, 0.0, 0.0]])
    R = amass.R_YUP_ZUP @ rotations_np.axis_angle_to_matrix(root)[0]
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 1, 0], atol=1e-12)


def test_bytes_input():
    buf = io.BytesIO()
    np.savez(buf, poses=_poses(3), trans=np.zeros((3, 3)), mocap_framerate=60)
    m = amass.read_amass(buf.getvalue(), name="mem.npz")
    assert m.num_frames == 3 and m.name == "mem.npz"


@pytest.mark.parametrize(
    "arrays, problem",
    [
        (dict(pose=np.zeros((3, 156)), trans=np.zeros((3, 3)), mocap_framerate=60), "no 'poses'"),
        (dict(poses=np.zeros((3, 156)), mocap_framerate=60), "no 'trans'"),
        (dict(poses=np.zeros((3, 156)), trans=np.zeros((3, 3))), "frame_rate"),
        (dict(poses=np.zeros((3, 10)), trans=np.zeros((3, 3)), mocap_framerate=60), "'poses' must be"),
        (dict(poses=np.zeros((0, 156)), trans=np.zeros((0, 3)), mocap_framerate=60), "zero-length"),
        (dict(poses=np.full((3, 156), np.nan), trans=np.zeros((3, 3)), mocap_framerate=60), "NaN"),
        (dict(poses=np.zeros((3, 156)), trans=np.zeros((4, 3)), mocap_framerate=60), "'trans' must be"),
        (dict(poses=np.array([{"a": 1}], dtype=object), trans=np.zeros((3, 3)), mocap_framerate=60), "cannot read"),
    ],
)
def test_bad_amass(tmp_path, arrays, problem):
    p = _npz(tmp_path / "bad.npz", **arrays)
    with pytest.raises(errors.InputError) as e:
        amass.read_amass(p)
    assert str(e.value).startswith(str(p)) and problem in str(e.value)


def test_not_an_npz(tmp_path):
    p = tmp_path / "x.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(errors.InputError, match="cannot read npz"):
        amass.read_amass(p)
