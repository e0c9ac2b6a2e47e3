"""The RTS smoother (`inference.smoothing`): less jerk on a noisy known signal, a constant one unchanged."""

import numpy as np
import pytest

from imupose.evaluation import metrics
from imupose.inference import smoothing


def _signal(T=300, fps=60.0):
    t = np.arange(T) / fps
    return np.stack([0.5 * np.sin(2 * np.pi * 0.5 * t), 0.3 * np.cos(2 * np.pi * 1.2 * t)], 1)


def test_reduces_jerk_and_error_on_a_noisy_signal():
    truth = _signal()
    rng = np.random.default_rng(0)
    sigma = np.full_like(truth, 0.03)
    sigma[100:120] = 0.3  # a stretch the model is unsure about, with large errors
    noisy = truth + sigma * rng.standard_normal(truth.shape)
    mean, post = smoothing.rts_smooth(noisy, sigma, 60.0, accel_psd=20.0)
    assert metrics.jerk(mean, 60.0) < 0.05 * metrics.jerk(noisy, 60.0)
    rmse = lambda a: float(np.sqrt(np.mean((a - truth) ** 2)))  # noqa: E731
    assert rmse(mean) < 0.5 * rmse(noisy)
    assert np.all(post <= sigma + 1e-12) and np.all(post > 0)
    assert post[110].mean() > 2 * post[50].mean()  # less certain where the measurements were


def test_keeps_a_constant_signal():
    y = np.full((50, 3), 0.7)
    mean, post = smoothing.rts_smooth(y, np.full_like(y, 0.05), 30.0, accel_psd=20.0)
    np.testing.assert_allclose(mean, y, atol=1e-9)
    assert np.all(post < 0.05)


def test_follows_confident_measurements_closely():
    truth = _signal()
    mean, _ = smoothing.rts_smooth(truth, np.full_like(truth, 1e-4), 60.0)
    np.testing.assert_allclose(mean, truth, atol=1e-3)
    with pytest.raises(ValueError):
        smoothing.rts_smooth(truth, truth[:, :1], 60.0)


@pytest.mark.slow
def test_predict_and_evaluate_smooth(tmp_path, monkeypatch):
    """`imupose predict --smooth`: same frames, less jerk, the posterior sigma as sigma; `evaluate --smooth`
    scores the smoothed predictions (jerk lower than unsmoothed, stored block present)."""
    import dataclasses
    import json

    from imupose.apps import cli
    from imupose.core import configs
    from imupose.data import pipeline as data
    from imupose.simulation import sensors, synth

    from helpers.models import write_untrained_model

    cfg = configs.get_config("tiny")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dense=8, hidden=4))
    model_dir = write_untrained_model(tmp_path, cfg)
    m = synth.generate(1, "walk", 1.5, 60.0)
    np.savez(tmp_path / "rec.npz", ori=np.asarray(sensors.synthesize(m.rot, m.fps).ori, np.float32),
             fps=np.float64(60.0))
    outs = {}
    for flag in ([], ["--smooth"]):
        out = tmp_path / f"p{len(flag)}.npz"
        assert cli.main(["predict", "--checkpoint", str(model_dir), "--input", str(tmp_path / "rec.npz"),
                         "--out", str(out), "--mc-samples", "3", *flag]) == 0
        with np.load(out) as z:
            outs[len(flag)] = {k: z[k] for k in ("pose", "sigma", "confidence")}
    raw, sm = outs[0], outs[1]
    assert sm["pose"].shape == raw["pose"].shape and np.all(sm["pose"][:, 0] == 0)
    flat = lambda p: p.reshape(len(p), -1)  # noqa: E731
    assert metrics.jerk(flat(sm["pose"]), 60.0) < 0.5 * metrics.jerk(flat(raw["pose"]), 60.0)
    assert np.all(sm["sigma"] <= raw["sigma"] + 1e-6) and np.all(sm["confidence"] >= raw["confidence"] - 1e-6)
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--stream", "--smooth"]) == 2

    bank = data.synthetic_bank(cfg, seed=3, n=10)
    monkeypatch.setattr(data, "open_bank", lambda path: bank)
    res = {}
    for flag in ([], ["--smooth"]):
        out = tmp_path / f"e{len(flag)}.json"
        assert cli.main(["evaluate", "--checkpoint", str(model_dir), "--data", "BANK", "--mc-samples", "3",
                         "--json", str(out), *flag]) == 0
        res[len(flag)] = json.loads(out.read_text())
    assert res[1]["smooth"] and not res[0]["smooth"]
    assert res[1]["jerk"] < 0.5 * res[0]["jerk"] and res[1]["jerk_truth"] == pytest.approx(res[0]["jerk_truth"])
    assert res[1]["stored"]["coverage_1sigma"] is not None and res[1]["sigma_scale_saved_to"] is None  # not stored
