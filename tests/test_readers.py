"""Device readers on small files the tests write, and on the shared real recordings."""

import pickle
import struct
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imupose.core.errors import InputError
from imupose.io import dip, formats, mvnx, recording, transpose, xsens_mt

from helpers.torch_zip import write_torch_zip


def _rots(*shape, seed=0):
    n = int(np.prod(shape))
    return Rotation.random(n, random_state=seed).as_matrix().reshape(*shape, 3, 3)


def _wxyz(R):
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()[:, [3, 0, 1, 2]].reshape(R.shape[:-2] + (4,))


def _torch_zip(path, arr):
    write_torch_zip(path, np.asarray(arr, np.float32))


# ---------------------------------------------------------------------------------------------- TransPose


def test_transpose_pt_pair(tmp_path):
    ori, acc = _rots(9, 6).astype(np.float32), np.arange(9 * 18, dtype=np.float32).reshape(9, 6, 3)
    _torch_zip(tmp_path / "ori.pt", ori)
    _torch_zip(tmp_path / "acc.pt", acc)
    for p in (tmp_path / "ori.pt", tmp_path / "acc.pt", tmp_path):
        rec = transpose.read_transpose(p)
        np.testing.assert_allclose(rec.ori, ori, atol=1e-6)
        np.testing.assert_array_equal(rec.acc, acc)
        assert rec.calibrated and rec.fps == 60 and rec.acc_frame == "world"
    rec = formats.read_recording(tmp_path / "ori.pt", fps=30)
    assert rec.fps == 30
    _torch_zip(tmp_path / "acc.pt", acc[:5])
    with pytest.raises(InputError, match="frames"):
        transpose.read_transpose(tmp_path / "ori.pt")


def test_transpose_shared(shared_data):
    folder = shared_data / "real-imu" / "transpose_example"
    a = formats.read_recording(folder / "ori.pt", format="transpose")
    b = formats.read_recording(folder / "transpose_example_6imu.npz", format="transpose")
    assert a.ori.shape == (1760, 6, 3, 3) and a.acc.shape == (1760, 6, 3) and a.fps == b.fps == 60
    np.testing.assert_array_equal(a.ori, b.ori)
    np.testing.assert_array_equal(a.acc, b.acc)
    step = np.degrees(np.arccos(np.clip((np.einsum("tsji,tsji->ts", a.ori[1:], a.ori[:-1]) - 1) / 2, -1, 1)))
    assert np.median(step) < 2.0  # smooth 60 Hz motion


# ---------------------------------------------------------------------------------------------- DIP / TotalCapture


def test_dip_pkl(tmp_path):
    t = 20
    ori = _rots(t, 17, seed=1)
    acc = np.random.default_rng(0).normal(size=(t, 17, 3))
    ori[5:8, 7] = np.nan  # a dropout of the left-forearm sensor
    gt = np.zeros((t + 2, 72))
    with open(tmp_path / "s_01_01.pkl", "wb") as f:
        pickle.dump({"imu_ori": ori, "imu_acc": acc, "gt": gt, "imu": np.zeros((t, 17, 12))}, f, protocol=2)
    with pytest.warns(UserWarning) as w:
        rec = formats.read_recording(tmp_path / "s_01_01.pkl")
    msgs = " ".join(str(x.message) for x in w)
    assert "trimmed to the shorter (20)" in msgs and "NaN" in msgs
    idx = list(dip.DIP_SENSORS)
    good = np.ones(t, bool)
    good[5:8] = False
    np.testing.assert_allclose(rec.ori[good], ori[good][:, idx], atol=1e-6)
    np.testing.assert_allclose(rec.ori[5, 0], ori[4, 7], atol=1e-6)  # nearest valid frame
    np.testing.assert_allclose(rec.ori[7, 0], ori[8, 7], atol=1e-6)
    np.testing.assert_allclose(rec.acc, acc[:, idx], atol=1e-6)
    assert rec.gt.shape == (t, 72) and rec.calibrated and rec.source_ids[0] == "imu7"
    with open(tmp_path / "bad.pkl", "wb") as f:
        pickle.dump({"imu_ori": ori[:, :6], "imu_acc": acc[:, :6]}, f)
    with pytest.raises(InputError, match="17"):
        formats.read_recording(tmp_path / "bad.pkl")
    allnan = ori.copy()
    allnan[:, 8] = np.nan
    with open(tmp_path / "nan.pkl", "wb") as f:
        pickle.dump({"imu_ori": allnan, "imu_acc": acc}, f)
    with pytest.raises(InputError, match="no valid frame"):
        formats.read_recording(tmp_path / "nan.pkl")


def test_totalcapture_order_and_trim(tmp_path):
    n = 15
    ours = _rots(n, 6, seed=2)
    tc = ours[:, [2, 3, 0, 1, 4, 5]]  # file order: L lower leg, R lower leg, L forearm, R forearm, head, pelvis
    np.testing.assert_array_equal(tc[:, [dip.TOTALCAPTURE_ORDER.index(s) for s in recording.SENSOR_NAMES]], ours)
    acc = np.random.default_rng(1).normal(size=(n, 6, 3))
    with open(tmp_path / "s1_acting1.pkl", "wb") as f:
        pickle.dump({"ori": tc, "acc": acc[:, [2, 3, 0, 1, 4, 5]], "gt": np.zeros((n - 3, 72))}, f, protocol=2)
    with pytest.warns(UserWarning, match="trimmed to the shorter"):
        rec = formats.read_recording(tmp_path / "s1_acting1.pkl")  # auto: keys say TotalCapture
    assert rec.num_frames == n - 3
    np.testing.assert_allclose(rec.ori, ours[: n - 3], atol=1e-6)
    np.testing.assert_allclose(rec.acc, acc[: n - 3], atol=1e-6)
    assert rec.source_ids == recording.SENSOR_NAMES
    with pytest.warns(UserWarning):
        assert formats.read_recording(tmp_path / "s1_acting1.pkl", format="totalcapture").num_frames == n - 3
    with open(tmp_path / "other.pkl", "wb") as f:
        pickle.dump({"pose": np.zeros(3)}, f)
    with pytest.raises(InputError, match="neither DIP-IMU"):
        formats.read_recording(tmp_path / "other.pkl")
    with open(tmp_path / "list.pkl", "wb") as f:
        pickle.dump([1, 2], f)
    with pytest.raises(InputError, match="dict"):
        formats.read_recording(tmp_path / "list.pkl", format="dip")


# ---------------------------------------------------------------------------------------------- MVNX


def _mvnx_text(seg_labels, sensor_labels, seg_q, sens_q, fps=60):
    segs = "".join(f'<segment label="{s}" id="{i + 1}"/>' for i, s in enumerate(seg_labels))
    sens = "".join(f'<sensor label="{s}"/>' for s in sensor_labels)
    frames = [(f'<frame time="0" type="identity"><orientation>{" ".join(["1 0 0 0"] * len(seg_labels))}'
              f"</orientation></frame>")]
    for k in range(seg_q.shape[0]):
        q1 = " ".join(f"{v:.7f}" for v in seg_q[k].ravel())
        q2 = " ".join(f"{v:.7f}" for v in sens_q[k].ravel())
        fa = " ".join(["0.1 0.2 0.3"] * len(sensor_labels))
        frames.append(f'<frame time="{round(1000 * k / fps)}" index="{k}" type="normal"><orientation>{q1}'
                      f"</orientation><sensorFreeAcceleration>{fa}</sensorFreeAcceleration><sensorMagneticField>"
                      f"{fa}</sensorMagneticField><sensorOrientation>{q2}</sensorOrientation></frame>")
    return (f'<?xml version="1.0"?><mvnx xmlns="http://www.xsens.com/mvn/mvnx" version="4">'
            f'<subject frameRate="{fps}" configuration="Test"><segments>{segs}</segments><sensors>{sens}'
            f'</sensors><frames>{"".join(frames)}</frames></subject></mvnx>')


def test_mvnx_small(tmp_path):
    segs = ["Pelvis", "Head", "LeftForeArm", "RightForeArm", "LeftLowerLeg", "RightLowerLeg"]
    sensors = ["Pelvis", "LeftForeArm", "Head"]
    Rs, Rn = _rots(4, 6, seed=3), _rots(4, 3, seed=4)
    (tmp_path / "a.mvnx").write_text(_mvnx_text(segs, sensors, _wxyz(Rs), _wxyz(Rn)))
    with pytest.warns(UserWarning, match="right_forearm, left_lower_leg, right_lower_leg"):
        rec = formats.read_recording(tmp_path / "a.mvnx")
    P = mvnx.XSENS_TO_SMPL
    assert rec.calibrated and rec.fps == 60 and list(rec.present) == [True, False, False, False, True, True]
    np.testing.assert_allclose(rec.ori[:, 0], P @ Rs[:, 2] @ P.T, atol=1e-5)  # LeftForeArm segment
    np.testing.assert_allclose(rec.ori[:, 1], rec.ori[:, 5], atol=1e-6)  # absent: pelvis stand-in
    np.testing.assert_allclose(rec.acc[:, 0], np.tile(P @ [0.1, 0.2, 0.3], (4, 1)), atol=1e-6)
    np.testing.assert_allclose(rec.timestamps, [0, 0.017, 0.033, 0.05])
    with pytest.warns(UserWarning):
        raw = formats.read_recording(tmp_path / "a.mvnx", source="sensors")
    assert not raw.calibrated and raw.acc_frame == "inertial" and raw.mag is not None
    np.testing.assert_allclose(raw.ori[:, 4], Rn[:, 2], atol=1e-5)  # Head sensor, untouched axes
    with pytest.warns(UserWarning):
        rec = formats.read_recording(tmp_path / "a.mvnx", sensor_map="Head=right_forearm,Pelvis=pelvis",
                                       source="sensors")
    np.testing.assert_allclose(rec.ori[:, 1], Rn[:, 2], atol=1e-5)
    with pytest.raises(InputError, match="not among"):
        formats.read_recording(tmp_path / "a.mvnx", sensor_map="Foo=head")


@pytest.mark.parametrize("text, match", [
    ("<mvnx><subject frameRate='60'><frames/></subject>", "not valid XML"),
    ("<notmvnx/>", "not an MVNX"),
    ("<mvnx><subject frameRate='60'><segments/><frames/></subject></mvnx>", "no frames"),
    ('<!DOCTYPE m [<!ENTITY a "aaaa">]><mvnx>&a;</mvnx>', "entity"),
    ('<?xml version="1.0" encoding="UTF-9"?><mvnx/>', "encoding"),
])
def test_mvnx_errors(tmp_path, text, match):
    (tmp_path / "b.mvnx").write_text(text)
    with pytest.raises(InputError, match=match):
        formats.read_recording(tmp_path / "b.mvnx")


def test_mvnx_shared(shared_data):
    path = shared_data / "real-imu" / "blender_mvnx_upperbody" / "test_mocap.mvnx"
    with pytest.warns(UserWarning, match="UpperBody configuration.*left_lower_leg, right_lower_leg"):
        seg = formats.read_recording(path)
    with pytest.warns(UserWarning):
        raw = formats.read_recording(path, source="sensors")
    assert seg.num_frames == raw.num_frames == 112 and seg.fps == 60
    assert seg.missing == ("left_lower_leg", "right_lower_leg")
    assert seg.source_ids == ("LeftForeArm", "RightForeArm", "", "", "Head", "Pelvis")
    # SMPL frame: pelvis and head are upright (y up).
    for i, limit in ((4, 40), (5, 25)):
        assert np.degrees(np.arccos(seg.ori[:, i, 1, 1])).max() < limit
    # Segment vs sensor orientation of the same body part: a near-constant mounting (right labels, right axes).
    P = mvnx.XSENS_TO_SMPL
    for i in (0, 1, 4, 5):
        seg_xs = P.T @ seg.ori[:, i] @ P
        mount = np.einsum("tji,tjk->tik", seg_xs, raw.ori[:, i])
        mean = Rotation.from_matrix(mount).mean().as_matrix()
        spread = np.degrees(Rotation.from_matrix(np.einsum("ji,tjk->tik", mean, mount)).magnitude())
        assert spread.max() < 3.0, (i, spread.max())


# ---------------------------------------------------------------------------------------------- Xsens MT text


def _mt_file(path, n=50, fps=100.0, counter0=100, quat=True, rate_line=True):
    rng = np.random.default_rng(0)
    cols = ["PacketCounter", "Acc_X", "Acc_Y", "Acc_Z", "Gyr_X", "Gyr_Y", "Gyr_Z"] + (
        ["Quat_q0", "Quat_q1", "Quat_q2", "Quat_q3"] if quat else [])
    R = _rots(n, seed=5)
    rows = []
    for k in range(n):
        row = [counter0 + k, *(R[k].T @ [0, 0, 9.81]), *rng.normal(0, 0.01, 3)]
        rows.append(row + (list(_wxyz(R[k])) if quat else []))
    head = ([f"// Sample rate: {fps:.1f}Hz"] if rate_line else []) + ["// DeviceId: 00B4DEAD"]
    path.write_text("\n".join(head + ["\t".join(cols) + "\t"] + ["\t".join(f"{v:.6f}" for v in r) + "\t"
                                                                  for r in rows]) + "\n")
    return R


def test_xsens_mt_small(tmp_path):
    R1 = _mt_file(tmp_path / "pelvis.txt", counter0=100)
    _mt_file(tmp_path / "LeftForeArm.txt", counter0=95, n=60)
    d = xsens_mt.read_xsens_mt(tmp_path / "pelvis.txt")
    assert d.fps == 100 and d.device_id == "00B4DEAD" and d.acc.shape == (50, 3) and d.mag is None
    with pytest.warns(UserWarning, match="common samples"):
        rec = formats.read_recording(tmp_path, format="xsens")
    assert not rec.calibrated and rec.fps == 100 and rec.acc_frame == "sensor"
    assert list(rec.present) == [True, False, False, False, False, True]
    assert rec.num_frames == 50  # aligned on the packet counter: 100..149 in both
    np.testing.assert_allclose(rec.ori[:, 5], R1, atol=1e-5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = formats.read_recording(f"{tmp_path / 'pelvis.txt'},{tmp_path / 'LeftForeArm.txt'}",
                                       sensor_map="pelvis=head")
    assert list(rec.present) == [False, False, False, False, True, False]


def test_xsens_mt_errors(tmp_path):
    (tmp_path / "a.txt").write_text("// Sample rate: 100Hz\nAcc_X\tAcc_Y\tAcc_Z\tGyr_X\tGyr_Y\tGyr_Z\n1\t2\n")
    with pytest.raises(InputError, match="columns"):
        xsens_mt.read_xsens_mt(tmp_path / "a.txt")
    (tmp_path / "b.txt").write_text("// only comments\n")
    with pytest.raises(InputError, match="no header"):
        xsens_mt.read_xsens_mt(tmp_path / "b.txt")
    (tmp_path / "c.txt").write_text("Counter\tFoo\n1\t2\n")
    with pytest.raises(InputError, match="Acc_X"):
        xsens_mt.read_xsens_mt(tmp_path / "c.txt")
    _mt_file(tmp_path / "walk_shank.txt")
    with pytest.raises(InputError, match="sensor-map"):
        formats.read_recording(tmp_path / "walk_shank.txt")
    _mt_file(tmp_path / "pelvis.txt", rate_line=False)
    with pytest.raises(InputError, match="Sample rate"):
        formats.read_recording(tmp_path / "pelvis.txt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert formats.read_recording(tmp_path / "pelvis.txt", fps=50).fps == 50


def test_xsens_mt_shared(shared_data):
    pytest.importorskip("vqf")
    folder = shared_data / "real-imu" / "skinematics_xsens_walk"
    d = xsens_mt.read_xsens_mt(folder / "walking_xsens_lowerLeg.txt")
    assert d.fps == 120 and d.acc.shape == (3511, 3) and d.mag.shape == (3511, 3) and d.quat is None
    assert abs(np.median(np.linalg.norm(d.acc, axis=1)) - 9.81) < 0.5
    with pytest.warns(UserWarning, match="no sensor for"):
        rec = formats.read_recording(folder, sensor_map="walking_xsens_lowerLeg=right_lower_leg,"
                                                          "walking_xsens_upperLeg=pelvis")
    assert rec.num_frames == 3511 and rec.fps == 120 and not rec.calibrated
    assert list(rec.present) == [False, False, False, True, False, True]
    assert rec.gyro is not None and rec.mag is not None


def _py2_array(a) -> bytes:
    """An ndarray as Python 2 + numpy 1 pickle it (numpy.core names, data as a py2 str): DIP's real files."""
    a = np.ascontiguousarray(a, "<f8")
    shape = b"(" + b"".join(b"K" + bytes([s]) for s in a.shape) + b"t"
    raw = a.tobytes()
    return (b"cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85U\x01b\x87R(K\x01" + shape
            + b"cnumpy\ndtype\nU\x02f8K\x00K\x01\x87R(K\x03U\x01<NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89T"
            + struct.pack("<i", len(raw)) + raw + b"tb")


def test_dip_python2_pickle(tmp_path):
    ori, acc = _rots(3, 17, seed=7), np.random.default_rng(2).normal(size=(3, 17, 3))
    data = (b"\x80\x02}(U\x07imu_ori" + _py2_array(ori) + b"U\x07imu_acc" + _py2_array(acc) + b"U\x02gt"
            + _py2_array(np.zeros((3, 72))) + b"u.")
    (tmp_path / "py2.pkl").write_bytes(data)
    rec = formats.read_recording(tmp_path / "py2.pkl", format="dip")
    np.testing.assert_allclose(rec.ori, ori[:, list(dip.DIP_SENSORS)], atol=1e-6)
    np.testing.assert_allclose(rec.acc, acc[:, list(dip.DIP_SENSORS)], atol=1e-6)
