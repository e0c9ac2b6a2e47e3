"""Hardening, round 2 (issue 37), the commands' half: no hang on tiny rates, no lost or half-written output, one
memory check per input on the stream path, no traceback from huge numbers, ranges checked at the boundary.

Every input is crafted here. Each refusal is exit 2 with one stderr line naming the file or option, within 60 s,
and leaves nothing behind (`_refused`). The commands run in-process (`cli.main`), as in test_cli.py.
"""

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time
import warnings

import jax
import numpy as np
import pytest
from helpers.models import write_untrained_model

from imupose.apps import cli
from imupose.core import configs, fileio, manifest
from imupose.core.errors import InputError
from imupose.data import bank
from imupose.inference import loading
from imupose.io import bvh
from imupose.simulation import synth
from imupose.training import checkpoint, continuation, workdir_lock

pytestmark = pytest.mark.slow

TIME_LIMIT_S = 60.0
DEAD_PID = 999_999_999  # above the kernel's pid maximum: never a running process
IDENTITY_LINE = json.dumps({"ori": np.tile(np.eye(3), (6, 1, 1)).tolist()})


def _refused(capsys, argv, *needles, cmd=None) -> str:
    """Runs `imupose ARGV` in-process: exit 2, one error line on stderr (warnings aside) holding the needles,
    nothing on stdout, within TIME_LIMIT_S. Returns the line."""
    capsys.readouterr()
    t0 = time.monotonic()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = cli.main([str(a) for a in argv])
    seconds = time.monotonic() - t0
    out, err = capsys.readouterr()
    # warnings and the stream's own report lines (its speed and pose count, issue 34) are not errors
    lines = [ln for ln in err.splitlines()
             if ln.strip() and ": warning: " not in ln and not ln.startswith("imupose predict --stream: ")]
    assert rc == 2, (argv, rc, err[-2000:])
    assert len(lines) == 1 and " error: " in lines[0], (argv, err)
    assert "Traceback" not in err
    assert out == "", (argv, out[:500])
    if cmd:
        assert lines[0].startswith(f"imupose {cmd}: error: "), lines[0]
    for n in needles:
        assert str(n) in lines[0], (argv, n, lines[0])
    assert seconds < TIME_LIMIT_S, (argv, seconds)
    return lines[0]


def _listing(folder) -> list[str]:
    folder = pathlib.Path(folder)
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")) if folder.exists() else []


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A tiny untrained model with a model-files record, a 60 Hz recording and a stream input of a few lines."""
    d = tmp_path_factory.mktemp("r2")
    (d / "model").mkdir()
    write_untrained_model(d / "model", configs.get_config("tiny"))
    manifest.write_model_manifest(d / "model")
    np.savez(d / "rec.npz", ori=np.tile(np.eye(3, dtype=np.float32), (60, 6, 1, 1)), fps=60.0)
    (d / "lines.jsonl").write_text((IDENTITY_LINE + "\n") * 3)
    return d


def _model_copy(work, tmp_path, calibration: str | None = None) -> pathlib.Path:
    m = tmp_path / "m"
    shutil.copytree(work / "model", m)
    if calibration is not None:
        (m / "calibration.json").write_text(calibration)
        (m / manifest.MODEL_MANIFEST).unlink()  # the values themselves must be refused, not the record
    return m


# ----------------------------------------------------------------------------------------------------- class 2


def test_tiny_rates_refused_not_hanging(capsys, work, tmp_path):
    stream = ["predict", "--checkpoint", work / "model", "--stream", "--input", work / "lines.jsonl"]
    for fps in ("0.001", "1e-300", "0.5"):  # 60 Hz model: 120 model frames per line, over IMUPOSE_MAX_UPSAMPLE
        _refused(capsys, stream + ["--fps", fps], "--fps", "IMUPOSE_MAX_UPSAMPLE", cmd="predict")
    for fps in ("1e-300", "0.001", "0.5"):
        _refused(capsys, ["train", "--config", "tiny", "--workdir", tmp_path / "w", "--set", f"data.fps={fps}"],
                 "--set data.fps", cmd="train")
    assert not (tmp_path / "w").exists()


# ----------------------------------------------------------------------------------------------------- class 3


def test_lock_never_written_through_a_link(capsys, tmp_path):
    precious = tmp_path / "precious.txt"
    precious.write_text("keep me\n")
    w = tmp_path / "w"
    w.mkdir()
    (w / workdir_lock.LOCK_NAME).symlink_to(precious)
    with pytest.raises(InputError, match="symbolic link"), workdir_lock.hold(w):
        pass
    (w / workdir_lock.LOCK_NAME).unlink()
    os.link(precious, w / workdir_lock.LOCK_NAME)  # a hard link would be truncated just the same
    with pytest.raises(InputError, match="hard links"), workdir_lock.hold(w):
        pass
    (w / workdir_lock.LOCK_NAME).unlink()
    (w / workdir_lock.LOCK_NAME).symlink_to(tmp_path / "dangling")  # O_EXCL|O_NOFOLLOW: not created through it
    with pytest.raises(InputError, match="symbolic link"), workdir_lock.hold(w):
        pass
    assert not (tmp_path / "dangling").exists()
    (w / workdir_lock.LOCK_NAME).unlink()
    (w / workdir_lock.LOCK_NAME).symlink_to(precious)
    _refused(capsys, ["train", "--config", "tiny", "--workdir", w, "--set", "train.max_steps=1"],
             workdir_lock.LOCK_NAME, "symbolic link", cmd="train")
    assert precious.read_text() == "keep me\n"
    assert sorted(p.name for p in w.iterdir()) == [workdir_lock.LOCK_NAME]
    # a fresh lock is a regular file, created with O_EXCL
    w2 = tmp_path / "w2"
    w2.mkdir()
    with workdir_lock.hold(w2) as path:
        assert path.is_file() and not path.is_symlink()
        assert json.loads(path.read_text())["pid"] == os.getpid()


def test_output_that_is_the_input_refused(capsys, work, tmp_path):
    rec = tmp_path / "a.npz"
    shutil.copy(work / "rec.npz", rec)
    before = rec.read_bytes()
    (tmp_path / "link.npz").symlink_to(rec)
    os.link(rec, tmp_path / "hard.npz")
    base = ["predict", "--checkpoint", work / "model", "--mc-samples", "1"]
    for out in (rec, tmp_path / "link.npz", tmp_path / "hard.npz", tmp_path / "." / "a.npz"):
        _refused(capsys, base + ["--input", rec, "--out", out], "--out", "the same file", cmd="predict")
    _refused(capsys, base + ["--input", tmp_path / "link.npz", "--out", rec], "the same file")
    _refused(capsys, ["calibrate", "--input", rec, "--out", tmp_path / "link.npz"], "--out", "the same file",
             cmd="calibrate")
    _refused(capsys, ["doctor", rec, "--no-model", "--write-fixed", tmp_path / "hard.npz"], "--write-fixed",
             "the same file", cmd="doctor")
    assert rec.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "hard.npz", "link.npz"]


def test_outputs_that_are_not_regular_files_refused(capsys, work, tmp_path):
    fifo, folder = tmp_path / "fifo.json", tmp_path / "folder.json"
    os.mkfifo(fifo)
    folder.mkdir()
    (tmp_path / "null.json").symlink_to(os.devnull)  # a device node behind a link
    base = ["predict", "--checkpoint", work / "model", "--input", work / "rec.npz", "--mc-samples", "1", "--out"]
    for out, kind in ((fifo, "a FIFO"), (tmp_path / "null.json", "a character device"), (folder, "a directory")):
        _refused(capsys, base + [out], "--out", kind, "not a regular file", cmd="predict")
        _refused(capsys, ["evaluate", "--checkpoint", work / "model", "--data", tmp_path / "nobank", "--json", out],
                 "--json", kind, cmd="evaluate")
        with pytest.raises(InputError, match=kind):
            fileio.write_text_atomic(out, "{}")
    assert fifo.is_fifo() and folder.is_dir() and not any(folder.iterdir())
    assert (tmp_path / "null.json").is_symlink() and os.path.exists(os.devnull)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fifo.json", "folder.json", "null.json"]
    # a regular file and a new path are written as before
    (tmp_path / "old.json").write_text("old")
    assert fileio.write_text_atomic(tmp_path / "old.json", "new").read_text() == "new"
    assert fileio.write_text_atomic(tmp_path / "new" / "x.json", "x").read_text() == "x"


def _bank(src: pathlib.Path, out: pathlib.Path, seed: int) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return bank.prepare([src], out, fps=30.0, workers=1, progress=False, seed=seed, split=(34, 33, 33))


def test_prepare_replacement_killed_between_renames_recovered(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for i, kind in enumerate(("walk", "wave", "turn")):
        bvh.write_smpl_bvh(synth.generate(i, kind, 1.0, 30.0), src / f"{kind}.bvh")
    out = tmp_path / "bank"
    _bank(src, out, seed=0)
    meta = (out / "meta.json").read_text()
    # The state a SIGKILL between the two renames leaves: the old bank aside in .bank-old-PID-*, no bank, the new
    # one complete in .bank-tmp-PID-*.
    old = tmp_path / f".bank-old-{DEAD_PID}-x"
    old.mkdir()
    (old / bank.OLD_TARGET).write_text("bank")
    os.rename(out, old / "bank")
    shutil.copytree(old / "bank", tmp_path / f".bank-tmp-{DEAD_PID}-y")
    # The next prepare fails (no readable motion), and the old bank is back, the only copy never deleted.
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.bvh").write_text("not a bvh")
    with pytest.warns(UserWarning, match="restored the bank"), pytest.raises(InputError):
        bank.prepare([bad], out, fps=30.0, workers=1, progress=False)
    assert (out / "meta.json").read_text() == meta
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad", "bank", "src"]
    bank.Bank(out).summary()
    # Killed after the second rename: the new bank is in place; the old copy is obsolete and goes.
    old.mkdir()
    (old / bank.OLD_TARGET).write_text("bank")
    shutil.copytree(out, old / "bank")
    _bank(src, out, seed=1)  # a real replacement (another seed: other inputs)
    assert not old.exists() and (out / "meta.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad", "bank", "src"]
    # An old copy that does not say where it belongs, or whose place is taken by something else, is kept.
    for name, target in (("y", None), ("z", "elsewhere")):
        keep = tmp_path / f".bank-old-{DEAD_PID}-{name}"
        (keep / "bank").mkdir(parents=True)
        if target:
            (keep / bank.OLD_TARGET).write_text(target)
            (tmp_path / target).write_text("not a bank")
    with pytest.warns(UserWarning, match="kept the bank"):
        bank.prepare([src], out, fps=30.0, workers=1, progress=False, seed=2, split=(34, 33, 33))
    assert (tmp_path / f".bank-old-{DEAD_PID}-y" / "bank").is_dir()
    assert (tmp_path / f".bank-old-{DEAD_PID}-z" / "bank").is_dir()


_KILL_BETWEEN_RENAMES = r"""
import os, signal, sys
from imupose.data import bank
real = os.rename
def rename(a, b):
    real(a, b)
    if os.path.basename(os.path.dirname(b)).startswith(".bank-old-"):  # the old bank moved aside: SIGKILL now
        os.kill(os.getpid(), signal.SIGKILL)
os.rename = rename
bank.prepare([sys.argv[1]], sys.argv[2], fps=30.0, workers=1, progress=False, seed=5, split=(34, 33, 33))
"""


def test_prepare_really_killed_between_renames_recovered(tmp_path):
    """The same with a real SIGKILL in a child `prepare`, then a failing one: the old bank is back."""
    from helpers.cli_child import child_env

    src = tmp_path / "src"
    src.mkdir()
    for i, kind in enumerate(("walk", "wave")):
        bvh.write_smpl_bvh(synth.generate(i, kind, 1.0, 30.0), src / f"{kind}.bvh")
    out = tmp_path / "bank"
    _bank(src, out, seed=0)
    meta = (out / "meta.json").read_text()
    p = subprocess.run([sys.executable, "-c", _KILL_BETWEEN_RENAMES, str(src), str(out)], env=child_env(),
                       capture_output=True, text=True, timeout=120, check=False)
    assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]
    assert not out.exists() and any(n.name.startswith(".bank-old-") for n in tmp_path.iterdir())
    with pytest.warns(UserWarning, match="restored the bank"), pytest.raises(InputError):
        bank.prepare([tmp_path / "missing.bvh"], out, fps=30.0, workers=1, progress=False)
    assert (out / "meta.json").read_text() == meta
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bank", "src"]


def test_calibration_and_its_record_replaced_as_a_pair(work, tmp_path, monkeypatch):
    m = _model_copy(work, tmp_path)
    checkpoint.save_sigma_scale(m, 2.0)
    assert loading.load_model(m).meta["sigma_scale"] == 2.0
    real_atomic, real_record = fileio.write_text_atomic, manifest.write_model_manifest

    class Killed(BaseException):
        pass

    def kill_at(n):
        """Patches the writers so that the n-th file write of a calibration update (0: the record accepting both,
        1: calibration.json, 2: the final record) never happens, as if SIGKILL came just before it."""
        count = {"i": 0}

        def gate():
            if count["i"] == n:
                raise Killed
            count["i"] += 1

        def atomic(path, text):
            if pathlib.Path(path).name == "calibration.json":
                gate()
            return real_atomic(path, text)

        def record(root, **kw):
            gate()
            return real_record(root, **kw)

        monkeypatch.setattr(fileio, "write_text_atomic", atomic)
        monkeypatch.setattr(manifest, "write_model_manifest", record)

    for n, scale, expect in ((0, 3.0, 2.0), (1, 4.0, 2.0), (2, 5.0, 5.0)):
        kill_at(n)
        with pytest.raises(Killed):
            checkpoint.save_sigma_scale(m, scale)
        monkeypatch.undo()
        assert loading.load_model(m).meta["sigma_scale"] == expect  # the old pair or the new pair, never refused
        checkpoint.save_sigma_scale(m, expect)  # and the next write goes through as usual
    # the record still protects the file: an edit is refused
    cal = json.loads((m / "calibration.json").read_text())
    (m / "calibration.json").write_text(json.dumps({**cal, "sigma_scale": 7.0}))
    with pytest.raises(InputError, match="does not match its record"):
        loading.load_model(m)
    # a first calibration (no calibration.json yet) killed before its final record: loads without it
    m2 = tmp_path / "m2"
    shutil.copytree(work / "model", m2)
    kill_at(2)
    with pytest.raises(Killed):
        checkpoint.save_sigma_scale(m2, 1.5)
    monkeypatch.undo()
    assert loading.load_model(m2).meta["sigma_scale"] == 1.5


def _weights_with_step(work, tmp_path, step) -> pathlib.Path:
    src = tmp_path / "src"
    tmp_path.mkdir(exist_ok=True)
    shutil.copytree(work / "model", src)
    (src / manifest.MODEL_MANIFEST).unlink()
    (src / "meta.json").write_text('{"step": 1e30}' if step == "1e30" else json.dumps({"step": step}))
    return src


def test_continue_from_bad_step_refused_leaving_nothing(capsys, work, tmp_path):
    new = tmp_path / "new"
    for i, step in enumerate(["1e30", -5, "abc", 10**40, 2.5, True, [1]]):
        src = _weights_with_step(work, tmp_path / str(i), step)
        _refused(capsys, ["train", "--config", "tiny", "--workdir", new, "--continue-from", src,
                          "--set", "train.max_steps=1"], "meta.json", '"step"', cmd="train")
        assert not new.exists()
    with pytest.raises(InputError, match="meta.json"):  # the library refuses it too
        continuation.recorded_step(1e30, "x/meta.json")
    assert continuation.recorded_step(None, "m") == 0 and continuation.recorded_step(12.0, "m") == 12


def test_continue_from_other_model_leaves_nothing(capsys, work, tmp_path):
    """A failure after the run started (the layer sizes differ) leaves no metrics.jsonl, ckpt/ or lock either."""
    new = tmp_path / "new"
    _refused(capsys, ["train", "--config", "tiny", "--workdir", new, "--continue-from", work / "model",
                      "--set", "model.hidden=8", "--set", "train.max_steps=1"], "different layer sizes", cmd="train")
    assert not new.exists()


def test_empty_workdir_refused(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for w in ("", " "):
        _refused(capsys, ["train", "--config", "tiny", "--workdir", w], "--workdir", cmd="train")
    assert _listing(tmp_path) == []


# ----------------------------------------------------------------------------------------------------- class 4


def test_stream_window_memory_checked(capsys, work, tmp_path, monkeypatch):
    monkeypatch.setenv("IMUPOSE_MEMORY_BUDGET", "1G")
    stream = ["predict", "--checkpoint", work / "model", "--stream", "--input", work / "lines.jsonl"]
    _refused(capsys, stream + ["--window", "100000,100000", "--mc-samples", "1000"], "--window 100000,100000",
             "IMUPOSE_MEMORY_BUDGET", cmd="predict")
    _refused(capsys, stream + ["--window", "50000,50000", "--mc-samples", "100"], "IMUPOSE_MEMORY_BUDGET")
    _refused(capsys, stream + ["--window-seconds", "1e6,1e6"], "--window-seconds", "1000", cmd="predict")
    _refused(capsys, stream + ["--window-seconds", "1000,1000", "--mc-samples", "1000"], "IMUPOSE_MEMORY_BUDGET")
    # the library refuses it too, before any window runs
    from imupose.inference import stream as stream_lib

    with pytest.raises(InputError, match="IMUPOSE_MEMORY_BUDGET"):
        stream_lib.StreamingPredictor(loading.load_model(work / "model"), past=100_000, future=100_000,
                                      mc_samples=1000, key=jax.random.key(0))
    # a normal stream still runs
    capsys.readouterr()
    assert cli.main([str(a) for a in stream + ["--mc-samples", "1"]]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 3


def test_training_memory_check_reads_window_s(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("IMUPOSE_MEMORY_BUDGET", "1G")
    w = tmp_path / "w"
    line = _refused(capsys, ["train", "--config", "tiny", "--workdir", w, "--set", "data.window_s=100000",
                             "--set", "data.fps=10000"], "data.window_s", "IMUPOSE_MEMORY_BUDGET", cmd="train")
    assert "1000000000 frames" in line
    cfg = configs.get_config("tiny", ["data.window_s=2", "data.fps=30"])  # 60 frames: fine
    assert configs.window_frames(cfg.data) == 60
    assert not w.exists()


# ----------------------------------------------------------------------------------------------------- class 5


def test_huge_integers_in_calibration_refused(capsys, work, tmp_path):
    big = "1" + "0" * 400
    good = json.loads(json.dumps({"sigma_scale": 1.0}))
    nov = {"mean": [0.0] * 30, "precision": np.eye(30).tolist(), "median": 1.0, "alpha": 0.5}
    std = [[0.1, 0.1, 0.1]] * 15
    variants = {
        "scale": f'{{"sigma_scale": {big}}}',
        "std": json.dumps({**good, "joint_angle_std": std}).replace("0.1", big, 1),
        "median": json.dumps({**good, "novelty": nov}).replace('"median": 1.0', f'"median": {big}'),
        "alpha": json.dumps({**good, "novelty": nov}).replace('"alpha": 0.5', f'"alpha": -{big}'),
    }
    for name, text in variants.items():
        d = tmp_path / name
        d.mkdir()
        m = _model_copy(work, d, calibration=text)
        out = d / "p.npz"
        _refused(capsys, ["predict", "--checkpoint", m, "--input", work / "rec.npz", "--out", out,
                          "--mc-samples", "1"], "calibration.json", cmd="predict")
        assert not out.exists()


def test_huge_integers_in_stream_lines_refused(capsys, work, tmp_path):
    big = "1" + "0" * 400
    ori = np.tile(np.eye(3), (6, 1, 1)).tolist()
    null_ori = [None] + ori[1:]
    lines = {
        "ori": json.dumps({"ori": ori}).replace("1.0", big, 1),
        "acc_of_null": json.dumps({"ori": null_ori, "acc": [[0, 0, 0]] * 6}).replace("[0, 0, 0]", f"[{big}, 0, 0]", 1),
        "acc": json.dumps({"ori": ori, "acc": [[0, 0, 0]] * 6}).replace("0, 0]", f"0, -{big}]", 1),
    }
    for name, line in lines.items():
        f = tmp_path / f"{name}.jsonl"
        f.write_text(IDENTITY_LINE + "\n" + line + "\n")
        # --on-error stop: the bad line ends the stream with exit 2 and one error line naming it, after the pose of
        # line 1 is flushed to stdout (by default the line is reported, skipped, and the stream goes on)
        capsys.readouterr()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rc = cli.main([str(a) for a in ["predict", "--checkpoint", work / "model", "--stream", "--input", f,
                                            "--mc-samples", "1", "--on-error", "stop"]])
        out, err = capsys.readouterr()
        errors_ = [ln for ln in err.splitlines() if " error: " in ln]
        assert rc == 2 and len(errors_) == 1 and "line 2" in errors_[0] and "Traceback" not in err, (name, err)
        assert [json.loads(ln)["frame"] for ln in out.splitlines()] == [0], (name, out[:300])


def test_huge_window_seconds_refused(capsys, work, tmp_path):
    model = work / "model"
    for ws in ("1e300,0", "0,1e300", "inf,0", "nan,0", "1000.5,0", "-1,0"):
        _refused(capsys, ["predict", "--checkpoint", model, "--input", work / "rec.npz", "--out", tmp_path / "p.npz",
                          "--mode", "online", f"--window-seconds={ws}"], "--window-seconds", "finite", cmd="predict")
        _refused(capsys, ["predict", "--checkpoint", model, "--stream", "--input", work / "lines.jsonl",
                          f"--window-seconds={ws}"], "--window-seconds", cmd="predict")
        _refused(capsys, ["evaluate", "--checkpoint", model, "--data", tmp_path / "nobank", "--mode", "online",
                          f"--window-seconds={ws}"], "--window-seconds", cmd="evaluate")
    assert _listing(tmp_path) == []


# ----------------------------------------------------------------------------------------------------- class 6


def test_sigma_scale_out_of_range_refused(capsys, work, tmp_path):
    for i, s in enumerate(("1e308", "1e-320", "0", "-1", "1e5", "1e-5", '"2"', "true", "NaN")):
        d = tmp_path / str(i)
        d.mkdir()
        m = _model_copy(work, d, calibration=f'{{"sigma_scale": {s}}}')
        _refused(capsys, ["predict", "--checkpoint", m, "--input", work / "rec.npz", "--out", d / "p.npz",
                          "--mc-samples", "1"], "calibration.json", "sigma_scale", cmd="predict")
    with pytest.raises(ValueError, match="sigma scale"):
        (tmp_path / "save").mkdir()
        checkpoint.save_sigma_scale(_model_copy(work, tmp_path / "save"), 1e308)
    for ok in ("1e-4", "0.82", "1e4"):
        d = tmp_path / f"ok{ok}"
        d.mkdir()
        assert loading.load_model(_model_copy(work, d, calibration=f'{{"sigma_scale": {ok}}}')).meta[
            "sigma_scale"] == float(ok)


def test_config_and_option_ranges_at_the_boundary(capsys, tmp_path):
    w = tmp_path / "w"
    for key, value in (("noise_deg", "1e300"), ("noise_deg", "91"), ("impulse_deg", "1e300"),
                       ("drift_deg_per_s", "1e300"), ("mounting_deg", "181"), ("noise_deg", "-1")):
        _refused(capsys, ["train", "--config", "tiny", "--workdir", w, "--set", f"data.augment.{key}={value}"],
                 f"--set data.augment.{key}", cmd="train")
    assert configs.get_config("tiny", ["data.augment.noise_deg=2", "data.augment.mounting_deg=3"])
    src = tmp_path / "src"
    src.mkdir()
    for split in ("1e308,1e308,1e308", "inf,0,0", "nan,1,1", "0,0,0", "101,0,0", "-1,50,50"):
        line = _refused(capsys, ["prepare", src, "--out", tmp_path / "b", f"--split={split}"], "--split",
                        cmd="prepare")
        assert "NaN" not in line.replace(split, "")  # the reason, not "cannot convert float NaN to integer"
    line = _refused(capsys, ["prepare", src, "--out", tmp_path / "b", "--seed", "2147483648"], "--seed",
                    cmd="prepare")
    assert "<= 2147483647, got 2147483648" in line
    line = _refused(capsys, ["prepare", src, "--out", tmp_path / "b", "--seed", "9" * 400], "--seed")
    assert len(line) < 300
    assert _listing(tmp_path) == ["src"]
    assert not w.exists()


def test_refusals_in_a_child_stay_under_the_budget(tmp_path, work):
    """One of the cases above end to end in a child process: its peak memory stays under the 1G budget."""
    from helpers.cli_child import assert_refused, run_cli

    res = run_cli(["predict", "--checkpoint", work / "model", "--stream", "--input", work / "lines.jsonl",
                   "--window", "100000,100000", "--mc-samples", "1000"], cwd=tmp_path)
    assert_refused(res, "IMUPOSE_MEMORY_BUDGET", cmd="predict")
