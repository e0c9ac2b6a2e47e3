"""Hardening, classes 8 (concurrent runs), 9 (file modes) and 10 (silent surprises)."""

import io
import json
import os
import signal
import stat
import subprocess
import sys
import tarfile
import time
import warnings
import zipfile

import numpy as np
import pytest

from helpers.cli_child import assert_refused, child_env, run_cli
from helpers.models import write_untrained_model
from imupose.apps import cli
from imupose.core import configs
from imupose.io import bvh, recording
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
