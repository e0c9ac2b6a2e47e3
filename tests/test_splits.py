"""Splits that never move a clip when others are added (imupose.data.splits), and `prepare --splits-from`."""

import json
import tarfile

import numpy as np
import pytest

from imupose.core import errors
from imupose.data import bank, splits
from imupose.io import bvh
from imupose.io.motion import Motion

from helpers.motions import random_motion

ARCHIVES = {"ds2": "bandai-namco-ds2/ds2_bvh.tar.xz", "ds1": "bandai-namco-ds1/ds1_bvh.tar.xz",
            "ds3": "cmu-subsets/ds3_cmu_bvh.tar.xz"}


@pytest.fixture(scope="module")
def member_names(request):
    """{set: bank-style sequence names} of the three archives' BVH members (listed, not parsed)."""
    shared = request.getfixturevalue("shared_data")
    out = {}
    for k, rel in ARCHIVES.items():
        path = shared / rel
        with tarfile.open(path) as tf:
            out[k] = [f"{path}:{m.name}" for m in tf if m.isfile() and m.name.endswith(".bvh")]
    return out


def _by_key(names, ids):
    return {splits.split_key(n): splits.SPLITS[int(i)] for n, i in zip(names, ids)}


def test_rule_proportions_and_seed():
    names = [f"clip_{i}.bvh" for i in range(4000)]
    s = splits.assign_splits(names, (70, 20, 10), seed=0)
    np.testing.assert_allclose(np.bincount(s) / len(s), [0.7, 0.2, 0.1], atol=0.025)
    np.testing.assert_array_equal(s, splits.assign_splits(names, (70, 20, 10), seed=0))
    assert not np.array_equal(s, splits.assign_splits(names, (70, 20, 10), seed=1))
    assert splits.split_key("/x/y/a.tar.xz:data/c.bvh") == "data/c.bvh"
    assert splits.split_key("/x/y/c.bvh") == "c.bvh"


def test_rule_never_moves_a_clip_when_names_are_added():
    names = [f"take_{i:04d}.bvh" for i in range(3000)]
    small = _by_key(names[:500], splits.assign_splits(names[:500]))
    big = _by_key(names, splits.assign_splits(names))
    assert all(big[k] == v for k, v in small.items())


def test_small_banks_have_every_split():
    for n in (3, 4, 5, 7):
        s = splits.assign_splits([f"m{i}" for i in range(n)], (70, 20, 10))
        assert set(s.tolist()) == {0, 1, 2}, n
    s = splits.assign_splits(["a", "b", "c"], (100, 0, 0))
    assert s.tolist() == [0, 0, 0]  # a zero weight stays empty


@pytest.mark.slow
def test_archive_names_keep_their_split_as_sets_are_added(member_names):
    """ds2 alone, ds2 + ds1, ds2 + ds1 + ds3: every clip keeps its split, by the rule and with the record."""
    ds2, ds1, ds3 = member_names["ds2"], member_names["ds1"], member_names["ds3"]
    assert (len(ds2), len(ds1), len(ds3)) == (2902, 165, 107)
    for recorded in ({}, splits.shipped_splits()):
        runs = [_by_key(ns, splits.resolve_splits(ns, recorded=recorded)[0]) for ns in (ds2, ds2 + ds1, ds2 + ds1 + ds3)]
        for small, big in zip(runs, runs[1:]):
            assert all(big[k] == v for k, v in small.items())
    # the record: the shipped models' bank (all 3,067 Bandai clips, 294 of ds2 in test) and the CMU takes
    # (subject 69 by the rule; the held-out people 60, 61 and 94 all in test)
    rec = splits.shipped_splits()
    ids, n_rec = splits.resolve_splits(ds2 + ds1 + ds3, recorded=rec)
    assert n_rec == 3067 + 107
    got = _by_key(ds2 + ds1 + ds3, ids)
    assert sum(1 for k in got if "dataset-2_" in k and got[k] == "test") == 294
    s69 = {got[splits.split_key(n)] for n in ds3 if "/subject69_" in n}
    held = {got[splits.split_key(n)] for n in ds3 if "/subject69_" not in n}
    assert s69 == {"train", "val", "test"} and held == {"test"}
    by_rule = splits.assign_splits([splits.split_key(n) for n in ds3 if "/subject69_" in n])
    assert [got[splits.split_key(n)] for n in ds3 if "/subject69_" in n] == [splits.SPLITS[i] for i in by_rule]
    # the old sorted cut moved clips: adding ds1 to ds2 changed ds2 clips' splits (the bug this fixes)
    assert any(got[k] != v for k, v in _by_key(ds2, splits.cut_splits([splits.split_key(n) for n in ds2])).items())


def _write_clips(folder, names, T=4):
    folder.mkdir(exist_ok=True)
    for i, n in enumerate(names):
        m = random_motion(T=T, seed=i, fps=30.0, name=n)
        bvh.write_smpl_bvh(Motion(rot=m.rot, fps=30.0, name=n, trans=m.trans), folder / f"{n}.bvh")


def test_prepare_keeps_recorded_splits_and_records_sources(tmp_path):
    src = tmp_path / "lab_a"
    _write_clips(src, [f"a{i}" for i in range(6)])
    bank.prepare([src], tmp_path / "b1", fps=30, workers=1, progress=False, splits_from="none")
    first = _by_key(bank.Bank(tmp_path / "b1").names, bank.Bank(tmp_path / "b1").split_ids)
    # a new source beside it, and a split rule that would now give other splits: recorded clips keep theirs
    src2 = tmp_path / "lab_b"
    _write_clips(src2, [f"b{i}" for i in range(6)])
    bank.prepare([src, src2], tmp_path / "b2", fps=30, workers=1, progress=False, seed=5,
                 splits_from=tmp_path / "b1")
    b2 = bank.Bank(tmp_path / "b2")
    second = _by_key(b2.names, b2.split_ids)
    assert all(second[k] == v for k, v in first.items())
    meta = json.loads((tmp_path / "b2/meta.json").read_text())
    assert {s["source"] for s in meta["sequences"]} == {"lab_a", "lab_b"}
    assert meta["settings"]["recorded_splits_used"] == 6
    # a splits file works the same, and round-trips
    splits.write_splits(tmp_path / "s.json", first)
    assert splits.read_splits(tmp_path / "s.json") == first


def test_read_splits_errors(tmp_path):
    (tmp_path / "x.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(errors.InputError, match="neither a motion bank"):
        splits.read_splits(tmp_path / "x.json")
    (tmp_path / "y.json").write_text(json.dumps({"format": splits.SPLITS_FORMAT, "splits": {"a.bvh": "holdout"}}))
    with pytest.raises(errors.InputError, match="train, val or test"):
        splits.read_splits(tmp_path / "y.json")
    with pytest.raises(errors.InputError, match="finite"):
        splits.split_weights([float("inf"), 0, 0])
    assert np.allclose(splits.split_weights([1e308, 1e308, 1e308]), 1 / 3)
