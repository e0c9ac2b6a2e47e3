"""Hardening, classes 8 (concurrent runs), 9 (file modes) and 10 (silent surprises)."""

import io
import json
import os
import pathlib
import signal
import stat
import subprocess
import sys
import tarfile
import warnings
import zipfile

import numpy as np
import pytest

from helpers.cli_child import assert_refused, child_env, run_cli
from helpers.models import write_untrained_model
from imupose.apps import cli
from imupose.core import configs
from imupose.geometry import skeleton
from imupose.io import bvh
from imupose.simulation import synth
from imupose.training import workdir_lock

pytestmark = pytest.mark.slow

_HOLDER = r"""
import sys, time
from imupose.training import workdir_lock
with workdir_lock.hold(sys.argv[1]):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def _holder(workdir, seconds):
    p = subprocess.Popen([sys.executable, "-c", _HOLDER, str(workdir), str(seconds)], stdout=subprocess.PIPE,
                         text=True, env=child_env())
    assert p.stdout.readline().strip() == "held"
    return p


def test_second_train_refused_naming_the_first(tmp_path):
    w = tmp_path / "w"
    w.mkdir()
    first = _holder(w, 120)
    try:
        res = run_cli(["train", "--config", "tiny", "--workdir", w], cwd=tmp_path)
        line = assert_refused(res, f"process {first.pid}", "another `imupose train`", cmd="train")
        assert str(w) in line
        assert sorted(p.name for p in w.iterdir()) == [workdir_lock.LOCK_NAME]  # the second run wrote nothing
    finally:
        first.kill()
        first.wait()


def test_stale_lock_is_detected(tmp_path):
    w = tmp_path / "w"
    w.mkdir()
    dead = _holder(w, 120)
    dead.send_signal(signal.SIGKILL)  # kill -9: the lock file still names it
    dead.wait()
    assert json.loads((w / workdir_lock.LOCK_NAME).read_text())["pid"] == dead.pid
    with pytest.warns(UserWarning, match=f"stale lock of process {dead.pid} .no longer running"):
        with workdir_lock.hold(w):
            assert json.loads((w / workdir_lock.LOCK_NAME).read_text())["pid"] == os.getpid()
    with workdir_lock.hold(w), pytest.raises(Exception, match="another"):  # one holder at a time, same process too
        with workdir_lock.hold(w):
            pass


# ----------------------------------------------------------------------------------------------------- class 9


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("modes")
    cfg = configs.get_config("tiny")
    (d / "model").mkdir()
    write_untrained_model(d / "model", cfg)
    src = d / "src"
    src.mkdir()
    for i, kind in enumerate(("walk", "wave", "turn")):
        bvh.write_smpl_bvh(synth.generate(i, kind, 1.0, 30.0), src / f"{kind}.bvh")
    T = 90
    ori = np.tile(np.eye(3, dtype=np.float32), (T, 6, 1, 1))
    np.savez(d / "rec.npz", ori=ori, fps=60.0)
    rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float32)  # sensor +z horizontal in the Z-up inertial frame
    np.savez(d / "raw.npz", ori=np.tile(rx, (T, 6, 1, 1)), fps=60.0, calibrated=False)
    return d


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600)])
def test_outputs_follow_the_umask(inputs, tmp_path, mask, mode):
    d, out = inputs, tmp_path / "out"
    runs = [
        ["prepare", d / "src", "--out", out / "bank", "--workers", "1", "--split", "34,33,33"],
        ["predict", "--checkpoint", d / "model", "--input", d / "rec.npz", "--out", out / "p.npz", "--mc-samples", "2"],
        ["predict", "--checkpoint", d / "model", "--input", d / "rec.npz", "--out", out / "p.json", "--mc-samples", "2"],
        ["calibrate", "--input", d / "raw.npz", "--out", out / "c.json"],
        ["evaluate", "--checkpoint", d / "model", "--data", out / "bank", "--json", out / "m.json",
         "--mc-samples", "2"],
    ]
    old = os.umask(mask)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for argv in runs:
                assert cli.main([str(a) for a in argv]) == 0, argv
    finally:
        os.umask(old)
    files = [out / n for n in ("p.npz", "p.json", "c.json", "m.json")] + sorted((out / "bank").iterdir())
    assert len(files) > 6
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == mode, (f, oct(f.stat().st_mode))
    assert stat.S_IMODE((out / "bank").stat().st_mode) == (0o777 & ~mask)


# ---------------------------------------------------------------------------------------------------- class 10

SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"


def _floor_holds(pred_npz, model="paper6"):
    from imupose.inference import loading

    d = np.load(pred_npz)
    std = np.asarray(loading.load_model(model).meta["joint_angle_std"], np.float32)
    unobserved = ~d["joint_observed"]
    assert unobserved.any()
    assert np.all(d["sigma"][:, unobserved] >= std[unobserved] - 1e-6)
    return d


def test_missing_sensors_marked_and_widened(tmp_path):
    T = 120
    ori = np.tile(np.eye(3, dtype=np.float32), (T, 6, 1, 1))
    present = np.array([True, False, True, False, True, True])  # no right forearm, no right lower leg
    np.savez(tmp_path / "rec.npz", ori=ori, fps=60.0, present=present, extra=np.zeros(3))
    res = run_cli(["predict", "--input", tmp_path / "rec.npz", "--out", tmp_path / "p.npz", "--mc-samples", "2",
                   "--sensor-map", "a=head", "--window", "10,10", "--stride", "5"], cwd=tmp_path)
    assert res["rc"] == 0, res["stderr"]
    err = res["stderr"]
    for ignored in ("--sensor-map ignored", "extra", "--window ignored", "--stride ignored",
                    "no sensor for right_forearm, right_lower_leg"):
        assert ignored in err, (ignored, err)
    d = _floor_holds(tmp_path / "p.npz")
    np.testing.assert_array_equal(d["sensor_present"], present)
    names = [skeleton.JOINT_NAMES[j] for j, o in zip(skeleton.PREDICTED_JOINTS, d["joint_observed"]) if not o]
    assert names == ["right_hip", "right_knee", "right_collar", "right_shoulder", "right_elbow"]


def test_observed_joints_rule():
    all_present = np.ones(6, bool)
    assert skeleton.observed_joints(all_present).all()
    no_pelvis = all_present.copy()
    no_pelvis[skeleton.ROOT_SENSOR] = False
    assert not skeleton.observed_joints(no_pelvis).any()
    only_legs = np.array([False, False, True, True, False, True])
    names = {skeleton.JOINT_NAMES[j] for j, o in zip(skeleton.PREDICTED_JOINTS, skeleton.observed_joints(only_legs))
             if not o}
    assert names == {"spine1", "spine2", "spine3", "neck", "head", "left_collar", "right_collar", "left_shoulder",
                     "right_shoulder", "left_elbow", "right_elbow"}


@pytest.mark.skipif(not (SHARED / "real-imu" / "blender_mvnx_upperbody").is_dir(), reason="needs ../shared/data")
def test_upper_body_mvnx_knees_not_confident(tmp_path):
    f = SHARED / "real-imu" / "blender_mvnx_upperbody" / "test_mocap.mvnx"
    res = run_cli(["predict", "--input", f, "--out", tmp_path / "p.npz", "--mc-samples", "2"], cwd=tmp_path)
    assert res["rc"] == 0, res["stderr"]
    d = _floor_holds(tmp_path / "p.npz")
    assert not d["sensor_present"][2] and not d["sensor_present"][3]
    knees = [skeleton.PREDICTED_JOINTS.index(4), skeleton.PREDICTED_JOINTS.index(5)]
    sig = d["sigma"].mean(axis=0).max(axis=-1)  # per joint, its largest component
    assert sig[knees].min() > np.median(sig)  # no longer among the smallest sigmas


def test_archive_special_members_named_on_stderr(tmp_path):
    good = tmp_path / "walk.bvh"
    bvh.write_smpl_bvh(synth.generate(0, "walk", 1.0, 30.0), good)
    data = good.read_bytes()
    with tarfile.open(tmp_path / "a.tar", "w") as tf:
        ti = tarfile.TarInfo("ok/walk.bvh")
        ti.size = len(data)
        tf.addfile(ti, io.BytesIO(data))
        for name, kind in (("link.bvh", tarfile.SYMTYPE), ("hard.bvh", tarfile.LNKTYPE), ("fifo", tarfile.FIFOTYPE),
                           ("dev", tarfile.CHRTYPE)):
            ti = tarfile.TarInfo(name)
            ti.type = kind
            ti.linkname = "ok/walk.bvh" if kind in (tarfile.SYMTYPE, tarfile.LNKTYPE) else ""
            tf.addfile(ti)
    with zipfile.ZipFile(tmp_path / "z.zip", "w") as z:
        z.writestr("walk.bvh", data)
        zi = zipfile.ZipInfo("zlink.bvh")
        zi.external_attr = (0o120777 << 16)
        z.writestr(zi, "walk.bvh")
    res = run_cli(["prepare", tmp_path / "a.tar", tmp_path / "z.zip", "--out", tmp_path / "bank", "--workers", "1"],
                  cwd=tmp_path)
    assert res["rc"] == 0, res["stderr"]
    for name, kind in (("link.bvh", "symlink"), ("hard.bvh", "hard link"), ("fifo", "FIFO"), ("dev", "device"),
                       ("zlink.bvh", "symlink")):
        assert f"{name}: not a regular file (a {kind})" in res["stderr"], (name, res["stderr"])
