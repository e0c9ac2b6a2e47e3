"""`imupose inspect FILE [--write-map]` and the self-check at `imupose prepare` time (skip/keep, splits)."""

import json

import numpy as np
import pytest
from helpers import families

from imupose.apps import cli
from imupose.core import errors
from imupose.data import bank
from imupose.io import retarget


@pytest.fixture(scope="module")
def known():
    return families.known_motion(seconds=3.0)


def test_inspect_prints_the_detection_and_writes_a_map(known, tmp_path, capsys):
    p = tmp_path / "rig.bvh"
    p.write_text(families.family_bvh("unreal", known, unit=0.01, bind_seed=5))
    assert cli.main(["inspect", str(p), "--write-map", str(tmp_path / "map.json")]) == 0
    out, err = capsys.readouterr()
    assert "detected by structure" in out and "units      cm" in out and "up axis    +Y" in out
    assert "fps" in out and "left_elbow      lowerarm_l" in out and "self-check passed" in out
    assert "wrote the joint map" in err and str(tmp_path / "map.json") not in out  # messages on stderr
    m = retarget.load_joint_map(tmp_path / "map.json")
    assert m.joints["pelvis"] == "pelvis" and m.rest == "construct" and "left_knee" in m.twist
    # the written map, passed back, gives the same result (and inspect says so)
    assert cli.main(["inspect", str(p), "--skeleton", str(tmp_path / "map.json"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["method"] == "given" and rep["self_check"]["ok"] and rep["fps"] == 30.0


def test_inspect_unknown_structure_is_a_one_line_error(tmp_path, capsys):
    p = tmp_path / "stick.bvh"
    p.write_text("HIERARCHY\nROOT A\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation "
                 "Yrotation\nJOINT B\n{\nOFFSET 0 10 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nEnd Site\n{\n"
                 "OFFSET 0 10 0\n}\n}\n}\nMOTION\nFrames: 2\nFrame Time: 0.033333\n"
                 + ("0 " * 9 + "\n") * 2)
    assert cli.main(["inspect", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot detect the skeleton" in err and "--write-map" in err


def _swapped_map(tmp_path, known):
    """A deliberately wrong user map for the mixamo family: left and right arms swapped."""
    jm = {f"{s}_{k}": f"{'Left' if s == 'left' else 'Right'}{n}" for s in ("left", "right")
          for k, n in (("hip", "UpLeg"), ("knee", "Leg"), ("ankle", "Foot"), ("foot", "ToeBase"))}
    jm.update({f"{s}_{k}": f"{'Right' if s == 'left' else 'Left'}{n}" for s in ("left", "right")
               for k, n in (("collar", "Shoulder"), ("shoulder", "Arm"), ("elbow", "ForeArm"), ("wrist", "Hand"))})
    jm.update(pelvis="Hips", spine1="Spine", spine2="Spine1", spine3="Spine2", neck="Neck", head="Head")
    p = tmp_path / "swapped.json"
    p.write_text(json.dumps({"name": "swapped", "joints": jm, "rest": "tpose"}))
    return p


@pytest.mark.slow
def test_prepare_skips_or_keeps_a_file_failing_the_check_without_moving_other_splits(known, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for i in range(6):
        m = families.known_motion(seconds=2.0, seed=i)
        (src / f"take_{i}.bvh").write_text(families.family_bvh("mixamo", m))
    good = bank.prepare([src], tmp_path / "good", fps=30, workers=1, progress=False)
    assert good["sequences"] == 6 and not good["skipped"]
    bad_map = _swapped_map(tmp_path, known)
    with pytest.raises(errors.InputError, match="6 file.*retarget self-check failed.*left_elbow"):
        bank.prepare([src], tmp_path / "skip", fps=30, workers=1, progress=False, skeleton=str(bad_map))
    # one wrong file among good ones: write take_3 with its arm labels swapped in the file itself
    text = (src / "take_3.bvh").read_text()
    text = text.replace("LeftShoulder", "TMP").replace("RightShoulder", "LeftShoulder").replace("TMP", "RightShoulder")
    text = text.replace("LeftArm", "TMP").replace("RightArm", "LeftArm").replace("TMP", "RightArm")
    text = text.replace("LeftForeArm", "TMP").replace("RightForeArm", "LeftForeArm").replace("TMP", "RightForeArm")
    text = text.replace("LeftHand", "TMP").replace("RightHand", "LeftHand").replace("TMP", "RightHand")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for i in range(6):
        (mixed / f"take_{i}.bvh").write_text(text if i == 3 else (src / f"take_{i}.bvh").read_text())
    jm = str(tmp_path / "map.json")
    cli.main(["inspect", str(src / "take_0.bvh"), "--write-map", jm])  # the map of the good takes
    s1 = bank.prepare([mixed], tmp_path / "b1", fps=30, workers=1, progress=False, skeleton=jm)
    assert s1["sequences"] == 5 and [x["file"] for x in s1["skipped"]] == [str(mixed / "take_3.bvh")]
    assert "retarget self-check failed" in s1["skipped"][0]["reason"] and "elbow" in s1["skipped"][0]["reason"]
    s2 = bank.prepare([mixed], tmp_path / "b2", fps=30, workers=1, progress=False, skeleton=jm, on_check_fail="keep")
    assert s2["sequences"] == 6 and not s2["skipped"]
    b1, b2 = bank.Bank(tmp_path / "b1"), bank.Bank(tmp_path / "b2")
    assert b2.meta["retarget_check"]["failed_kept"] == [str(mixed / "take_3.bvh")]
    assert b1.meta["retarget_check"]["failed_skipped"] == [str(mixed / "take_3.bvh")]
    assert not b2.meta["sequences"][3]["retarget_check"]["ok"]
    assert b2.meta["sequences"][0]["retarget_check"]["ok"]
    np.testing.assert_array_equal(b1.frames(0), b2.frames(0))
    split1 = {x["name"]: x["split"] for x in b1.meta["sequences"]}
    split2 = {x["name"]: x["split"] for x in b2.meta["sequences"]}
    assert all(split2[n] == sp for n, sp in split1.items())  # skipping take_3 moved no other clip


def test_skipping_a_clip_moves_no_other_split():
    """The self-check drops a file before the splits are assigned; the per-name rule then moves no other clip."""
    names = [f"take_{i}.bvh" for i in range(40)]
    full = dict(zip(names, bank.assign_splits(names)))
    for drop in range(40):
        rest = names[:drop] + names[drop + 1:]
        assert all(full[n] == s for n, s in zip(rest, bank.assign_splits(rest))), drop
