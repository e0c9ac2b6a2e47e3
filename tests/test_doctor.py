"""`imupose doctor`: nothing wrong on the real TransPose recording; on copies corrupted in each known way it names
the corruption and the fix (or says "cannot tell" where the cues cannot), and the named fix restores the clean
result."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from imupose.apps import doctor
from imupose.core.errors import InputError
from imupose.geometry import rotations_np
from imupose.io import conventions, formats, recording


@pytest.fixture(scope="module")
def clean(shared_data):
    path = shared_data / "real-imu" / "transpose_example" / "ori.pt"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return path, formats.read_recording(path)


def _npz(tmp_path, rec, name, quat_xyzw=False):
    """The recording as a plain npz; quat_xyzw: its orientations as quaternions stored x, y, z, w."""
    p = tmp_path / f"{name}.npz"
    arrays = {"fps": rec.fps, "acc": rec.acc, "acc_frame": rec.acc_frame}
    if quat_xyzw:
        arrays["quat"] = np.roll(rotations_np.matrix_to_quat(rec.ori), -1, axis=-1)  # the exporter's bug
    else:
        arrays["ori"] = rec.ori
    np.savez(p, **arrays)
    return p


M = np.diag([-1.0, 1, 1])
ZUP = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # Y-up world -> Z-up world (y -> z, z -> -y)


def _swap(rec, a, b):
    o = list(range(6))
    o[a], o[b] = b, a
    return dataclasses.replace(rec, ori=rec.ori[:, o], acc=rec.acc[:, o])


def _held(rec):
    ori, acc = rec.ori.copy(), rec.acc.copy()
    ori[600:630], acc[600:630] = ori[599], acc[599]  # 0.5 s at 60 Hz held by the driver
    return dataclasses.replace(rec, ori=ori, acc=acc)


# Each corruption written here (not with the doctor's fix code), what the doctor must say, and the fix to apply.
CORRUPTIONS = {
    "xyzw": (None, "orientation", ["xyzw"], False, "xyzw"),
    "transposed": (lambda r: dataclasses.replace(r, ori=np.swapaxes(r.ori, -1, -2)), "orientation", ["transpose"],
                   False, "transpose"),
    "z_up": (lambda r: dataclasses.replace(r, ori=np.einsum("ij,tsjk->tsik", ZUP, r.ori),
                                           acc=np.einsum("ij,tsj->tsi", ZUP, r.acc)), "orientation", ["up+z"],
             False, "up+z"),
    # a left-handed world: R -> M R M, acc -> M acc. Physics is mirror-symmetric, so this looks like swapped
    # forearms (the lower legs do not show their side): "cannot tell", both named
    "left_handed": (lambda r: dataclasses.replace(r, ori=np.einsum("ij,tsjk,kl->tsil", M, r.ori, M),
                                                  acc=np.einsum("ij,tsj->tsi", M, r.acc)), "orientation",
                    ["mirror-x", "swap-forearms"], True, "mirror-x"),
    "wrists_swapped": (lambda r: _swap(r, 0, 1), "orientation", ["mirror-x", "swap-forearms"], True,
                       "swap-forearms"),
    "head_pelvis_swapped": (lambda r: _swap(r, 4, 5), "orientation", ["swap-head-pelvis"], False,
                            "swap-head-pelvis"),
    "acc_in_g": (lambda r: dataclasses.replace(r, acc=r.acc / 9.81), "accelerations", ["acc-g"], False, "acc-g"),
    "dropout_0.5s": (_held, "dropouts", ["interpolate-held"], False, "interpolate-held"),
}


def _run(path, *args, capsys):
    status = doctor.run_doctor(path, checkpoint=None, fixes=args)
    return status, capsys.readouterr().out


def test_clean_recording_reports_nothing_wrong(clean):
    _path, rec = clean
    findings = conventions.examine(rec)
    assert not [f for f in findings if f.problem], [f.message for f in findings if f.problem]
    up = conventions.up_axes(rec.ori)
    assert up.shape == (rec.num_frames, 2, 3) and np.allclose(up[:, 0], rec.ori[:, 5, :, 1])  # pelvis, then head
    checks = {f.check for f in findings}
    assert {"timing", "dropouts", "orientation", "accelerations", "heading", "start_pose"} <= checks


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_corruption_named_and_fix_restores_clean(clean, tmp_path, name, capsys):
    _path, rec = clean
    make, check, fixes, cannot_tell, apply = CORRUPTIONS[name]
    path = _npz(tmp_path, rec, name, quat_xyzw=True) if make is None else _npz(tmp_path, make(rec), name)
    status, text = _run(path, capsys=capsys)
    assert status == doctor.EXIT_PROBLEMS, text
    problems = [f for f in conventions.examine(formats.read_recording(path)) if f.problem]
    assert [f.check for f in problems] == [check], [f.message for f in problems]
    assert sorted(problems[0].fixes) == sorted(fixes) and problems[0].cannot_tell == cannot_tell
    assert ("CANNOT TELL" in text) == cannot_tell and f"--fix {apply}" in text
    for named in problems[0].fixes:  # every named fix applies (the model evidence applies each)
        assert conventions.apply_fix(formats.read_recording(path), named).num_frames == rec.num_frames
    status, text = _run(path, apply, capsys=capsys)
    assert status == doctor.EXIT_OK and "nothing wrong found" in text, text


def test_fix_round_trip_restores_the_arrays(clean):
    _path, rec = clean
    back = conventions.apply_fix(CORRUPTIONS["transposed"][0](rec), "transpose")
    np.testing.assert_allclose(back.ori, rec.ori, atol=1e-6)
    back = conventions.apply_fix(CORRUPTIONS["z_up"][0](rec), "up+z")
    np.testing.assert_allclose(back.ori, rec.ori, atol=1e-5)
    np.testing.assert_allclose(back.acc, rec.acc, atol=1e-4)


def test_timestamp_gap_and_held_frames_are_found():
    T = 240
    ori = np.broadcast_to(np.eye(3, dtype=np.float32), (T, 6, 3, 3)).copy()
    ts = np.arange(T) / 60.0
    ts[120:] += 0.5  # half a second missing
    rec = recording.Recording(ori=ori, fps=60.0, timestamps=ts)
    f = {x.check: x for x in conventions.timing(rec)}
    assert f["timing"].problem and "0.517 s" in f["timing"].message
    assert f["dropouts"].problem  # a recording that never changes is held throughout


def test_write_fixed_and_json(clean, tmp_path, capsys):
    _path, rec = clean
    bad = _npz(tmp_path, CORRUPTIONS["acc_in_g"][0](rec), "g")
    fixed = tmp_path / "fixed.npz"
    assert doctor.run_doctor(bad, checkpoint=None, fixes=["acc-g"], write_fixed=fixed, json_out=True) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["status"] == 0 and report["fixes_applied"] == ["acc-g"]
    np.testing.assert_allclose(formats.read_recording(fixed).acc, rec.acc, rtol=1e-5, atol=1e-5)
    with pytest.raises(InputError, match="unknown fix"):
        doctor.run_doctor(bad, checkpoint=None, fixes=["nope"])


@pytest.mark.slow
def test_cli_exit_status_and_model_evidence(clean, tmp_path):
    path, rec = clean
    run = [sys.executable, "-m", "imupose", "doctor"]
    r = subprocess.run(run + [str(path)], check=False, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "nothing wrong found" in r.stdout and "input distance: median" in r.stdout
    bad = _npz(tmp_path, CORRUPTIONS["head_pelvis_swapped"][0](rec), "hp")
    r = subprocess.run(run + [str(bad)], check=False, capture_output=True, text=True, timeout=300)
    assert r.returncode == 3 and "--fix swap-head-pelvis" in r.stdout, r.stdout + r.stderr
    assert "input distance (supporting evidence)" in r.stdout
    r = subprocess.run(run + [str(tmp_path / "missing.npz")], check=False, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1


def _raw_with_imu(holds: bool):
    """A raw recording (R_inertial_sensor) with gyroscopes and accelerometer readings in sensor axes, made in NumPy.
    holds: eight random orientations per sensor, each held still for 0.5 s (gravity is then the only acceleration,
    seen in eight orientations); else 3 s of smooth turning about changing axes (for the gyros)."""
    rng = np.random.default_rng(0)
    T, fps = 180, 60.0
    if holds:
        ori = np.repeat(rotations_np.axis_angle_to_matrix(rng.normal(0, 1.0, (8, 6, 3))), 30, axis=0)
    else:
        t = np.arange(T)[:, None, None] / fps
        a, b, ph = rng.normal(0, 1.0, (1, 6, 3)), rng.normal(0, 0.6, (1, 6, 3)), rng.uniform(0, 6, (1, 6, 1))
        ori = np.einsum("tsij,tsjk->tsik", rotations_np.axis_angle_to_matrix(a * np.sin(2 * np.pi * t + ph)),
                        rotations_np.axis_angle_to_matrix(b * t))
    w = conventions.body_rates(ori, fps)
    gyro = np.concatenate([w[:1], (w[1:] + w[:-1]) / 2, w[-1:]])  # rates at the frames (central differences)
    f = np.einsum("tsji,j->tsi", ori, [0.0, 9.81, 0.0])  # at rest: +9.81 up in the world, in sensor axes
    return recording.Recording(ori=ori, fps=fps, gyro=gyro, acc=f, acc_frame="sensor", calibrated=False)


def _corrupt(rec, corrupt):
    if corrupt == "transpose":
        return dataclasses.replace(rec, ori=np.swapaxes(rec.ori, -1, -2))
    if corrupt == "xyzw":
        q = np.roll(rotations_np.matrix_to_quat(rec.ori), -1, axis=-1)
        return dataclasses.replace(rec, ori=rotations_np.quat_to_matrix(q))
    return rec


@pytest.mark.parametrize("corrupt", ["none", "transpose", "xyzw"])
def test_raw_recording_gyro_and_gravity_name_the_convention(corrupt):
    walk, holds = (_corrupt(_raw_with_imu(h), corrupt) for h in (False, True))
    found = conventions.gyro_convention(walk) + conventions.gravity_convention(holds)
    assert [f.check for f in found] == ["gyro_convention", "gravity_convention"]
    for f in found:
        assert f.problem == (corrupt != "none"), f.message
        assert f.fixes == ([] if corrupt == "none" else [corrupt]), f.message
    acc = {f.check: f for f in conventions.accelerations(holds)}["accelerations"]
    assert not acc.problem and "9.8" in acc.message, acc.message  # m/s^2, gravity included, at rest


def test_arms_and_legs_exchanged_are_found(clean):
    _path, rec = clean
    o = [2, 3, 0, 1, 4, 5]
    bad = dataclasses.replace(rec, ori=rec.ori[:, o], acc=rec.acc[:, o])
    problems = [f for f in conventions.examine(bad) if f.problem]
    assert [(f.check, f.fixes) for f in problems] == [("orientation", ["swap-arms-legs"])]


def test_non_finite_frames_are_reported_and_held(clean, tmp_path, capsys):
    _path, rec = clean
    ori = rec.ori.copy()
    ori[100:103, 2] = np.nan
    p = tmp_path / "nan.npz"
    np.savez(p, ori=ori, acc=rec.acc, fps=rec.fps)
    fixed = tmp_path / "held.npz"
    assert doctor.run_doctor(p, checkpoint=None, write_fixed=fixed) == doctor.EXIT_PROBLEMS
    text = capsys.readouterr().out
    assert "[PROBLEM] non_finite: 3 frame(s) with NaN or inf values (ori: 3), first at frame 100" in text
    held = formats.read_recording(fixed)
    np.testing.assert_array_equal(held.ori[100:103], np.repeat(rec.ori[99:100], 3, axis=0))
    with pytest.raises(InputError, match="NaN or inf"):  # predict still refuses the file itself
        formats.read_recording(p)
