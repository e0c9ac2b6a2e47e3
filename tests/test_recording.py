"""Recording validation, the plain npz/CSV layouts, format dispatch and sensor maps."""

import json
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imupose.io import sensormap
from imupose.core.errors import InputError
from imupose.io import formats, recording
from imupose.io.recording import Recording


def _rots(t, seed=0):
    return Rotation.random(t * 6, random_state=seed).as_matrix().reshape(t, 6, 3, 3).astype(np.float32)


def test_valid_recording_and_helpers():
    rec = Recording(ori=_rots(10), fps=60, acc=np.zeros((10, 6, 3)), name="r")
    assert rec.num_frames == 10 and rec.ori.dtype == np.float32 and rec.present.all()
    assert rec.sensor_names == recording.SENSOR_NAMES and rec.missing == ()
    np.testing.assert_allclose(rec.times()[:2], [0, 1 / 60])
    part = rec.slice(2, 5)
    assert part.num_frames == 3 and part.acc.shape == (3, 6, 3)


@pytest.mark.parametrize("change, match", [
    ({"ori": np.zeros((5, 5, 3, 3))}, r"\(T, 6, 3, 3\)"),
    ({"ori": np.zeros((0, 6, 3, 3))}, "no frames"),
    ({"acc": np.zeros((5, 6, 2))}, "acc must be"),
    ({"gyro": np.zeros((4, 6, 3))}, "gyro must be"),
    ({"fps": 0}, "frame rate"),
    ({"fps": float("nan")}, "frame rate"),
    ({"timestamps": np.array([0, 1, 1, 2, 3.0])}, "strictly increasing"),
    ({"sensor_names": ("a", "b", "c", "d", "e", "f")}, "sensors must be"),
    ({"present": np.zeros(6, bool)}, "none of the six"),
    ({"acc_frame": "body"}, "acc_frame"),
    ({"gt": np.zeros((5, 71))}, "ground truth"),
])
def test_invalid_recordings(change, match):
    kw = {"ori": _rots(5), "fps": 60.0, "name": "bad.npz"}
    kw.update(change)
    with pytest.raises(InputError, match=match):
        Recording(**kw)


def test_nan_inf_rejected():
    ori = _rots(5)
    ori[3, 2, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN or inf in 1 frame.*frame 3"):
        Recording(ori=ori, fps=60)
    acc = np.zeros((5, 6, 3))
    acc[1, 0, 0] = np.inf
    with pytest.raises(InputError, match="acc contain NaN or inf"):
        Recording(ori=_rots(5), fps=60, acc=acc)


def test_orthonormality_tolerance():
    ori = _rots(4).astype(np.float64)
    slightly = ori * (1 + 1e-3)  # within tolerance: fixed with a warning
    with pytest.warns(UserWarning, match="re-orthonormalised"):
        rec = Recording(ori=slightly, fps=30)
    np.testing.assert_allclose(rec.ori, ori, atol=1e-5)
    with pytest.raises(InputError, match="not a rotation matrix"):
        Recording(ori=ori * 1.2, fps=30)
    refl = ori.copy()
    refl[0, 0] *= -1
    with pytest.raises(InputError, match="reflections"):
        Recording(ori=refl, fps=30)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Recording(ori=ori + 1e-6, fps=30)  # round-off: silently accepted


def test_quaternion_norms():
    q = Rotation.random(12, random_state=1).as_quat()[:, [3, 0, 1, 2]]  # wxyz
    R = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(recording.quats_to_matrices(q, "q"), R, atol=1e-12)
    with pytest.warns(UserWarning, match="normalised"):
        np.testing.assert_allclose(recording.quats_to_matrices(q * 1.01, "q"), R, atol=1e-12)
    for bad in (q * 1.5, np.zeros_like(q)):
        with pytest.raises(InputError, match="norm"):
            recording.quats_to_matrices(bad, "q")
    with pytest.raises(InputError, match="wxyz"):
        recording.quats_to_matrices(q[:, :3], "q")


def test_npz_round_trip_and_defaults(tmp_path):
    rec = Recording(ori=_rots(7), fps=100, acc=np.ones((7, 6, 3)), gyro=np.zeros((7, 6, 3)), calibrated=False,
                    acc_frame="sensor")
    recording.write_npz(tmp_path / "r.npz", rec)
    back = formats.read_recording(tmp_path / "r.npz")
    np.testing.assert_array_equal(back.ori, rec.ori)
    assert back.fps == 100 and not back.calibrated and back.acc_frame == "sensor" and back.mag is None
    q = Rotation.from_matrix(_rots(3).reshape(-1, 3, 3)).as_quat()[:, [3, 0, 1, 2]].reshape(3, 6, 4)
    np.savez(tmp_path / "q.npz", quat=q, timestamps=np.array([0.0, 0.02, 0.04]))
    back = formats.read_recording(tmp_path / "q.npz")
    assert back.calibrated and back.fps == pytest.approx(50)
    np.savez(tmp_path / "none.npz", acc=np.zeros((3, 6, 3)))
    with pytest.raises(InputError, match="'ori'"):
        formats.read_recording(tmp_path / "none.npz")
    np.savez(tmp_path / "norate.npz", ori=_rots(3))
    with pytest.raises(InputError, match="frame rate"):
        formats.read_recording(tmp_path / "norate.npz")
    np.savez(tmp_path / "obj.npz", ori=np.array([{"a": 1}], dtype=object))
    with pytest.raises(InputError, match="not a plain npz"):
        formats.read_recording(tmp_path / "obj.npz")


def test_csv_round_trip_and_quaternion_columns(tmp_path):
    rec = Recording(ori=_rots(6), fps=50, acc=np.random.default_rng(0).normal(size=(6, 6, 3)))
    recording.write_csv(tmp_path / "r.csv", rec)
    back = formats.read_recording(tmp_path / "r.csv")
    np.testing.assert_allclose(back.ori, rec.ori, atol=1e-6)
    np.testing.assert_allclose(back.acc, rec.acc, atol=1e-6)
    assert back.fps == pytest.approx(50) and back.calibrated
    R = _rots(4)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()[:, [3, 0, 1, 2]].reshape(4, 6, 4)
    header = [f"{s}_q{c}" for s in recording.SENSOR_NAMES for c in "wxyz"]
    lines = ["# fps=30, calibrated=false", ",".join(header)] + [",".join(f"{v:.9f}" for v in row.ravel())
                                                               for row in q]
    (tmp_path / "q.csv").write_text("\n".join(lines) + "\n")
    back = formats.read_recording(tmp_path / "q.csv")
    assert back.fps == 30 and not back.calibrated
    np.testing.assert_allclose(back.ori, R, atol=1e-6)


@pytest.mark.parametrize("text, match", [
    ("", "empty file"),
    ("time,a\n", "no orientation columns|no data rows"),
    ("# fps=30\nleft_forearm_qw\n1\n", "incomplete columns"),
    ("# fps=30\nx,y\n1,2\n3\n", "columns"),
    ("# fps=30\nx,y\n1,zz\n", "non-numeric"),
])
def test_csv_errors(tmp_path, text, match):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(InputError, match=match):
        formats.read_recording(tmp_path / "bad.csv")


def test_dispatch_errors(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        formats.read_recording(tmp_path / "missing.npz")
    (tmp_path / "x.weird").write_text("1")
    with pytest.raises(InputError, match="cannot tell the format"):
        formats.read_recording(tmp_path / "x.weird")
    with pytest.raises(InputError, match="unknown format"):
        formats.read_recording(tmp_path / "x.weird", format="bvh")
    (tmp_path / "garbage.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="npz"):
        formats.read_recording(tmp_path / "garbage.npz")


def test_sensor_map_text_and_json(tmp_path):
    m = sensormap.parse_sensor_map("00B4A=left_forearm, right_forearm=00b4b ,C=LeftLowerLeg,root=D")
    assert m == {"00b4a": "left_forearm", "00b4b": "right_forearm", "c": "left_lower_leg", "d": "pelvis"}
    (tmp_path / "m.json").write_text(json.dumps({"S1": "head", "S2": "r_lowleg"}))
    assert sensormap.parse_sensor_map(str(tmp_path / "m.json")) == {"s1": "head", "s2": "right_lower_leg"}
    assert sensormap.assign(["x", "S2", "S1"], {"s1": "head", "s2": "right_lower_leg"}) == \
        [None, None, None, 1, 2, None]
    assert sensormap.assign(["Pelvis", "T8", "LeftForeArm"]) == [2, None, None, None, None, 0]
    for bad, match in [("a=b", "neither"), ("a", "DEVICE=POSITION"), ("a=head,b=head", "assigned twice"),
                       ("a=head,a=pelvis", "mapped twice"), (str(tmp_path / "nope.json"), "not found")]:
        with pytest.raises(InputError, match=match):
            sensormap.parse_sensor_map(bad)
    with pytest.raises(InputError, match="not among"):
        sensormap.assign(["x"], {"y": "head"})


def test_corrupt_npz_is_an_input_error(tmp_path):
    recording.write_npz(tmp_path / "r.npz", Recording(ori=_rots(4), fps=60))
    data = bytearray((tmp_path / "r.npz").read_bytes())
    data[len(data) // 3] ^= 0xFF  # CRC mismatch inside an entry
    (tmp_path / "crc.npz").write_bytes(bytes(data))
    (tmp_path / "cut.npz").write_bytes(bytes(data[: len(data) // 2]))
    for name in ("crc.npz", "cut.npz"):
        with pytest.raises(InputError, match="npz"):
            formats.read_recording(tmp_path / name)
