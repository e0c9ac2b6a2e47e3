"""VQF sensor fusion: gravity/pitch agree with the accelerometer at rest on the raw Xsens walking data."""

import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imupose.io import fusion
from imupose.core.errors import InputError
from imupose.io import formats, recording, xsens_mt


def test_missing_vqf_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "vqf", None)  # makes `import vqf` raise ImportError
    with pytest.raises(InputError, match=r"pip install 'imupose\[fusion\]'"):
        fusion.fuse(np.zeros((5, 3)) + [0, 0, 9.81], np.zeros((5, 3)), fps=100)


def test_argument_errors():
    acc, gyr = np.tile([0, 0, 9.81], (10, 1)), np.zeros((10, 3))
    with pytest.raises(InputError, match="mode"):
        fusion.fuse(acc, gyr, fps=100, mode="12d")
    with pytest.raises(InputError, match="gyro must be"):
        fusion.fuse(acc, gyr[:5], fps=100)
    with pytest.raises(InputError, match="magnetometer"):
        fusion.fuse(acc, gyr, fps=100, mode="9d")
    with pytest.raises(InputError, match="fps"):
        fusion.fuse(acc, gyr, fps=0)
    bad = acc.copy()
    bad[3, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        fusion.fuse(bad, gyr, fps=100)
    assert fusion.recommended_model("6d") == "pitchroll3" and fusion.recommended_model("9d") == "paper6"


def test_static_tilt_recovered():
    pytest.importorskip("vqf")
    R = Rotation.from_euler("XY", [20, -35], degrees=True).as_matrix()  # tilted, heading irrelevant
    n = 400
    acc = np.tile(R.T @ [0, 0, 9.81], (n, 1)) + np.random.default_rng(0).normal(0, 0.02, (n, 3))
    est = fusion.fuse(acc, np.zeros((n, 3)), fps=100.0, mode="6d")
    up_true, up_est = R.T @ [0, 0, 1], est[-1].T @ [0, 0, 1]
    assert np.degrees(np.arccos(np.clip(up_true @ up_est, -1, 1))) < 1.0


def _rest(d):
    return (np.linalg.norm(d.gyr, axis=1) < 0.3) & (np.abs(np.linalg.norm(d.acc, axis=1) - 9.81) < 0.4)


@pytest.mark.parametrize("name", ["walking_xsens_lowerLeg.txt", "walking_xsens_upperLeg.txt"])
@pytest.mark.parametrize("mode", ["9d", "6d"])
def test_xsens_walk_gravity_and_pitch(shared_data, name, mode):
    pytest.importorskip("vqf")
    d = xsens_mt.read_xsens_mt(shared_data / "real-imu" / "skinematics_xsens_walk" / name)
    R = fusion.fuse(d.acc, d.gyr, d.mag, fps=d.fps, mode=mode)
    assert R.shape == (3511, 3, 3) and np.all(np.isfinite(R))
    rest = _rest(d)
    assert rest.sum() > 200
    a = d.acc[rest] / np.linalg.norm(d.acc[rest], axis=1, keepdims=True)
    up_S = R[rest, 2, :]  # earth z (up) in sensor axes
    tilt_err = np.degrees(np.arccos(np.clip(np.sum(a * up_S, axis=1), -1, 1)))
    assert np.median(tilt_err) < 2.0 and np.percentile(tilt_err, 90) < 5.0
    pitch_fused = np.degrees(np.arcsin(np.clip(-R[rest, 2, 0], -1, 1)))  # ZYX pitch of R_earth_sensor
    pitch_acc = np.degrees(np.arcsin(np.clip(-a[:, 0], -1, 1)))  # accelerometer-only estimate
    assert np.median(np.abs(pitch_fused - pitch_acc)) < 2.0
    if mode == "9d":  # ENU: the horizontal magnetic field points north (+y)
        m = np.einsum("tij,tj->ti", R[rest], d.mag[rest])
        heading = np.degrees(np.arctan2(m[:, 0], m[:, 1]))
        assert np.median(np.abs(heading)) < 5.0


def test_fuse_recording_6d_recommends_pitchroll3(shared_data):
    pytest.importorskip("vqf")
    folder = shared_data / "real-imu" / "skinematics_xsens_walk"
    with pytest.warns(UserWarning):
        rec = formats.read_recording(folder / "walking_xsens_lowerLeg.txt",
                                       sensor_map="walking_xsens_lowerLeg=pelvis", fusion="9d")
    six = recording.Recording(**{**rec.__dict__, "mag": None})
    with pytest.warns(UserWarning, match="pitchroll3"):
        out = fusion.fuse_recording(six)
    assert not out.calibrated and np.all(np.isfinite(out.ori))
    # 6D and 9D agree on tilt (they differ in heading only).
    up6, up9 = out.ori[:, 5, 2, :], rec.ori[:, 5, 2, :]
    assert np.median(np.degrees(np.arccos(np.clip(np.sum(up6 * up9, 1), -1, 1)))) < 2.0
