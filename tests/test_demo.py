"""`imupose demo` end to end with a very small stand-in model."""

import json

import pytest

from imupose.apps import cli, demo


@pytest.mark.slow
def test_demo_writes_a_report(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("IMUPOSE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(demo, "FALLBACK_OVERRIDES", ("model.dense=16", "model.hidden=8", "data.window=60",
                                                     "train.max_steps=4", "train.eval_every=4"))
    monkeypatch.setattr(demo, "FALLBACK_SEQUENCES", 8)
    monkeypatch.setattr(demo.checkpoint, "available_models", lambda: [])
    out = tmp_path / "report"
    rc = cli.main(["demo", "--out", str(out), "--seconds", "2"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "report written to" in printed and str(out.resolve()) in printed
    report = json.loads((out / "metrics.json").read_text())
    for mode in ("offline", "online"):
        m = report[mode]
        assert set(m["mpjae_deg"]) >= {"distal", "tracking", "other", "all"}
        assert 0.0 <= m["coverage_1sigma"] <= 1.0
    assert "stand-in" in report["note"]
    for png in ("sigma_bands", "reliability", "sigma_vs_error", "per_joint_error"):
        assert (out / "offline" / f"{png}.png").stat().st_size > 1000
    assert report["real"]["mpjae_deg"]["all"] > 0 and "held-out" in report["real_data"]
    assert printed.index("real motion") < printed.index("procedural motion (off-domain)")
    assert printed.count("1-sigma coverage") == 2  # one per case, under the stored calibration
    from PIL import Image

    with Image.open(out / "animation.gif") as gif:
        assert gif.n_frames > 10 and gif.size[0] >= 800
    from imupose.apps import view

    clip = view.load_clip(out / "prediction.npz")
    truth = view.load_truth(out / "truth.npz")
    assert clip.sigma_deg is not None and truth.sigma_deg is None and len(clip.pos) == len(truth.pos)


def test_demo_rejects_unknown_data(tmp_path, capsys):
    rc = cli.main(["demo", "--out", str(tmp_path / "r"), "--data", "amass"])
    assert rc == 2
    assert "bandai" in capsys.readouterr().err
