"""Bad input for every command: a one-line error naming the file or argument, exit status 2, no traceback, nothing
written. Plus: tolerances (re-orthonormalise / normalise with a warning), `--debug`, and the library's shape checks."""

import io
import json
import os
import subprocess
import sys
import tarfile
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imupose.data import bank
from imupose.training import checkpoint
from imupose.apps import cli
from imupose.core import configs
from imupose.geometry import features, rotations
from imupose.inference import mc_dropout as infer
from imupose.network import model
from imupose.simulation import synth
from imupose.core.errors import InputError
from imupose.io import bvh, formats, recording

from helpers.models import write_untrained_model

ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def d(tmp_path_factory):
    """A folder of good and bad input files (see the names)."""
    d = tmp_path_factory.mktemp("inputs")
    good = d / "good.bvh"
    bvh.write_smpl_bvh(synth.generate(0, "walk", 2.0, 30.0), good)
    text = good.read_bytes()
    (d / "empty.bvh").write_bytes(b"")
    (d / "trunc.bvh").write_bytes(text[: len(text) // 2])
    lines = text.split(b"\n")
    row = lines.index(next(x for x in lines if x.startswith(b"Frame Time:"))) + 5  # a data row
    lines[row] = b" ".join([b"nan"] + lines[row].split()[1:])
    (d / "nan.bvh").write_bytes(b"\n".join(lines))
    (d / "binary.bvh").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    (d / "notes.txt").write_text("not motion")
    with tarfile.open(d / "motions.tar.gz", "w:gz") as tf:
        ti = tarfile.TarInfo("a/walk.bvh")
        ti.size = len(text)
        tf.addfile(ti, io.BytesIO(text))
    arc = (d / "motions.tar.gz").read_bytes()
    (d / "trunc.tar.gz").write_bytes(arc[: len(arc) // 3])
    (d / "adir").mkdir()
    (d / "afile").write_text("x")
    # recordings (npz layout, see io.recording)
    T = 40
    ori = np.tile(np.eye(3, dtype=np.float32), (T, 6, 1, 1))
    ori = np.asarray(rotations.so3_exp(np.random.default_rng(0).normal(0, 0.3, (T, 6, 3))), np.float32)
    np.savez(d / "rec.npz", ori=ori, fps=60.0)
    np.savez(d / "raw.npz", ori=ori, fps=60.0, calibrated=False)
    np.savez(d / "rec_nan.npz", ori=np.where(np.arange(T)[:, None, None, None] == 7, np.nan, ori), fps=60.0)
    np.savez(d / "rec_inf_acc.npz", ori=ori, fps=60.0, acc=np.full((T, 6, 3), np.inf, np.float32))
    np.savez(d / "rec_5.npz", ori=ori[:, :5], fps=60.0)
    np.savez(d / "rec_shape.npz", ori=ori.reshape(T, 6, 9), fps=60.0)
    np.savez(d / "rec_acc_shape.npz", ori=ori, fps=60.0, acc=np.zeros((T, 5, 3), np.float32))
    sheared = ori.copy()
    sheared[3, 2] = sheared[3, 2] @ np.array([[1, 0.3, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    np.savez(d / "rec_ortho.npz", ori=sheared, fps=60.0)
    q = np.zeros((T, 6, 4))
    q[..., 0] = 1.2
    np.savez(d / "rec_quat.npz", quat=q, fps=60.0)
    np.savez(d / "rec_rate.npz", ori=ori, fps=60.0, timestamps=np.arange(T) / 100.0)
    np.savez(d / "rec_nofps.npz", ori=ori)
    np.savez(d / "rec_noori.npz", acc=np.zeros((T, 6, 3)), fps=60.0)
    np.savez(d / "rec_obj.npz", ori=np.array([{"a": 1}], dtype=object), fps=60.0)
    np.savez(d / "rec_zero.npz", ori=ori[:0], fps=60.0)
    np.savez(d / "rec_badfps.npz", ori=ori, fps=-5.0)
    (d / "rec_empty.npz").write_bytes(b"")
    (d / "rec_trunc.npz").write_bytes((d / "rec.npz").read_bytes()[:500])
    (d / "rec.xyz").write_text("what format is this")
    (d / "rec_cols.csv").write_text("time,left_forearm_qw\n0,1\n")
    (d / "rec_text.csv").write_text("# fps=60\nleft_forearm_qw,left_forearm_qx\nabc,def\n")
    (d / "rec_trunc.mvnx").write_text("<?xml version='1.0'?><mvnx><subject><frames><frame ")
    (d / "rec.pt").write_bytes(b"PK\x03\x04 not really a zip")
    # a pickle whose __reduce__ would run a command
    marker = d / "pwned"
    (d / "evil.pkl").write_bytes(
        b"\x80\x02cposix\nsystem\nq\x00X" + len(f"touch {marker}").to_bytes(4, "little")
        + f"touch {marker}".encode() + b"q\x01\x85q\x02Rq\x03.")
    (d / "cal_bad.json").write_text("{not json")
    return d


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """A shipped-format model (untrained tiny weights; no training needed to test input handling)."""
    return write_untrained_model(tmp_path_factory.mktemp("model"), configs.get_config("tiny"))


@pytest.fixture(scope="module")
def banks(d, tmp_path_factory):
    """Motion banks: at 60 fps (the tiny config's rate), at 30 fps, and one with an empty val split."""
    root = tmp_path_factory.mktemp("banks")
    src = root / "src"
    src.mkdir()
    for i, kind in enumerate(("walk", "wave", "turn", "raise")):
        bvh.write_smpl_bvh(synth.generate(i, kind, 1.0, 30.0), src / f"{kind}.bvh")
    out = {}
    for name, fps, split in (("b60", 60.0, (50, 25, 25)), ("b30", 30.0, (50, 25, 25)), ("noval", 60.0, (75, 0, 25))):
        bank.prepare([src], root / name, fps=fps, split=split, workers=1, progress=False)
        out[name] = root / name
    return out


def _copy_bank(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def _fails(capsys, argv, *needles, out=None):
    """Runs the CLI in-process: exit 2, exactly one stderr line that names the needles, no traceback; `out`
    (the path the command would write) does not exist afterwards."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    err = captured.err
    assert rc == 2, (rc, err)
    assert err.endswith("\n") and err.count("\n") == 1, f"not one line: {err!r}"
    assert err.startswith(f"imupose {argv[0]}: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert str(n) in err, (n, err)
    if out is not None:
        assert not os.path.exists(out), f"{out} was written"
    return err


def _usage_error(capsys, argv, *needles):
    """argparse errors: exit 2, the usage line and one error line naming the argument."""
    with pytest.raises(SystemExit) as e:
        cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert e.value.code == 2
    last = err.strip().splitlines()[-1]
    assert "error:" in last and "Traceback" not in err
    for n in needles:
        assert n in last, (n, last)


# ----------------------------------------------------------------------------- demo


def test_demo_bad_arguments(d, capsys):
    out = d / "demo-out"
    _fails(capsys, ["demo", "--seconds", "0", "--out", out], "--seconds", out=out)
    _fails(capsys, ["demo", "--seconds", "nan", "--out", out], "--seconds", out=out)
    _fails(capsys, ["demo", "--data", "mocap", "--out", out], "--data", out=out)
    _fails(capsys, ["demo", "--checkpoint", d / "missing", "--out", out], str(d / "missing"), out=out)
    _fails(capsys, ["demo", "--checkpoint", d / "adir", "--out", out], str(d / "adir"), "not an imupose checkpoint",
           out=out)
    _usage_error(capsys, ["demo", "--seconds", "abc"], "--seconds")


# ----------------------------------------------------------------------------- prepare


@pytest.mark.parametrize("name, needles", [
    ("missing.bvh", ["missing.bvh", "no such file"]),
    ("empty.bvh", ["empty.bvh", "no MOTION section"]),
    ("trunc.bvh", ["trunc.bvh", "truncated BVH"]),
    ("nan.bvh", ["nan.bvh", "NaN or infinite motion values", "frame 4"]),
    ("binary.bvh", ["binary.bvh", "malformed BVH"]),
    ("notes.txt", ["notes.txt", "not a .bvh"]),
    ("trunc.tar.gz", ["trunc.tar.gz", "cannot read archive"]),
    ("adir", ["adir", "no motion files"]),
])
def test_prepare_bad_sources(d, capsys, name, needles):
    out = d / "bank-out"
    _fails(capsys, ["prepare", d / name, "--out", out, "--workers", "1"], *needles, out=out)


def test_prepare_bad_arguments(d, capsys):
    out = d / "bank-out"
    _fails(capsys, ["prepare", d / "good.bvh", "--out", out, "--fps", "0"], "--fps", out=out)
    _fails(capsys, ["prepare", d / "good.bvh", "--out", out, "--skeleton", "bogus"], "--skeleton", out=out)
    _fails(capsys, ["prepare", d / "good.bvh", "--out", d / "afile", "--workers", "1"], "afile", "not a motion bank")
    assert (d / "afile").read_text() == "x"  # refused, untouched
    _usage_error(capsys, ["prepare", d / "good.bvh", "--out", out, "--split", "70,30"], "--split")
    assert not out.exists()


@pytest.mark.skipif(ROOT, reason="running as root: chmod 000 does not stop root from reading the file")
def test_prepare_unreadable_file(d, capsys, tmp_path):
    p = tmp_path / "locked.bvh"
    p.write_bytes((d / "good.bvh").read_bytes())
    p.chmod(0)
    try:
        _fails(capsys, ["prepare", p, "--out", tmp_path / "b", "--workers", "1"], "locked.bvh", out=tmp_path / "b")
    finally:
        p.chmod(0o644)


# ----------------------------------------------------------------------------- info


def test_info_bad_banks(d, banks, capsys, tmp_path):
    _fails(capsys, ["info", d / "missing"], "missing", "no such motion bank")
    _fails(capsys, ["info", d / "adir"], "adir", "not a motion bank")
    _fails(capsys, ["info", d / "afile"], "afile")
    b = _copy_bank(banks["b60"], tmp_path / "badjson")
    (b / "meta.json").write_text("{")
    _fails(capsys, ["info", b], str(b), "meta.json")
    b = _copy_bank(banks["b60"], tmp_path / "nokeys")
    (b / "meta.json").write_text(json.dumps({"format": "imupose-bank"}))
    _fails(capsys, ["info", b], str(b), "damaged bank meta.json")
    b = _copy_bank(banks["b60"], tmp_path / "truncated")
    q = (b / "quat.npy").read_bytes()
    (b / "quat.npy").write_bytes(q[: len(q) // 2])
    _fails(capsys, ["info", b], str(b), "damaged bank")
    b = _copy_bank(banks["b60"], tmp_path / "index")
    idx = np.load(b / "index.npy")
    idx[-1, 1] += 10_000
    np.save(b / "index.npy", idx)
    _fails(capsys, ["info", b], str(b), "index.npy points outside")
    b = _copy_bank(banks["b60"], tmp_path / "pickled")
    np.save(b / "split.npy", np.array([None, 1], dtype=object), allow_pickle=True)
    _fails(capsys, ["info", b], str(b), "damaged bank")  # object arrays need pickle: refused


# ----------------------------------------------------------------------------- train


@pytest.mark.slow
def test_train_bad_config_and_data(d, banks, capsys, tmp_path):
    w = tmp_path / "w"
    base = ["train", "--config", "tiny", "--workdir", w]
    _fails(capsys, base + ["--set", "model.nope=1"], "--set model.nope", "unknown key", out=w)
    _fails(capsys, base + ["--set", "nosection.x=1"], "--set nosection.x", out=w)
    _fails(capsys, base + ["--set", "model.hidden=abc"], "--set model.hidden", "expected int", out=w)
    _fails(capsys, base + ["--set", "model.hidden=-3"], "--set model.hidden", "must be >= 1", out=w)
    _fails(capsys, base + ["--set", "train.learning_rate=nan"], "--set train.learning_rate", "finite", out=w)
    _fails(capsys, base + ["--set", "model.dropout=1.5"], "--set model.dropout", out=w)
    _fails(capsys, base + ["--set", "data.input_kind=euler"], "--set data.input_kind", out=w)
    _fails(capsys, base + ["--set", "model.hidden"], "--set", "key=value", out=w)
    _fails(capsys, ["train", "--config", "nope", "--workdir", w], "unknown config 'nope'", out=w)
    _fails(capsys, base + ["--data", d / "missing"], str(d / "missing"), out=w)
    _fails(capsys, base + ["--data", d / "adir"], str(d / "adir"), out=w)
    # a bank at another frame rate than the config
    _fails(capsys, base + ["--data", banks["b30"]], str(banks["b30"]), "30 fps", "data.fps=60", out=w)
    _fails(capsys, base + ["--init-from", d / "missing"], str(d / "missing"), out=w)
    _fails(capsys, base + ["--init-from", d / "adir"], str(d / "adir"), "not an imupose checkpoint", out=w)


# ----------------------------------------------------------------------------- evaluate


def test_evaluate_bad_input(d, banks, model_dir, capsys, tmp_path):
    js = tmp_path / "m.json"
    base = ["evaluate", "--checkpoint", model_dir, "--json", js]
    _fails(capsys, ["evaluate", "--checkpoint", d / "missing", "--data", banks["b60"], "--json", js],
           str(d / "missing"), "no such checkpoint", out=js)
    _fails(capsys, ["evaluate", "--checkpoint", d / "good.bvh", "--data", banks["b60"], "--json", js],
           "good.bvh", "got a file", out=js)
    _fails(capsys, base + ["--data", d / "missing"], str(d / "missing"), out=js)
    _fails(capsys, base + ["--data", d / "adir"], str(d / "adir"), out=js)
    _fails(capsys, base + ["--data", banks["noval"], "--split", "val"], "val split is empty", out=js)
    _fails(capsys, base + ["--data", banks["b60"], "--mc-samples", "0"], "--mc-samples", out=js)
    _fails(capsys, base + ["--data", banks["b60"], "--fps", "-1"], "--fps", out=js)
    _usage_error(capsys, base + ["--data", banks["b60"], "--split", "dev"], "--split")
    _usage_error(capsys, base + ["--data", banks["b60"], "--window", "130"], "--window")
    assert not js.exists()
    # a damaged weights file
    bad = tmp_path / "badmodel"
    bad.mkdir()
    (bad / "config.json").write_text((model_dir / "config.json").read_text())
    z = (model_dir / "params.npz").read_bytes()
    (bad / "params.npz").write_bytes(z[: len(z) // 2])
    _fails(capsys, ["evaluate", "--checkpoint", bad, "--data", banks["b60"], "--json", js], "params.npz", out=js)
    (bad / "config.json").write_text("{}")
    _fails(capsys, ["evaluate", "--checkpoint", bad, "--data", banks["b60"], "--json", js], "config.json", out=js)


# ----------------------------------------------------------------------------- predict and calibrate

RECORDING_CASES = [
    ("missing.npz", ["missing.npz", "not found"]),
    ("rec_empty.npz", ["rec_empty.npz", "empty file"]),
    ("rec_trunc.npz", ["rec_trunc.npz", "cannot read as npz"]),
    ("rec_nan.npz", ["rec_nan.npz", "NaN or inf", "frame 7"]),
    ("rec_inf_acc.npz", ["rec_inf_acc.npz", "acc contain NaN or inf"]),
    ("rec_5.npz", ["rec_5.npz", "(T, 6, 3, 3)", "(40, 5, 3, 3)"]),
    ("rec_shape.npz", ["rec_shape.npz", "(T, 6, 3, 3)"]),
    ("rec_acc_shape.npz", ["rec_acc_shape.npz", "acc must be (40, 6, 3)"]),
    ("rec_ortho.npz", ["rec_ortho.npz", "not a rotation matrix"]),
    ("rec_quat.npz", ["rec_quat.npz", "quaternion norm 1.2"]),
    ("rec_rate.npz", ["rec_rate.npz", "mismatched frame rates", "100 Hz", "fps=60"]),
    ("rec_nofps.npz", ["rec_nofps.npz", "frame rate"]),
    ("rec_noori.npz", ["rec_noori.npz", "'ori'"]),
    ("rec_obj.npz", ["rec_obj.npz", "not a plain npz"]),
    ("rec_zero.npz", ["rec_zero.npz", "no frames"]),
    ("rec_badfps.npz", ["rec_badfps.npz", "frame rate"]),
    ("rec.xyz", ["rec.xyz", "--format"]),
    ("rec_cols.csv", ["rec_cols.csv", "columns"]),
    ("rec_text.csv", ["rec_text.csv", "non-numeric"]),
    ("rec_trunc.mvnx", ["rec_trunc.mvnx", "XML"]),
    ("rec.pt", ["rec.pt", "not a torch zip"]),
    ("adir", ["adir"]),
]


@pytest.mark.parametrize("name, needles", RECORDING_CASES)
def test_predict_bad_recordings(d, model_dir, capsys, name, needles):
    out = d / "pred.npz"
    _fails(capsys, ["predict", "--checkpoint", model_dir, "--input", d / name, "--out", out], *needles, out=out)


@pytest.mark.parametrize("name, needles", RECORDING_CASES)
def test_calibrate_bad_recordings(d, capsys, name, needles):
    out = d / "cal.json"
    _fails(capsys, ["calibrate", "--input", d / name, "--out", out], *needles, out=out)


def test_predict_refuses_a_malicious_pickle(d, model_dir, capsys):
    out = d / "pred.npz"
    _fails(capsys, ["predict", "--checkpoint", model_dir, "--input", d / "evil.pkl", "--out", out],
           "evil.pkl", "refusing to load global posix.system", out=out)
    assert not (d / "pwned").exists()


def test_predict_bad_arguments(d, model_dir, capsys):
    out = d / "pred.npz"
    base = ["predict", "--checkpoint", model_dir, "--input", d / "rec.npz"]
    _fails(capsys, base + ["--out", d / "pred.txt"], "--out", ".txt", out=d / "pred.txt")
    _fails(capsys, base, "--out")
    _fails(capsys, base + ["--out", out, "--format", "bogus"], "--format", "bogus", out=out)
    _fails(capsys, base + ["--out", out, "--mc-samples", "0"], "--mc-samples", out=out)
    _fails(capsys, ["predict", "--checkpoint", model_dir, "--out", out], "--input", out=out)
    _fails(capsys, base + ["--out", out, "--calibration", d / "missing.json"], "missing.json", out=out)
    _fails(capsys, base + ["--out", out, "--calibration", d / "cal_bad.json"], "cal_bad.json", out=out)
    _fails(capsys, ["predict", "--checkpoint", model_dir, "--input", d / "raw.npz", "--out", out],
           "raw.npz", "--calibration", out=out)
    _fails(capsys, ["predict", "--checkpoint", d / "missing", "--input", d / "rec.npz", "--out", out],
           str(d / "missing"), out=out)
    _fails(capsys, ["predict", "--checkpoint", model_dir, "--input", d / "rec_5.npz", "--format", "npz",
                    "--out", out, "--sensor-map", d / "missing-map.json"], "--sensor-map", out=out)


def test_calibrate_bad_arguments(d, capsys):
    out = d / "cal.json"
    _fails(capsys, ["calibrate", "--input", d / "rec.npz", "--out", out], "rec.npz", "already holds calibrated",
           out=out)
    _fails(capsys, ["calibrate", "--input", d / "raw.npz", "--out", out, "--seconds", "-1"], "--seconds", out=out)
    _fails(capsys, ["calibrate", "--input", d / "raw.npz", "--out", out, "--seconds", "10"], "raw.npz", "longer",
           out=out)
    _fails(capsys, ["calibrate", "--input", d / "raw.npz", "--out", d / "nodir" / "c.json"], "--out", "nodir")
    assert not (d / "nodir").exists()
    _usage_error(capsys, ["calibrate", "--input", d / "raw.npz", "--out", out, "--pose", "apose"], "--pose")


@pytest.mark.skipif(ROOT, reason="running as root: chmod 000 does not stop root from reading the file")
def test_predict_unreadable_file(d, model_dir, capsys, tmp_path):
    p = tmp_path / "locked.npz"
    p.write_bytes((d / "rec.npz").read_bytes())
    p.chmod(0)
    try:
        _fails(capsys, ["predict", "--checkpoint", model_dir, "--input", p, "--out", tmp_path / "o.npz"],
               "locked.npz", out=tmp_path / "o.npz")
    finally:
        p.chmod(0o644)


# ----------------------------------------------------------------------------- within tolerance: fix and warn


def test_small_errors_are_fixed_with_a_warning(tmp_path):
    rng = np.random.default_rng(1)
    R = np.asarray(rotations.so3_exp(rng.normal(0, 0.5, (20, 6, 3))), np.float64)
    noisy = R + rng.normal(0, 2e-3, R.shape)  # orthonormality error ~1e-2: within ORTHO_MAX
    with pytest.warns(UserWarning, match="re-orthonormalised"):
        rec = recording.Recording(ori=noisy, fps=60.0, name="noisy")
    err = np.abs(np.einsum("...ji,...jk->...ik", rec.ori, rec.ori) - np.eye(3)).max()
    assert err < 1e-5 and np.all(np.linalg.det(rec.ori) > 0)
    q = np.asarray(rotations.matrix_to_quat(R.astype(np.float32)), np.float64) * 1.01  # norms 1.01
    np.savez(tmp_path / "q.npz", quat=q, fps=60.0)
    with pytest.warns(UserWarning, match="normalised"):
        rec = formats.read_recording(tmp_path / "q.npz")
    np.testing.assert_allclose(rec.ori, R, atol=1e-5)
    # timestamps within 2% of the stated rate are fine (jitter), and so is a file with only one of the two
    np.savez(tmp_path / "ts.npz", ori=R, fps=60.0, timestamps=np.arange(20) / 60.0 + rng.normal(0, 1e-4, 20))
    assert formats.read_recording(tmp_path / "ts.npz").fps == 60.0


@pytest.mark.slow
def test_predict_end_to_end_with_fixed_input(d, model_dir, tmp_path, capsys):
    """Slightly non-orthonormal matrices in a real CLI run: a warning, then a complete output."""
    R = np.load(d / "rec.npz")["ori"].astype(np.float64)
    noisy = R + np.random.default_rng(2).normal(0, 1e-3, R.shape)
    np.savez(tmp_path / "noisy.npz", ori=noisy, fps=60.0)
    out = tmp_path / "pred.npz"
    with pytest.warns(UserWarning, match="re-orthonormalised"):
        rc = cli.main(["predict", "--checkpoint", str(model_dir), "--input", str(tmp_path / "noisy.npz"),
                       "--out", str(out), "--mc-samples", "2"])
    assert rc == 0
    with np.load(out, allow_pickle=False) as z:
        assert z["pose"].shape == (40, 24, 3) and np.all(np.isfinite(z["sigma"]))
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp files left


# ----------------------------------------------------------------------------- --debug and real processes


def test_debug_shows_the_exception(d, capsys):
    with pytest.raises(InputError, match="missing.bvh"):
        cli.main(["--debug", "prepare", str(d / "missing.bvh"), "--out", str(d / "b")])


def test_real_process_one_line_and_debug_traceback(d):
    cmd = [sys.executable, "-m", "imupose.apps.cli"]
    args = ["calibrate", "--input", str(d / "rec_nan.npz"), "--out", str(d / "cal.json")]
    r = subprocess.run(cmd + args, capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr and "rec_nan.npz" in r.stderr, r.stderr
    r = subprocess.run(cmd + ["--debug"] + args, capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode != 0 and "Traceback" in r.stderr and "InputError" in r.stderr
    assert not (d / "cal.json").exists()


# ----------------------------------------------------------------------------- library shape checks


def test_library_boundaries_state_the_expected_shape():
    cfg = configs.get_config("tiny")
    with pytest.raises(ValueError, match=r"so3_exp: expected .*\(\.\.\., 3\), got \(5, 4\)"):
        rotations.so3_exp(jnp.zeros((5, 4)))
    with pytest.raises(ValueError, match=r"so3_log: expected .*\(\.\.\., 3, 3\), got \(5, 3\)"):
        rotations.so3_log(jnp.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"model_inputs: ori must be \(\.\.\., T, 6, 3, 3\), got \(10, 5, 3, 3\)"):
        features.model_inputs(jnp.zeros((10, 5, 3, 3)), cfg.data, 60.0)
    with pytest.raises(ValueError, match=r"targets: local_rot must be \(\.\.\., 24, 3, 3\)"):
        features.targets(jnp.zeros((10, 23, 3, 3)), "expmap")
    params = jax.eval_shape(lambda k: model.init(k, cfg.model), jax.random.key(0))
    params = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), params)
    with pytest.raises(ValueError, match=r"expected x of shape \(batch, time, 30\), got \(1, 10, 29\)"):
        model.apply(params, jnp.zeros((1, 10, 29)), config=cfg.model, deterministic=True)
    with pytest.raises(ValueError, match=r"expected mask of shape \(1, 10\), got \(1, 9\)"):
        model.apply(params, jnp.zeros((1, 10, 30)), config=cfg.model, deterministic=True, mask=jnp.ones((1, 9)))
    loaded = checkpoint.LoadedModel(cfg, params, {"sigma_scale": 1.0})
    with pytest.raises(ValueError, match=r"expected inputs of shape \(batch, time, 30\), got \(10, 30\)"):
        infer.predict_offline(loaded, np.zeros((10, 30), np.float32), key=jax.random.key(0), num_samples=2)
    with pytest.raises(ValueError, match=r"expected inputs of shape \(time, 30\), got \(1, 10, 30\)"):
        infer.predict_online(loaded, np.zeros((1, 10, 30), np.float32), key=jax.random.key(0), num_samples=2)


def test_every_numpy_load_refuses_pickles():
    """`numpy.load` with allow_pickle=False everywhere in the package (object arrays would unpickle)."""
    import pathlib
    import re

    pkg = pathlib.Path(bank.__file__).parent
    calls = []
    for f in pkg.rglob("*.py"):
        text = f.read_text()
        for m in re.finditer(r"np\.load\(", text):
            depth, i = 1, m.end()
            while depth:
                depth += {"(": 1, ")": -1}.get(text[i], 0)
                i += 1
            calls.append((f.name, text[m.start():i]))
    assert calls
    bad = [c for c in calls if "allow_pickle=False" not in c[1]]
    assert not bad, bad


def test_pickle_helper_is_not_used_for_untrusted_data():
    """Only the restricted unpickler reads pickles in the package."""
    import pathlib

    pkg = pathlib.Path(bank.__file__).parent
    offenders = [f.name for f in pkg.rglob("*.py") if f.name != "safe_pickle.py"
                 and any(s in f.read_text() for s in ("pickle.load(", "pickle.loads(", "torch.load("))]
    assert offenders == []
