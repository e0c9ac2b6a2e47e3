"""Motion bank: prepare/Bank/cache/skips, splits, WindowSampler, whole_sequences, CLI."""

import json
import os

import numpy as np
import pytest

from imupose.data import bank
from imupose.apps import cli
from imupose.core import errors
from imupose.geometry import rotations_np
from imupose.io import amass, bvh
from imupose.io.motion import Motion
from helpers.motions import random_motion
from helpers.rotations import angle_deg as _angle_deg

KEYS = {"sequences", "frames", "fps", "split", "skipped"}


def _write_set(folder, lengths=(12, 30, 7), fps=30.0):
    folder.mkdir(parents=True, exist_ok=True)
    motions = []
    for i, T in enumerate(lengths):
        m = random_motion(T=T, seed=i, fps=fps, name=f"m{i}")
        bvh.write_smpl_bvh(m, folder / f"m{i}.bvh")
        motions.append(m)
    return motions


def _no_temp_dirs(parent):
    return not [p for p in os.listdir(parent) if p.startswith(".bank-")]


def test_prepare_bank_roundtrip(tmp_path):
    motions = _write_set(tmp_path / "src")
    out = tmp_path / "bank"
    s = bank.prepare([tmp_path / "src"], out, fps=60, workers=1, progress=False)
    assert set(s) == KEYS and s["skipped"] == []
    assert s["sequences"] == 3 and s["fps"] == 60.0
    assert s["frames"] == sum(2 * (m.num_frames - 1) + 1 for m in motions)
    assert sum(s["split"].values()) == 3
    b = bank.Bank(out)
    assert b.summary() == s and len(b) == 3
    assert sorted(b.split("train") + b.split("val") + b.split("test")) == [0, 1, 2]
    for i, m0 in enumerate(motions):
        m = b.motion(i)
        assert m.fps == 60.0 and m.source_fps == 30.0 and m.name.endswith(f"m{i}.bvh")
        assert _angle_deg(m.rot[::2], m0.rot).max() < 0.1  # original frames survive resampling
        np.testing.assert_allclose(m.trans[::2], m0.trans, atol=1e-4)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["sequences"][0]["skeleton"] == "smpl" and meta["sequences"][0]["source_fps"] == 30.0
    assert set(meta["joint_max_angle_deg"]) >= {"left_knee", "pelvis"}
    assert np.load(out / "quat.npy", mmap_mode="r").shape == (s["frames"], 24, 4)
    assert b.max_angles().shape == (3, 24)
    assert _no_temp_dirs(tmp_path)


def test_cache_reuse_and_rebuild(tmp_path):
    _write_set(tmp_path / "src", lengths=(10, 11))
    out = tmp_path / "bank"
    s1 = bank.prepare([tmp_path / "src"], out, workers=1, progress=False)
    t1 = os.stat(out / "meta.json").st_mtime_ns
    assert bank.prepare([tmp_path / "src"], out, workers=1, progress=False) == s1
    assert os.stat(out / "meta.json").st_mtime_ns == t1  # reused, not rewritten
    s3 = bank.prepare([tmp_path / "src"], out, fps=30, workers=1, progress=False)  # settings changed
    assert s3["frames"] == 21 and s3["fps"] == 30.0
    assert _no_temp_dirs(tmp_path)


def test_skips_and_all_fail(tmp_path):
    src = tmp_path / "src"
    _write_set(src, lengths=(9,))
    (src / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0")
    np.savez(src / "wrong.npz", foo=np.zeros(3))
    s = bank.prepare([src], tmp_path / "bank", workers=1, progress=False)
    assert s["sequences"] == 1
    reasons = {os.path.basename(x["file"]): x["reason"] for x in s["skipped"]}
    assert set(reasons) == {"broken.bvh", "wrong.npz"}
    assert "MOTION" in reasons["broken.bvh"] and "poses" in reasons["wrong.npz"]
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.bvh").write_text("nonsense")
    with pytest.raises(errors.InputError, match="no usable motion"):
        bank.prepare([bad], tmp_path / "none", workers=1, progress=False)
    assert not (tmp_path / "none").exists() and _no_temp_dirs(tmp_path)
    with pytest.raises(errors.InputError, match="no such file"):
        bank.prepare([tmp_path / "missing"], tmp_path / "none", workers=1, progress=False)
    with pytest.raises(errors.InputError, match="not a motion bank"):  # never clobber other data
        bank.prepare([src], bad, workers=1, progress=False)
    assert (bad / "x.bvh").exists()


def test_parallel_matches_serial_and_amass(tmp_path):
    src = tmp_path / "src"
    _write_set(src, lengths=(8, 9, 10))
    T = 12
    poses = np.random.default_rng(0).normal(0, 0.2, (T, 156))
    np.savez(src / "z.npz", poses=poses, trans=np.zeros((T, 3)), mocap_framerate=120.0, betas=np.zeros(10))
    s1 = bank.prepare([src], tmp_path / "b1", fps=60, workers=1, progress=False)
    s2 = bank.prepare([src], tmp_path / "b2", fps=60, workers=2, progress=False)
    assert s1 == s2 and s1["sequences"] == 4
    np.testing.assert_array_equal(np.load(tmp_path / "b1/quat.npy"), np.load(tmp_path / "b2/quat.npy"))
    b = bank.Bank(tmp_path / "b1")
    m = b.motion(b.names.index(str(src / "z.npz")))
    assert m.source_fps == 120.0 and m.num_frames == 6  # downsampled 120 -> 60
    ref = amass.read_amass(src / "z.npz")
    assert _angle_deg(m.rot, ref.rot[::2]).max() < 0.05


def test_flagged_sequences(tmp_path):
    m = random_motion(T=5, seed=0)
    rot = np.array(m.rot)
    rot[2, 18] = rotations_np.axis_angle_to_matrix(np.array([0.0, np.deg2rad(170.0), 0.0]))
    src = tmp_path / "src"
    src.mkdir()
    bvh.write_smpl_bvh(Motion(rot=rot, fps=30.0, name="big", trans=m.trans), src / "big.bvh")
    bank.prepare([src], tmp_path / "bank", workers=1, progress=False)
    meta = json.loads((tmp_path / "bank/meta.json").read_text())
    assert meta["flagged"][0]["joint"] == "left_elbow"
    assert meta["flagged"][0]["angle_deg"] == pytest.approx(170.0, abs=0.5)


def _memory_bank(lengths, seed=0):
    return bank.MemoryBank(
        [random_motion(T=T, seed=i, fps=60.0, name=f"s{i}") for i, T in enumerate(lengths)],
        split=(100, 0, 0), seed=seed,
    )


def test_window_sampler():
    mb = _memory_bank([5, 20, 45, 3, 8])
    ws = bank.WindowSampler(mb, "train", window=10, batch_size=3, seed=7)
    assert ws.num_windows == 1 + 2 + 5 + 1 + 1 and ws.num_batches() == 4
    e0 = list(ws.epoch_batches(0))
    assert len(e0) == 4
    for b in e0:
        assert b.rot.shape == (3, 10, 24, 3, 3) and b.rot.dtype == np.float32
        assert b.mask.shape == (3, 10) and b.mask.dtype == np.float32
        # padding is masked and identity; real frames come first
        assert np.all(np.diff(b.mask, axis=1) <= 0)
        pad = b.mask == 0
        np.testing.assert_array_equal(b.rot[pad], np.broadcast_to(np.eye(3, dtype=np.float32), b.rot[pad].shape))
    assert sorted(int(b.sum()) for b in np.concatenate([x.mask for x in e0])[:10]) == sorted(
        [5, 10, 10, 10, 10, 10, 10, 10, 3, 8])
    again = list(ws.epoch_batches(0))
    for a, b in zip(e0, again):
        np.testing.assert_array_equal(a.rot, b.rot)
    resumed = list(ws.epoch_batches(0, start=2))
    assert len(resumed) == 2
    np.testing.assert_array_equal(resumed[0].rot, e0[2].rot)
    e1 = list(ws.epoch_batches(1))
    assert len(e1) == 4 and not all(np.array_equal(a.rot, b.rot) for a, b in zip(e0, e1))
    # windows of long clips are real subsequences
    seq = mb.motion(2).rot
    plan = ws.plan(0)
    i, s, n = next(w for w in plan if w[0] == 2)
    np.testing.assert_array_equal(mb.frames(i, s, s + n), seq[s:s + n])
    # the paper's rule: drop clips shorter than min_length
    ws2 = bank.WindowSampler(mb, "train", window=10, batch_size=2, seed=0, min_length=8)
    assert sorted({w[0] for w in ws2.plan(0)}) == [1, 2, 4]


def test_whole_sequences():
    from imupose.data import pipeline as data

    mb = _memory_bank([5, 20, 45, 3, 8])
    batches = data.sequence_batches(mb, "train", batch_size=2, pad_multiple=1)
    assert [b.rot.shape[:2] for b in batches] == [(2, 5), (2, 20), (1, 45)]
    assert [b.mask.sum(axis=1).tolist() for b in batches] == [[3, 5], [8, 20], [45]]
    np.testing.assert_array_equal(batches[2].rot[0], mb.motion(2).rot)


def test_cli_prepare_and_info(tmp_path, capsys):
    _write_set(tmp_path / "src", lengths=(6, 9))
    out = tmp_path / "bank"
    assert cli.main(["prepare", str(tmp_path / "src" / "m0.bvh"), str(tmp_path / "src" / "m1.bvh"),
                     "--out", str(out), "--json", "--workers", "1", "--fps", "30"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert set(s) == KEYS and s["sequences"] == 2 and s["frames"] == 15 and s["fps"] == 30.0
    assert cli.main(["info", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == s
    assert cli.main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "sequences" in text and "train" in text
    assert cli.main(["info", str(tmp_path / "nobank")]) == 2
    err = capsys.readouterr().err
    assert "no such motion bank" in err and err.count("\n") == 1


def test_worker_imports_no_jax(tmp_path):
    """A spawned worker imports `bank` and parses BVH and AMASS members with NumPy only (no JAX start-up per worker)."""
    import subprocess
    import sys

    _write_set(tmp_path, lengths=(6,))
    poses = np.random.default_rng(0).normal(0, 0.2, (5, 156))
    np.savez(tmp_path / "z.npz", poses=poses, trans=np.zeros((5, 3)), mocap_framerate=120.0)
    code = (
        "import sys\n"
        "from imupose.data import bank\n"
        "for f in sys.argv[1:]:\n"
        "    name, reason, payload = bank._work((f, open(f, 'rb').read(), 'auto', 60.0))\n"
        "    assert reason is None and payload[0].shape[1:] == (24, 4), reason\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax')))\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "m0.bvh"), str(tmp_path / "z.npz")],
                         capture_output=True, text=True, check=True, env=env)
    assert out.stdout.strip() == "[]", out.stdout


def test_prepare_from_tar_xz(tmp_path):
    import tarfile

    _write_set(tmp_path / "src", lengths=(6, 7))
    arc = tmp_path / "set.tar.xz"
    with tarfile.open(arc, "w:xz") as tf:
        for n in ("m0.bvh", "m1.bvh"):
            tf.add(tmp_path / "src" / n, arcname=f"data/{n}")
    s = bank.prepare([arc], tmp_path / "bank", fps=30, workers=1, progress=False)
    assert s["sequences"] == 2 and s["frames"] == 13
    b = bank.Bank(tmp_path / "bank")
    assert b.names == [f"{arc}:data/m0.bvh", f"{arc}:data/m1.bvh"]


def test_prepare_at_the_source_rate(tmp_path):
    """`--fps source` keeps the capture rate (no resampling); files of different rates are refused."""
    motions = _write_set(tmp_path / "src")
    s = bank.prepare([tmp_path / "src"], tmp_path / "bank", fps="source", workers=1, progress=False)
    assert s["fps"] == 30.0 and s["frames"] == sum(m.num_frames for m in motions)
    b = bank.Bank(tmp_path / "bank")
    assert _angle_deg(b.motion(0).rot, motions[0].rot).max() < 0.1
    assert cli.main(["prepare", str(tmp_path / "src"), "--out", str(tmp_path / "b2"), "--fps", "source",
                     "--workers", "1", "--json"]) == 0
    _write_set(tmp_path / "src" / "fast", lengths=(9,), fps=60.0)
    with pytest.raises(errors.InputError, match="different rates"):
        bank.prepare([tmp_path / "src"], tmp_path / "bank3", fps="source", workers=1, progress=False)


def test_views_of_each_bandai_set():
    """`subsets.of_dataset` keeps one set's sequences in each of the bank's own splits (both sets in one bank)."""
    from imupose.data import subsets
    from imupose.simulation import synth

    names = [f"ds.tar.xz:data/dataset-{1 + i % 2}_walk_normal_{i:03d}.bvh" for i in range(20)]
    motions = [Motion(rot=synth.generate(i, "walk", 0.5, 30.0).rot, fps=30.0, name=n) for i, n in enumerate(names)]
    b = bank.MemoryBank(motions)
    assert subsets.dataset_of(names[0]) == "dataset-1" and subsets.dataset_of("walk.bvh") == ""
    views = {d: subsets.of_dataset(b, d) for d in ("dataset-1", "dataset-2")}
    for s in ("train", "val", "test"):
        got = views["dataset-1"].split(s) + views["dataset-2"].split(s)
        assert sorted(got) == sorted(b.split(s))
        assert all(subsets.dataset_of(b.names[i]) == "dataset-1" for i in views["dataset-1"].split(s))
