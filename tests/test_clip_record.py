"""The clips record of a model (training/clip_record.py) and `imupose evaluate`'s contamination guard, per-source
rows and per-joint coverage."""

import dataclasses
import json

import numpy as np
import pytest

from imupose.apps import cli
from imupose.core import configs
from imupose.data import bank as bank_lib
from imupose.data import pipeline as data
from imupose.io.motion import Motion
from imupose.training import clip_record

from helpers.models import write_untrained_model

TINY = configs.get_config("tiny")
TINY = dataclasses.replace(TINY, model=dataclasses.replace(TINY.model, dense=8, hidden=4))


class _PathBank(bank_lib.MemoryBank):
    path = "/banks/two-labs"


@pytest.fixture(scope="module")
def two_lab_bank():
    """Procedural clips named as if from two folders (sources lab_a and lab_b)."""
    base = data.synthetic_bank(TINY, seed=3, n=16)  # its test split: one clip of each lab
    motions = [Motion(rot=m.rot, fps=m.fps, name=f"/data/lab_{'ab'[i % 2]}/clip{i}.bvh", trans=m.trans)
               for i, m in enumerate(base.motions)]
    return _PathBank(motions, seed=3)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return write_untrained_model(tmp_path_factory.mktemp("model"), TINY)


def test_record_inherits_and_fingerprints(tmp_path, two_lab_bank):
    parent = tmp_path / "parent"
    parent.mkdir()
    clip_record.record_training(parent, two_lab_bank)
    child = tmp_path / "child"
    child.mkdir()
    clip_record.record_training(child, two_lab_bank, inherit_from=parent)  # same bank: one entry
    rec = clip_record.read(child)
    assert len(rec["entries"]) == 1 and rec == clip_record.read(parent)
    e = rec["entries"][0]
    assert len(e["train"]) == len(two_lab_bank.split("train")) and len(e["val"]) == len(two_lab_bank.split("val"))
    assert rec["fingerprint"] == clip_record.fingerprint(e["train"] + e["val"])
    test_names = [two_lab_bank.names[i] for i in two_lab_bank.split("test")]
    assert clip_record.overlap(rec, test_names) == []
    train_names = [two_lab_bank.names[i] for i in two_lab_bank.split("train")]
    assert clip_record.overlap(rec, train_names) == train_names
    assert clip_record.record_training(tmp_path, data.synthetic_bank(TINY, seed=1, n=5)) is None  # no files: no record


def test_shipped_models_record_their_training_clips():
    from imupose.data import splits

    rec = splits.shipped_splits()
    for name in ("paper6", "pitchroll3"):
        r = clip_record.read(bank_lib.os.path.join(bank_lib.os.path.dirname(clip_record.__file__), "..", "weights",
                                                   name))
        used = clip_record.used_keys(r)
        assert used == {k for k, v in rec.items() if v != "test" and "dataset-" in k}  # the Bandai sets only
        assert sum(1 for k, v in rec.items() if v == "test" and "dataset-2_" in k) == 294


@pytest.mark.slow
def test_evaluate_guard_per_source_and_per_joint(model_dir, two_lab_bank, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(data, "open_bank", lambda path: two_lab_bank)
    base = ["evaluate", "--checkpoint", str(model_dir), "--data", "BANK", "--mc-samples", "2"]
    # no record: a warning-free run, noted in the JSON; --strict refuses
    assert cli.main(base + ["--strict"]) == 2
    assert "no clips.json" in capsys.readouterr().err
    clip_record.record_training(model_dir, two_lab_bank)
    out = tmp_path / "res.json"
    assert cli.main(base + ["--strict", "--json", str(out)]) == 0  # the test split is clean
    res = json.loads(out.read_text())
    assert res["contamination"] == {"checked": True, "fingerprint": clip_record.read(model_dir)["fingerprint"],
                                    "clips": len(two_lab_bank.split("test")), "overlap": 0, "examples": []}
    assert set(res["per_source"]) == {"lab_a", "lab_b"}
    assert sum(r["sequences"] for r in res["per_source"].values()) == res["sequences"]
    pj = res["stored"]["coverage_1sigma_per_joint"]
    assert len(pj) == 15 and "left_knee" in pj and all(0 <= v <= 1 for v in pj.values())
    assert np.mean(list(pj.values())) == pytest.approx(res["stored"]["coverage_1sigma"], abs=1e-6)
    printed = capsys.readouterr().out
    assert "1-sigma coverage per joint (stored)" in printed and "lab_a" in printed and "lab_b" in printed
    # the train split: a warning naming the overlap, and --strict refuses with one line
    n = len(two_lab_bank.split("train"))
    with pytest.warns(UserWarning, match=f"{n} of the {n} clips of the BANK train split are among those this model"):
        assert cli.main(base + ["--split", "train", "--sigma-calibration", "stored"]) == 0
    assert cli.main(base + ["--split", "train", "--strict"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
