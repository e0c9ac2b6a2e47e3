"""Frame-rate conversion: the pure functions (`geometry.rate`), and a 30 Hz model serving 60 Hz sensors."""

import dataclasses

import jax
import numpy as np
import pytest

from imupose.core import configs
from imupose.geometry import rate, rotations
from imupose.inference import rates, stream_rates
from imupose.network import model
from imupose.simulation import sensors, synth
from imupose.inference import loading
from imupose.training import checkpoint


def _motion(T, fps):
    """(T, 4, 3, 3) smooth known rotations: sinusoids of 0.3-1.1 Hz about fixed axes, up to 0.8 rad."""
    t = np.arange(T)[:, None] / fps
    f = np.array([0.3, 0.5, 0.8, 1.1])
    axes = np.array([[1, 0, 0], [0, 1, 0], [0.6, 0.8, 0], [0, 0.6, 0.8]], np.float64)
    w = (0.8 * np.sin(2 * np.pi * f * t))[..., None] * axes  # (T, 4, 3)
    return np.asarray(rotations.so3_exp(w.astype(np.float32)))


def _angle_deg(a, b):
    return np.degrees(np.asarray(rotations.geodesic_angle(a, b)))


def test_windows_in_seconds():
    assert rate.window_frames(rate.ONLINE_WINDOW_S, 60.0) == (130, 30)
    assert rate.window_frames(rate.ONLINE_WINDOW_S, 30.0) == (65, 15)
    assert rate.seconds_to_frames(1 / 3, 60.0) == 20
    with pytest.raises(ValueError):
        rate.seconds_to_frames(-1.0, 60.0)


def test_to_rate_matches_resample_rotations():
    R = _motion(121, 60.0)
    np.testing.assert_allclose(np.asarray(rate.to_rate(R, 60.0, 30.0)),
                               np.asarray(rotations.resample_rotations(R, 60.0, 30.0)), atol=1e-6)
    assert rate.num_frames_at(121, 60.0, 30.0) == 61 and rate.num_frames_at(120, 60.0, 30.0) == 60


@pytest.mark.parametrize("T", [120, 121])
def test_round_trip_60_30_60(T):
    """60 -> 30 -> 60 Hz on a known motion: one frame per original frame, within 0.35 deg (interpolating
    A sin(wt) over h = 1/30 s errs by up to A w^2 h^2 / 8 = 0.30 deg for A = 0.8 rad at 1.1 Hz); the last
    frame of an even-length clip holds the one before it (no extrapolation); the frames kept at 30 Hz come back
    unchanged."""
    R = _motion(T, 60.0)
    back = np.asarray(rate.rotations_to_frames(rate.to_rate(R, 60.0, 30.0), 30.0, T, 60.0))
    assert back.shape == R.shape
    err = _angle_deg(back, R)
    assert err[: T - 1].max() < 0.35
    assert np.all(err[-1] <= _angle_deg(R[-1], R[-2]) + 0.35)
    np.testing.assert_allclose(back[::2], R[::2], atol=1e-5)  # the kept frames come back unchanged


def test_linear_round_trip_is_exact_for_a_ramp():
    x = np.linspace(0.0, 1.0, 61, dtype=np.float32)[:, None] * np.ones((1, 3), np.float32)
    back = rate.linear_to_frames(rate.linear_to_rate(x, 60.0, 30.0), 30.0, 61, 60.0)
    np.testing.assert_allclose(back, x, atol=1e-6)
    held = rate.linear_to_frames(x[:3], 60.0, 5, 60.0)  # past the end: the last frame is held
    np.testing.assert_allclose(held[3:], np.repeat(x[2:3], 2, axis=0))


def _model_at(fps: float):
    cfg = configs.get_config("tiny", [f"data.fps={fps}"])
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dense=8, hidden=4))
    params = model.init(jax.random.key(0), cfg.model)
    return checkpoint.LoadedModel(cfg, params, {"sigma_scale": 1.0, "novelty": None})


@pytest.fixture(scope="module")
def rec60():
    m = synth.generate(1, "walk", 2.0, 60.0)
    return np.asarray(sensors.synthesize(m.rot, m.fps).ori, np.float32)


def test_model_fps_of_old_models_is_60():
    """A config written before rates were recorded (no data.fps) is a 60 Hz model; a recorded rate is kept."""
    old = configs.to_dict(configs.get_config("tiny"))
    del old["data"]["fps"]
    assert rates.model_fps(configs.from_dict(old)) == 60.0
    assert rates.model_fps(_model_at(30.0)) == 30.0


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["offline", "online"])
def test_30hz_model_on_60hz_recording(rec60, mode):
    from imupose.apps import predict

    loaded = _model_at(30.0)
    T = rec60.shape[0]
    pred = predict.predict_recording(loaded, rec60, 60.0, mode=mode, mc_samples=2)
    assert pred.fps == 60.0 and pred.pose.shape == (T, 24, 3) and pred.sigma.shape == (T, 15, 3)
    assert np.all(np.isfinite(pred.sigma)) and np.all(pred.sigma > 0) and np.all(np.isfinite(pred.pose))
    # The frames the 30 Hz model saw (every other one) carry its output unchanged; between them it is slerped.
    direct = predict.predict_recording(loaded, rec60[::2], 30.0, mode=mode, mc_samples=2)
    np.testing.assert_allclose(pred.pose[::2], direct.pose, atol=2e-4)
    np.testing.assert_allclose(pred.sigma[::2], direct.sigma, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_stream_at_60hz_with_a_30hz_model(rec60):
    loaded = _model_at(30.0)
    s = stream_rates.make_stream(loaded, fps=60.0, mc_samples=1, stride=5)
    assert isinstance(s, stream_rates.ResampledStream)
    out = []
    for t in range(rec60.shape[0]):
        out += s.push(rec60[t])
    assert len(out) > 0 and out[-1].frame_index < rec60.shape[0] - 1  # some wait for their context
    out += s.flush()
    assert [r.frame_index for r in out] == list(range(rec60.shape[0]))
    assert all(np.all(np.isfinite(r.sigma)) and r.pose.shape == (24, 3) for r in out)
    # Offline and streaming agree at the model's frames away from the window edges (dropout off).
    from imupose.apps import predict

    off = predict.predict_recording(loaded, rec60, 60.0, mc_samples=1)
    pose = np.stack([r.pose for r in out])
    assert np.isfinite(pose).all() and np.abs(pose - off.pose).max() < np.radians(20)


@pytest.mark.slow
def test_evaluate_converts_to_the_model_rate():
    """`evaluate.evaluate_model` of a 30 Hz model on a 60 Hz bank: metrics at 60 Hz over every frame."""
    from imupose.data import pipeline
    from imupose.evaluation import evaluate

    loaded = _model_at(30.0)
    bank = pipeline.synthetic_bank(configs.get_config("tiny"), seed=3, n=8)  # 60 Hz
    res, seqs = evaluate.evaluate_model(loaded, bank, "test", mc_samples=2, fit_scale=False)
    n60 = sum(bank.motion(i).num_frames for i in bank.split("test"))
    assert res["fps"] == 60.0 and res["frames"] == n60
    assert all(np.isfinite(s).all() for s in seqs.sigma) and np.isfinite(res["mpjae_deg"]["all"])
