"""Property-based round trips of imupose.geometry.rotations and encodings (hypothesis, float64).

Each property holds for every rotation; hypothesis searches the input space (small angles, near pi, axes
along the coordinate axes) for a counterexample, beside the fixed cases and SciPy comparisons of
test_rotations.py and test_encodings.py.
"""

import jax
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from imupose.geometry import encodings as enc
from imupose.geometry import rotations as rot

from helpers.rotations import angle_deg, assert_rotation

# Rotation vectors with angle below pi - 1e-3 (at pi the axis sign is ambiguous) and above 1e-9.
ROTVEC = arrays(np.float64, 3, elements=st.floats(-1.8, 1.8, allow_nan=False)).filter(
    lambda w: 1e-9 < np.linalg.norm(w) < np.pi - 1e-3)
PROPERTY = settings(max_examples=60, deadline=None, derandomize=True)


@pytest.fixture(autouse=True, scope="module")
def _x64():
    with jax.enable_x64(True):
        yield


@PROPERTY
@given(ROTVEC)
def test_exp_log_round_trip(w):
    R = np.asarray(rot.so3_exp(w))
    assert_rotation(R, atol=1e-12)
    np.testing.assert_allclose(np.asarray(rot.so3_log(R)), w, atol=1e-9)
    np.testing.assert_allclose(np.asarray(rot.geodesic_angle(R, np.eye(3))), np.linalg.norm(w), atol=1e-9)


@PROPERTY
@given(ROTVEC)
def test_quaternion_round_trip_and_sign(w):
    R = np.asarray(rot.so3_exp(w))
    q = np.asarray(rot.matrix_to_quat(R))
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12  # wxyz, canonical sign
    np.testing.assert_allclose(np.asarray(rot.quat_to_matrix(q)), R, atol=1e-12)
    np.testing.assert_allclose(np.asarray(rot.quat_to_matrix(-q)), R, atol=1e-12)  # q and -q: one rotation


@PROPERTY
@given(ROTVEC, ROTVEC)
def test_composition_and_inverse(a, b):
    Ra, Rb = np.asarray(rot.so3_exp(a)), np.asarray(rot.so3_exp(b))
    qa, qb = rot.matrix_to_quat(Ra), rot.matrix_to_quat(Rb)
    np.testing.assert_allclose(np.asarray(rot.quat_to_matrix(rot.quat_mul(qa, qb))), Ra @ Rb, atol=1e-12)
    np.testing.assert_allclose(np.asarray(rot.quat_to_matrix(rot.quat_inv(qa))), Ra.T, atol=1e-12)
    # the geodesic angle is a metric: symmetric and within the triangle inequality through the identity
    d_ab = float(angle_deg(Ra, Rb))
    assert abs(d_ab - float(angle_deg(Rb, Ra))) < 1e-6
    assert d_ab <= float(angle_deg(Ra, np.eye(3))) + float(angle_deg(np.eye(3), Rb)) + 1e-6


@PROPERTY
@given(ROTVEC)
def test_yaw_pitch_roll_round_trip(w):
    R = np.asarray(rot.so3_exp(w))
    ypr = np.asarray(rot.matrix_to_yaw_pitch_roll(R))
    assert abs(ypr[1]) <= np.pi / 2 + 1e-12
    np.testing.assert_allclose(np.asarray(rot.yaw_pitch_roll_to_matrix(ypr)), R, atol=1e-7)


@PROPERTY
@given(ROTVEC, st.sampled_from(["paper6", "zhou6", "rotmat9"]))
def test_lossless_encodings_round_trip(w, kind):
    R = np.asarray(rot.so3_exp(w))
    np.testing.assert_allclose(np.asarray(enc.decode(enc.encode(R, kind), kind)), R, atol=1e-7)
