"""Eq. 2 calibration: recover clean segment orientations from synthetic sensors with unknown mountings."""

import json
import math
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imupose.io import sensor_calibration as calibration
from imupose.apps import cli
from imupose.geometry import encodings, rotations
from imupose.simulation import sensors, synth
from imupose.core.errors import InputError
from imupose.io import formats, recording
from imupose.io.recording import Recording

FPS = 60.0
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # R_W_I for a Z-up inertial frame: e_z -> e_y


def _static_then_motion(pose: str, seed: int = 3, seconds: float = 2.5):
    """1.25 s of the calibration pose (facing +Z), then procedural motion; world-frame sensors."""
    m = synth.generate(seed, "mixed", seconds, FPS)
    n = int(1.25 * FPS)
    static = np.tile(np.eye(3, dtype=np.float32), (n, 24, 1, 1))
    if pose == "ipose":
        static[:, 16] = np.asarray(rotations.rot_z(np.float32(-math.pi / 2)))
        static[:, 17] = np.asarray(rotations.rot_z(np.float32(math.pi / 2)))
    sd = sensors.synthesize(np.concatenate([static, np.asarray(m.rot)]), FPS)
    return np.asarray(sd.ori, np.float64), np.asarray(sd.acc, np.float64)


@pytest.fixture(scope="module")
def ipose_motion():
    return _static_then_motion("ipose")


def _raw(R_W_B, acc_W, seed, per_sensor_heading=False):
    """Raw sensors: random subject heading, random mountings (root: tilt only), Z-up inertial frames."""
    rng = np.random.default_rng(seed)
    Y0 = Rotation.from_euler("y", rng.uniform(-np.pi, np.pi)).as_matrix()
    mount = Rotation.random(6, random_state=seed).as_matrix()
    mount[5] = Rotation.from_euler("XZ", rng.uniform(-0.5, 0.5, 2)).as_matrix()  # +z still points forward
    psi = rng.uniform(-np.pi, np.pi, 6) if per_sensor_heading else np.full(6, rng.uniform(-np.pi, np.pi))
    R_W_I = np.stack([Rotation.from_euler("y", p).as_matrix() @ Z_UP_TO_Y_UP for p in psi])
    R_W_S = np.einsum("ij,tsjk,skl->tsil", Y0, R_W_B, mount)
    ori = np.einsum("sji,tsjk->tsik", R_W_I, R_W_S)
    f_S = np.einsum("tsji,tsj->tsi", R_W_S, np.einsum("ij,tsj->tsi", Y0, acc_W))  # specific force, sensor axes
    rec = Recording(ori=ori, fps=FPS, acc=f_S, calibrated=False, acc_frame="sensor", name="synthetic")
    return rec, R_W_I, mount


def _deg(a, b):
    return np.degrees(np.asarray(rotations.geodesic_angle(np.float32(a), np.float32(b))))


def _root_relative(R):
    return np.asarray(encodings.root_relative(np.asarray(R, np.float32)))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_shared_frame_recovers_clean_inputs(ipose_motion, seed):
    R_W_B, acc_W = ipose_motion
    rec, _, mount = _raw(R_W_B, acc_W, seed)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean static pose: no residual warnings
        calib = calibration.calibrate(rec, "ipose", seconds=1.0)
    assert calib.frames == "shared" and np.allclose(calib.up, [0, 0, 1], atol=1e-4)
    assert np.all(calib.residual_deg < 0.01) and np.all(calib.gravity_deg < 0.01)
    np.testing.assert_allclose(calib.R_B_S, mount, atol=1e-4)
    out = calibration.apply(calib, rec)
    assert out.calibrated and out.acc_frame == "world"
    assert _deg(_root_relative(out.ori), _root_relative(R_W_B)).max() < 1.0
    # The body frame T faces +Z in the calibration pose, as the clean motion does: absolute orientations match too.
    assert _deg(out.ori, R_W_B).max() < 1.0
    free = acc_W - [0.0, 9.81, 0.0]
    assert np.abs(out.acc - free).max() < 0.05


def test_noisy_sensors_within_a_degree(ipose_motion):
    R_W_B, acc_W = ipose_motion
    rec, _, _ = _raw(R_W_B, acc_W, 2)
    noise = Rotation.from_rotvec(np.random.default_rng(0).normal(0, np.radians(0.15), (rec.num_frames * 6, 3)))
    noisy = np.einsum("tsij,tsjk->tsik", rec.ori, noise.as_matrix().reshape(-1, 6, 3, 3))
    rec = recording.Recording(**{**rec.__dict__, "ori": noisy})
    out = calibration.apply(calibration.calibrate(rec), rec)
    err = _deg(_root_relative(out.ori), _root_relative(R_W_B))
    assert np.median(err) < 1.0 and np.percentile(err, 95) < 1.5


def test_per_sensor_headings_need_the_alignment_step(ipose_motion):
    R_W_B, acc_W = ipose_motion
    rec, R_W_I, _ = _raw(R_W_B, acc_W, 4, per_sensor_heading=True)
    # Alignment: all six sensors held in one orientation R_W_box before mounting (e.g. in a box).
    R_box = Rotation.from_euler("y", 0.3).as_matrix()  # the box's heading defines G
    align = np.einsum("sji,jk->sik", R_W_I, np.tile(R_box, (1, 1)))  # R_Ii_Si = R_W_Ii^T R_W_box
    calib = calibration.calibrate(rec, alignment=align, alignment_pose=np.eye(3))
    assert calib.frames == "alignment"
    out = calibration.apply(calib, rec)
    assert _deg(_root_relative(out.ori), _root_relative(R_W_B)).max() < 1.0
    assert _deg(out.ori, R_W_B).max() < 1.0
    # Without it, a heading offset looks exactly like a mounting yaw in the static pose (identical residuals,
    # gravity still vertical) but the limbs go wrong as soon as they move: not identifiable from one pose.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        naive = calibration.calibrate(rec)
    assert np.all(naive.residual_deg < 0.01) and np.all(naive.gravity_deg < 0.01)
    assert _deg(_root_relative(calibration.apply(naive, rec).ori), _root_relative(R_W_B)).max() > 5.0


def test_tpose():
    R_W_B, acc_W = _static_then_motion("tpose")  # same shapes as the I-pose fixture: no recompilation
    rec, _, _ = _raw(R_W_B, acc_W, 5)
    calib = calibration.calibrate(rec, pose="tpose", seconds=1.0)
    assert _deg(_root_relative(calibration.apply(calib, rec).ori), _root_relative(R_W_B)).max() < 1.0
    np.testing.assert_allclose(calibration.reference_pose("tpose"), np.tile(np.eye(3), (6, 1, 1)))
    ref = calibration.reference_pose("ipose")
    np.testing.assert_allclose(ref[0] @ [1, 0, 0], [0, -1, 0], atol=1e-6)  # left arm hangs down
    np.testing.assert_allclose(ref[1] @ [-1, 0, 0], [0, -1, 0], atol=1e-6)


def test_moving_calibration_warns(ipose_motion):
    R_W_B, acc_W = ipose_motion
    rec, _, _ = _raw(R_W_B, acc_W, 0)
    with pytest.warns(UserWarning, match="moved by"):
        calib = calibration.calibrate(rec, seconds=2.5)
    assert calib.residual_deg.max() > calibration.RESIDUAL_WARN_DEG
    assert "!" in calibration.format_report(calib)


def test_json_round_trip_and_errors(ipose_motion, tmp_path):
    R_W_B, acc_W = ipose_motion
    rec, _, _ = _raw(R_W_B, acc_W, 1)
    calib = calibration.calibrate(rec)
    calib.save(tmp_path / "c.json")
    back = calibration.SensorCalibration.load(tmp_path / "c.json")
    np.testing.assert_allclose(back.R_B_S, calib.R_B_S, atol=1e-7)
    np.testing.assert_allclose(calibration.apply(back, rec).ori, calibration.apply(calib, rec).ori, atol=1e-5)
    d = json.loads((tmp_path / "c.json").read_text())
    assert d["pose"] == "ipose" and len(d["R_B_S"]) == 6
    for bad, match in [("{", "not a calibration JSON"), ('{"format": "x"}', "not an imupose calibration"),
                       (json.dumps({**d, "version": 99}), "version"),
                       (json.dumps({**d, "R_B_S": d["R_B_S"][:5]}), "6 rotation matrices"),
                       (json.dumps({k: v for k, v in d.items() if k != "R_T_I"}), "malformed")]:
        (tmp_path / "bad.json").write_text(bad)
        with pytest.raises(InputError, match=match):
            calibration.SensorCalibration.load(tmp_path / "bad.json")
    with pytest.raises(InputError, match="not found"):
        calibration.SensorCalibration.load(tmp_path / "missing.json")


def test_argument_errors(ipose_motion):
    R_W_B, acc_W = ipose_motion
    rec, _, mount = _raw(R_W_B, acc_W, 0)
    out = calibration.apply(calibration.calibrate(rec), rec)
    with pytest.raises(InputError, match="already calibrated"):
        calibration.apply(calibration.calibrate(rec), out)
    with pytest.raises(InputError, match="already holds calibrated"):
        calibration.calibrate(out)
    with pytest.raises(InputError, match="pose"):
        calibration.calibrate(rec, pose="apose")
    with pytest.raises(InputError, match="longer than the recording"):
        calibration.calibrate(rec, seconds=100)
    with pytest.raises(InputError, match="seconds"):
        calibration.calibrate(rec, seconds=0)
    no_root = recording.Recording(**{**rec.__dict__, "present": np.array([1, 1, 1, 1, 1, 0], bool)})
    with pytest.raises(InputError, match="root"):
        calibration.calibrate(no_root)
    with pytest.raises(InputError, match="nearly vertical"):
        calibration.calibrate(rec, root_forward=mount[5].T @ [0, 1, 0])  # the root sensor axis along its up


def test_cli_calibrate(ipose_motion, tmp_path, capsys):
    R_W_B, acc_W = ipose_motion
    rec, _, _ = _raw(R_W_B, acc_W, 0)
    recording.write_npz(tmp_path / "raw.npz", rec)
    assert cli.main(["calibrate", "--input", str(tmp_path / "raw.npz"), "--out", str(tmp_path / "c.json")]) == 0
    assert "residual" in capsys.readouterr().out
    calib = calibration.SensorCalibration.load(tmp_path / "c.json")
    back = formats.read_recording(tmp_path / "raw.npz")
    assert _deg(_root_relative(calibration.apply(calib, back).ori), _root_relative(R_W_B)).max() < 1.0
    code = cli.main(["calibrate", "--input", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "d.json")])
    assert code == 2 and "file not found" in capsys.readouterr().err
    assert not (tmp_path / "d.json").exists()


def test_shared_mvnx_calibrates(shared_data, tmp_path):
    path = shared_data / "real-imu" / "blender_mvnx_upperbody" / "test_mocap.mvnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the take does not start in an I-pose: residual warnings expected
        calib = calibration.run_calibrate(input=str(path), format="auto", out=str(tmp_path / "m.json"),
                                          pose="ipose", seconds=0.5, sensor_map=None)
        raw = formats.read_recording(path, source="sensors")
    assert list(calib.present) == [True, True, False, False, True, True]
    assert np.all(np.isfinite(calib.residual_deg[calib.present]))
    out = calibration.apply(calib, raw)
    assert out.calibrated and np.all(np.isfinite(out.ori))
    np.testing.assert_allclose(out.ori[:, 2], out.ori[:, 5], atol=1e-5)  # absent legs: pelvis stand-in
