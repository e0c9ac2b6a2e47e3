"""The whole path on real motion capture: shared Bandai BVH -> `imupose prepare` -> `imupose train` (tiny)."""

import json
import tarfile

import pytest

from imupose.apps import cli

NUM_CLIPS = 10


@pytest.fixture(scope="module")
def bandai_clips(tmp_path_factory, shared_data):
    tar = shared_data / "bandai-namco-ds2" / "ds2_bvh.tar.xz"
    if not tar.is_file():
        pytest.skip(f"shared Bandai archive not found at {tar}")
    out = tmp_path_factory.mktemp("bandai")
    n = 0
    with tarfile.open(tar, "r|xz") as tf:  # stream: the first members come without decompressing all
        for m in tf:
            if m.isfile() and m.name.endswith(".bvh"):
                (out / m.name.rsplit("/", 1)[-1]).write_bytes(tf.extractfile(m).read())
                n += 1
                if n == NUM_CLIPS:
                    break
    return out


@pytest.mark.slow
def test_prepare_then_train_tiny_on_bandai(bandai_clips, tmp_path, capsys):
    bank = tmp_path / "bank"
    assert cli.main(["prepare", str(bandai_clips), "--out", str(bank), "--json", "--workers", "1"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["sequences"] == NUM_CLIPS and summary["fps"] == 60.0 and not summary["skipped"]
    assert summary["split"]["train"] > 0 and summary["split"]["val"] > 0

    work = tmp_path / "w"
    rc = cli.main(["train", "--config", "tiny", "--data", str(bank), "--workdir", str(work),
                   "--set", "train.max_steps=24", "--set", "train.eval_every=8", "--set", "train.max_epochs=100"])
    assert rc == 0
    evals = [r for r in map(json.loads, (work / "metrics.jsonl").read_text().splitlines()) if r["type"] == "eval"]
    assert len(evals) == 3
    assert evals[-1]["val_loss"] < evals[0]["val_loss"], [e["val_loss"] for e in evals]
    assert (work / "ckpt").is_dir()
