"""Hardening, classes 2 (hangs), 3 (memory amplification), 5 (partial output), 6 (XML entities) and 7 (integrity of
what is loaded): crafted inputs made here; each ends in exit 2 with one line, within 60 s and the memory budget,
and nothing is written."""

import io
import json
import os
import shutil
import time
import zipfile

import numpy as np
import pytest

from helpers.cli_child import assert_refused, listing, run_cli
from helpers.bvh_text import TWO_JOINTS
from imupose.core import limits, manifest
from imupose.core.errors import InputError
from imupose.data import bank
from imupose.io import bvh, mvnx
from imupose.simulation import synth
from imupose.training import checkpoint

pytestmark = pytest.mark.slow



def _bvh(channels="6 Xposition Yposition Zposition Zrotation Xrotation Yrotation", frames=2, frame_time=0.0333,
         rows=None, chest=True) -> str:
    text = TWO_JOINTS.format(channels=channels, frames=frames, frame_time=frame_time)
    if not chest:
        text = text.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 0")
    n = 9 if channels.startswith("6") else 3
    return text + "\n".join(rows if rows is not None else [" ".join(["0"] * n)] * frames) + "\n"


def test_bvh_counts_in_process():
    for bad, match in [(_bvh(channels="-2 Xrotation"), "channel count"),
                       (_bvh(channels="-1"), "channel count"), (_bvh(channels="7 " + "Xrotation " * 7), "channel"),
                       (_bvh(channels="0", chest=False, frames=1_000_000, rows=[]), "no CHANNELS"),
                       (_bvh(frames=10_000_000, rows=["0 " * 9]), "cannot fit"),
                       (_bvh(frame_time=10000), "Frame Time"), (_bvh(frame_time=1e300), "Frame Time")]:
        t0 = time.monotonic()
        with pytest.raises(InputError, match=match):
            bvh.parse_bvh(bad, "x.bvh")
        assert time.monotonic() - t0 < 5


def test_limits_in_process(monkeypatch):
    monkeypatch.setenv("IMUPOSE_MEMORY_BUDGET", "1M")
    with pytest.raises(InputError, match="IMUPOSE_MEMORY_BUDGET"):
        limits.check_bytes(2 << 20, "x", "y")
    monkeypatch.setenv("IMUPOSE_MEMORY_BUDGET", "nonsense")
    with pytest.raises(InputError, match="IMUPOSE_MEMORY_BUDGET"):
        limits.memory_budget()
    monkeypatch.delenv("IMUPOSE_MEMORY_BUDGET")
    assert limits.memory_budget() == 4 << 30
    with pytest.raises(InputError, match="IMUPOSE_MAX_UPSAMPLE"):
        limits.check_resample(2, 1e-4, 60.0, 100, "x")
    with pytest.raises(InputError, match="positive"):
        limits.check_resample(2, float("nan"), 60.0, 100, "x")


def _zip_bomb(path, name="big.bvh", size=300 << 20):
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        with z.open(name, "w", force_zip64=True) as f:
            chunk = b"0 " * (1 << 20)
            for _ in range(size // len(chunk)):
                f.write(chunk)


def test_amplification_and_hangs_refused_by_cli(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    files = {
        "hang.bvh": _bvh(channels="-2 Xrotation"),
        "nochan.bvh": _bvh(channels="0", chest=False, frames=1_000_000, rows=[]),
        "frames.bvh": _bvh(frames=100_000_000, rows=["0 " * 9] * 2),
        "slow.bvh": _bvh(frame_time=10000),
    }
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    _zip_bomb(tmp_path / "bomb.zip")
    # an npz whose header claims 1e12 frames
    buf = io.BytesIO()
    np.save(buf, np.zeros((2, 6, 3, 3), np.float32))
    with zipfile.ZipFile(tmp_path / "claim.npz", "w") as z:
        z.writestr("ori.npy", buf.getvalue().replace(b"(2, 6", b"(1000000000000, 6"))
        z.writestr("fps.npy", _npy(np.float64(60)))
    T = 30
    np.savez(tmp_path / "rec.npz", ori=np.tile(np.eye(3, dtype=np.float32), (T, 6, 1, 1)), fps=np.float64(60.0))
    np.savez(tmp_path / "slowrec.npz", ori=np.tile(np.eye(3, dtype=np.float32), (2, 6, 1, 1)), fps=np.float64(1e-4))
    np.savez(tmp_path / "long.npz", ori=np.tile(np.eye(3, dtype=np.float32), (60_000, 6, 1, 1)), fps=np.float64(60.0))
    predict = ["predict", "--input", tmp_path / "rec.npz", "--out", out / "p.npz"]
    cases = [
        (["prepare", tmp_path / "hang.bvh", "--out", out / "b"], ["hang.bvh", "channel count"]),
        (["prepare", tmp_path / "nochan.bvh", "--out", out / "b"], ["nochan.bvh"]),
        (["prepare", tmp_path / "frames.bvh", "--out", out / "b"], ["frames.bvh"]),
        (["prepare", tmp_path / "slow.bvh", "--out", out / "b"], ["slow.bvh", "Frame Time"]),
        (["prepare", tmp_path / "bomb.zip", "--out", out / "b"], ["no usable motion"]),
        (["prepare", tmp_path / "rec.npz", "--out", out / "b", "--fps", "nan"], ["--fps"]),
        (["prepare", tmp_path / "rec.npz", "--out", out / "b", "--fps", "1e9"], ["--fps"]),
        (["predict", "--input", tmp_path / "claim.npz", "--out", out / "p.npz"], ["claim.npz", "1000000000000"]),
        (["predict", "--input", tmp_path / "slowrec.npz", "--out", out / "p.npz"], ["IMUPOSE_MAX_UPSAMPLE"]),
        (["predict", "--input", tmp_path / "long.npz", "--out", out / "p.npz", "--mc-samples", "500"],
         ["IMUPOSE_MEMORY_BUDGET", "--mc-samples"]),
        (predict + ["--mc-samples", "100000"], ["--mc-samples"]),
        (predict + ["--mc-samples", "0"], ["--mc-samples"]),
        (predict + ["--window", "100000000,30", "--mode", "online"], ["--window"]),
        (["evaluate", "--checkpoint", "paper6", "--data", out / "nobank", "--fps", "1e9"], ["--fps"]),
        (["evaluate", "--checkpoint", "paper6", "--data", out / "nobank", "--novelty-alpha", "nan"],
         ["--novelty-alpha"]),
        (["demo", "--seconds", "1e7", "--out", out / "demo"], ["--seconds"]),
        (["demo", "--seconds", "nan", "--out", out / "demo"], ["--seconds"]),
        (["train", "--config", "tiny", "--workdir", out / "w", "--set", "data.window=100000000"], ["data.window"]),
        (["train", "--config", "tiny", "--workdir", out / "w", "--set", "data.fps=nan"], ["data.fps"]),
        (["train", "--config", "tiny", "--workdir", out / "w", "--data", out / "nobank"], ["nobank"]),
    ]
    for argv, needles in cases:
        assert_refused(run_cli(argv, cwd=tmp_path), *needles)
    assert listing(out) == []


def _npy(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def test_archive_member_caps_in_process(tmp_path, monkeypatch):
    from imupose.io import archives

    _zip_bomb(tmp_path / "bomb.zip", size=8 << 20)
    monkeypatch.setenv("IMUPOSE_ARCHIVE_MEMBER_MAX", "4M")
    (got,) = list(archives.iter_members([tmp_path / "bomb.zip"]))
    assert isinstance(got, archives.Skipped) and "IMUPOSE_ARCHIVE_MEMBER_MAX" in got.reason


def test_stale_bank_temporaries_removed(tmp_path):
    good = tmp_path / "walk.bvh"
    bvh.write_smpl_bvh(synth.generate(0, "walk", 1.0, 30.0), good)
    dead = tmp_path / ".bank-tmp-999999999-abc"  # no such process (pid above the kernel's maximum)
    dead.mkdir()
    (dead / "quat.npy").write_bytes(b"x")
    live = tmp_path / f".bank-tmp-{os.getppid()}-abc"  # a running process: kept
    live.mkdir()
    legacy_old, legacy_new = tmp_path / ".bank-tmp-oldstyle", tmp_path / ".bank-tmp-newstyle"
    legacy_old.mkdir()
    legacy_new.mkdir()
    os.utime(legacy_old, (time.time() - 2 * bank.STALE_AGE_S,) * 2)
    other = tmp_path / ".bank-tmp-not-a-dir"
    other.write_text("a file is never removed")
    with pytest.warns(UserWarning, match="interrupted"):
        bank.prepare([good], tmp_path / "bank", fps=30.0, workers=1, progress=False)
    assert not dead.exists() and not legacy_old.exists()
    assert live.exists() and legacy_new.exists() and other.exists()


def test_train_writes_nothing_before_validation(tmp_path):
    res = run_cli(["train", "--config", "tiny", "--workdir", tmp_path / "w", "--init-from", tmp_path / "nothing"],
                  cwd=tmp_path)
    assert_refused(res, "nothing", cmd="train")
    res = run_cli(["train", "--config", "tiny", "--workdir", tmp_path / "w", "--set", "train.batch_size=0"],
                  cwd=tmp_path)
    assert_refused(res, "train.batch_size", cmd="train")
    assert not (tmp_path / "w").exists()


# ----------------------------------------------------------------------------------------------------- class 6

_MVNX_BODY = ("<mvnx version=\"4\"><subject label=\"s\" frameRate=\"60\"><segments><segment label=\"Pelvis\"/>"
              "</segments><frames><frame time=\"0\" index=\"0\" type=\"normal\"><orientation>&e;</orientation>"
              "</frame></frames></subject></mvnx>")


def _mvnx_variants() -> dict[str, bytes]:
    lol = "<!DOCTYPE mvnx [<!ENTITY a \"aaaaaaaaaa\"><!ENTITY e \"&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;\">]>"
    ext = "<!DOCTYPE mvnx [<!ENTITY e SYSTEM \"file:///etc/passwd\">]>"
    dtd_only = "<!DOCTYPE mvnx SYSTEM \"http://example.invalid/x.dtd\">"
    head = "<?xml version=\"1.0\" encoding=\"{}\"?>"
    out = {}
    for enc, codec in (("UTF-8", "utf-8"), ("UTF-16", "utf-16"), ("UTF-16BE", "utf-16-be"), ("UTF-32", "utf-32")):
        out[f"lol_{enc}"] = (head.format(enc) + lol + _MVNX_BODY).encode(codec)
        out[f"ext_{enc}"] = (head.format(enc) + ext + _MVNX_BODY).encode(codec)
    out["dtd_only"] = (head.format("UTF-8") + dtd_only + _MVNX_BODY.replace("&e;", "1 0 0 0")).encode()
    out["param_entity"] = (head.format("UTF-8") + "<!DOCTYPE mvnx [<!ENTITY % p \"x\">]>"
                           + _MVNX_BODY.replace("&e;", "1 0 0 0")).encode()
    return out


def test_mvnx_entities_in_process():
    for name, data in _mvnx_variants().items():
        with pytest.raises(InputError, match="DTD|entit|XML"):
            mvnx.parse_mvnx(data) if hasattr(mvnx, "parse_mvnx") else mvnx.read_mvnx_arrays(data)


def test_mvnx_entities_refused_by_cli(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    for name, data in _mvnx_variants().items():
        if name.startswith("ext_UTF-32") or name == "ext_UTF-16BE":
            continue  # same class as the others; keeps the test short
        f = tmp_path / f"{name}.mvnx"
        f.write_bytes(data)
        assert_refused(run_cli(["predict", "--input", f, "--out", out / "p.npz"], cwd=tmp_path), f.name)
    assert listing(out) == []


# ----------------------------------------------------------------------------------------------------- class 7


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    d = tmp_path_factory.mktemp("w") / "m"
    shutil.copytree(checkpoint.resolve("paper6"), d)
    return d


def _edit(base, tmp, name, fname, change):
    d = tmp / name
    shutil.copytree(base, d)
    f = d / fname
    if callable(change):
        change(f)
    else:
        f.write_text(change)
    return d


def _json_edit(key_path, value):
    def change(f):
        obj = json.loads(f.read_text())
        node = obj
        for k in key_path[:-1]:
            node = node[k]
        node[key_path[-1]] = value
        f.write_text(json.dumps(obj))
    return change


def _nan_weights(f):
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    k = sorted(arrays)[0]
    arrays[k] = arrays[k].copy()
    arrays[k].flat[0] = np.nan
    np.savez(f, **arrays)


def test_shipped_weights_are_recorded():
    for name in checkpoint.available_models():
        manifest.verify_model_files(checkpoint.resolve(name))
        assert (checkpoint.resolve(name) / manifest.MODEL_MANIFEST).is_file()


def test_integrity_refused_by_cli(tmp_path, shipped):
    out = tmp_path / "out"
    out.mkdir()
    T = 30
    rec = tmp_path / "rec.npz"
    np.savez(rec, ori=np.tile(np.eye(3, dtype=np.float32), (T, 6, 1, 1)), fps=np.float64(60.0))
    edited = {
        "dropout": ("config.json", _json_edit(("model", "dropout"), 0.9)),
        "scale": ("calibration.json", _json_edit(("sigma_scale",), 2.0)),
        "weights": ("params.npz", _nan_weights),
        "removed_cal": ("calibration.json", lambda f: f.unlink()),
    }
    cases = []
    for name, (fname, change) in edited.items():
        d = _edit(shipped, tmp_path, name, fname, change)
        cases.append((d, [fname, "record"]))
    # without the record (an edit on purpose, or older folders): the values themselves are checked
    unrecorded = {
        "neg_scale": ("calibration.json", _json_edit(("sigma_scale",), -1.0)),
        "nan_scale": ("calibration.json", lambda f: f.write_text(f.read_text().replace(
            f'"sigma_scale": {json.loads(f.read_text())["sigma_scale"]}', '"sigma_scale": NaN'))),
        "nan_alpha": ("calibration.json", _json_edit(("novelty", "alpha"), -3.0)),
        "nan_weights": ("params.npz", _nan_weights),
    }
    for name, (fname, change) in unrecorded.items():
        d = _edit(shipped, tmp_path, name, fname, change)
        (d / manifest.MODEL_MANIFEST).unlink()
        cases.append((d, [name]))
    for d, needles in cases:
        res = run_cli(["predict", "--checkpoint", d, "--input", rec, "--out", out / "p.npz"], cwd=tmp_path)
        assert_refused(res, *needles, cmd="predict")
    assert listing(out) == []
