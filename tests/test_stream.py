"""Streaming predictor: bounded buffer, frame order, equivalence with direct model calls, line streams."""

import dataclasses
import functools
import io
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imupose.io import sensor_calibration as calibration
from imupose.training import checkpoint
from imupose.core import configs
from imupose.geometry import features, rotations, skeleton
from imupose.inference import mc_dropout as infer, stream
from imupose.network import model
from imupose.simulation import sensors, synth
from imupose.core.errors import InputError

PRED = np.asarray(skeleton.PREDICTED_JOINTS)


@pytest.fixture(scope="module")
def tiny():
    cfg = configs.get_config("tiny")
    return cfg, model.init(jax.random.key(0), cfg.model)


@pytest.fixture(scope="module")
def tiny_rate():
    cfg = configs.get_config("tiny", ["data.input_kind=pitchroll3", "data.use_rate=true"])
    return cfg, model.init(jax.random.key(1), cfg.model)


@pytest.fixture(scope="module")
def frames():
    motion = synth.generate(3, "mixed", 1.0, 60.0)
    return np.asarray(sensors.synthesize(motion.rot, 60.0).ori, np.float32)  # (60, 6, 3, 3)


def _stream(pred, ori, check_buffer=True):
    out = []
    for t in range(ori.shape[0]):
        out += pred.push(ori[t])
        if check_buffer:
            assert pred.buffered <= pred.past + pred.stride + pred.future
    return out, pred.flush()


@functools.cache
def _apply(cfg):
    return jax.jit(functools.partial(model.apply, config=cfg.model, deterministic=True))


def _direct(cfg, params, ori, a, b):
    """Deterministic model output (pose (n, 24, 3) as the stream builds it, sigma (n, 45)) of frames [a, b)."""
    x = features.model_inputs(jnp.asarray(ori[a:b]), cfg.data, cfg.data.fps)
    out = _apply(cfg)(params, x[None])
    r15 = features.targets_to_rotations(out.mean[0], cfg.data.output_kind)
    pose = np.zeros((b - a, 24, 3), np.float32)
    pose[:, PRED] = np.asarray(rotations.so3_log(r15))
    return pose, np.asarray(out.sigma[0])


def test_bounded_buffer_frame_order_and_latency(tiny, frames):
    T = 29
    pred = stream.StreamingPredictor(tiny, past=8, future=5, stride=6, mc_samples=1)  # shape shared below
    live, tail = _stream(pred, frames[:T])
    results = live + tail
    assert [r.frame_index for r in results] == list(range(T))
    assert pred.buffered == pred.past + pred.stride + pred.future
    assert all(r.latency_frames <= pred.stride + pred.future - 1 for r in live)
    for r in results:
        assert r.pose.shape == (24, 3) and r.sigma.shape == (15, 3)
        unpredicted = np.setdiff1d(np.arange(24), PRED)
        assert np.all(r.pose[unpredicted] == 0)
        a, b = r.window
        assert b - a <= pred.past + pred.stride + pred.future
        assert r.frame_index - a >= min(r.frame_index, pred.past)  # past context, clipped at the start
        assert b - 1 - r.frame_index >= min(pred.future, T - 1 - r.frame_index)  # future, clipped at the end
    with pytest.raises(RuntimeError, match="reset"):
        pred.push(frames[0])
    pred.reset()
    assert pred.push(frames[0]) == [] and pred.frames_received == 1


@pytest.mark.slow
@pytest.mark.parametrize("which", ["tiny", "tiny_rate"])
def test_deterministic_equals_direct_call_on_each_window(which, frames, request):
    cfg, params = request.getfixturevalue(which)
    loaded = checkpoint.LoadedModel(cfg, params, {"sigma_scale": 2.0})
    T = 40  # leaves 10 frames (> stride) for flush: two clipped windows
    pred = stream.StreamingPredictor(loaded, past=8, future=5, stride=6, mc_samples=1)
    live, tail = _stream(pred, frames[:T])
    results = live + tail
    assert [r.frame_index for r in results] == list(range(T))
    cache = {}
    for r in results:
        a, b = r.window
        if (a, b) not in cache:
            cache[a, b] = _direct(cfg, params, frames, a, b)
        pose, sigma = cache[a, b]
        np.testing.assert_allclose(r.pose, pose[r.frame_index - a], atol=2e-5)
        np.testing.assert_allclose(r.sigma.reshape(-1), 2.0 * sigma[r.frame_index - a], rtol=1e-5, atol=1e-6)
    assert len({r.window for r in tail}) >= 2  # the end of the stream took more than one clipped window


@pytest.mark.slow
def test_stride_one_equals_predict_online(tiny, frames):
    cfg, _ = tiny
    T, past, future = 23, 7, 4
    live, tail = _stream(stream.StreamingPredictor(tiny, past=past, future=future, stride=1, mc_samples=1),
                         frames[:T])
    got = np.stack([r.pose for r in live + tail])
    x = features.model_inputs(jnp.asarray(frames[:T]), cfg.data, cfg.data.fps)
    p = infer.predict_online(tiny, x, num_samples=1, past=past, future=future)
    want = np.asarray(rotations.so3_log(features.targets_to_rotations(p.mean, cfg.data.output_kind)))
    np.testing.assert_allclose(got[:, PRED], want, atol=2e-5)


def test_mc_sigma_finite_positive_and_keyed(tiny, frames):
    def run(seed):
        pred = stream.StreamingPredictor(tiny, past=5, future=2, stride=3, mc_samples=3, key=jax.random.key(seed))
        live, tail = _stream(pred, frames[:14], check_buffer=False)
        return live + tail

    a, b, c = run(0), run(0), run(1)
    sig = np.stack([r.sigma for r in a])
    assert np.all(np.isfinite(sig)) and np.all(sig > 0)
    assert all(0 < r.confidence <= 1 for r in a)
    np.testing.assert_array_equal(np.stack([r.pose for r in a]), np.stack([r.pose for r in b]))
    assert not np.allclose(np.stack([r.pose for r in a]), np.stack([r.pose for r in c]))
    with pytest.raises(ValueError, match="key"):
        stream.StreamingPredictor(tiny, mc_samples=3)


def test_compiles_once_per_window_shape(tiny, frames):
    # A window shape no other test uses, so the trace counter starts at zero.
    pred = stream.StreamingPredictor(tiny, past=9, future=2, stride=5, mc_samples=1)
    _stream(pred, frames[:33])  # padded first windows, full windows, clipped flush windows
    assert pred.windows_run >= 7
    assert pred.num_traces == 1
    again = stream.StreamingPredictor(tiny, past=9, future=2, stride=5, mc_samples=1)
    _stream(again, frames[:12])
    assert again.num_traces == 1


def test_push_rejects_bad_frames(tiny):
    pred = stream.StreamingPredictor(tiny, past=2, future=1, stride=2, mc_samples=1)
    with pytest.raises(InputError, match=r"\(6, 3, 3\)"):
        pred.push(np.eye(3))
    with pytest.raises(InputError, match="NaN"):
        pred.push(np.full((6, 3, 3), np.nan))


def _lines(ori):
    out = []
    for t, R in enumerate(ori):
        if t % 2:
            out.append(",".join(f"{v:.8f}" for v in R.reshape(-1)))
        else:
            out.append(json.dumps({"ori": R.tolist()}))
    return out


def test_run_stream_json_and_csv_lines(tiny, frames):
    n = 11
    text = "# comment\n\n" + "\n".join(_lines(frames[:n])) + "\n"
    out = io.StringIO()
    summary = stream.run_stream(tiny, infile=io.StringIO(text), outfile=out, past=4, future=2, stride=3,
                                mc_samples=2, seed=0)
    rows = [json.loads(line) for line in out.getvalue().splitlines()]
    assert [r["frame"] for r in rows] == list(range(n))
    assert summary["frames"] == n and summary["poses"] == n
    for r in rows:
        assert np.shape(r["pose"]) == (24, 3) and np.shape(r["sigma"]) == (15, 3)
        assert 0 < r["confidence"] <= 1 and np.all(np.asarray(r["sigma"]) > 0)


def test_run_stream_calls_on_result_with_the_pelvis_orientation_and_latency(tiny, frames):
    n = 9
    got = []
    text = "\n".join(json.dumps({"ori": R.tolist()}) for R in frames[:n])
    out = io.StringIO()
    stream.run_stream(tiny, infile=io.StringIO(text), outfile=out, past=3, future=2, stride=2, mc_samples=1,
                      on_result=lambda r, root, lat: got.append((r, root, lat)))
    assert [r.frame_index for r, _, _ in got] == list(range(n)) == [json.loads(x)["frame"] for x in
                                                                     out.getvalue().splitlines()]
    for r, root, lat in got:
        np.testing.assert_allclose(root, frames[r.frame_index, skeleton.ROOT_SENSOR], atol=1e-6)
        assert 0 <= lat < 60


def test_run_stream_applies_calibration(tiny, frames):
    rng = np.random.default_rng(0)
    R_T_I = np.asarray(rotations.so3_exp(rng.normal(size=(6, 3)).astype(np.float32)), np.float64)
    R_B_S = np.asarray(rotations.so3_exp(rng.normal(size=(6, 3)).astype(np.float32)), np.float64)
    cal = calibration.SensorCalibration(R_T_I=R_T_I, R_B_S=R_B_S)
    seg = frames[:9].astype(np.float64)
    raw = np.einsum("sji,tsjk,skl->tsil", R_T_I, seg, R_B_S)  # R_I_S = R_T_I^T R_T_B R_B_S

    def run(ori, cal_):
        out = io.StringIO()
        text = "\n".join(json.dumps({"ori": R.tolist()}) for R in ori)
        stream.run_stream(tiny, infile=io.StringIO(text), outfile=out, past=2, future=1, stride=2,
                          mc_samples=1, seed=0, calibration=cal_)
        return np.array([json.loads(line)["pose"] for line in out.getvalue().splitlines()])

    np.testing.assert_allclose(run(raw, cal), run(seg, None), atol=1e-4)


@pytest.mark.parametrize("bad, match", [
    ("1,2,3", "expected 54"),
    ('{"ori": [1, 2]', "invalid JSON"),
    ('{"acc": []}', '"ori"'),
    ('{"ori": [[1, 2, 3]]}', "shape"),
    (",".join(["x"] * 54), "not a number"),
    (",".join(["2"] * 54), "not a rotation"),
])
def test_run_stream_bad_line_names_line_number(tiny, frames, bad, match):
    lines = _lines(frames[:2]) + [bad] + _lines(frames[2:4])
    out, err = io.StringIO(), io.StringIO()
    with pytest.raises(InputError, match=f"line 3: .*{match}"):
        stream.run_stream(tiny, infile=io.StringIO("\n".join(lines)), outfile=out, past=2, future=1,
                          stride=2, mc_samples=1, seed=0, on_error="stop", errfile=err)
    # stop: the two frames before the bad line still come out (flushed), nothing after it
    assert [json.loads(x)["frame"] for x in out.getvalue().splitlines()] == [0, 1]


def test_run_stream_skips_a_bad_line_reports_it_and_flushes_every_pose(tiny, frames):
    n = 12
    lines = _lines(frames[:n])
    lines.insert(5, '{"ori": [1, 2]')  # line 6
    lines.insert(9, "1,2,3")  # line 10
    out, err = io.StringIO(), io.StringIO()
    summary = stream.run_stream(tiny, infile=io.StringIO("\n".join(lines)), outfile=out, past=4, future=2,
                                stride=3, mc_samples=1, seed=0, errfile=err)
    rows = [json.loads(x) for x in out.getvalue().splitlines()]
    assert [r["frame"] for r in rows] == list(range(n))  # every good frame, the buffered ones at the end included
    assert summary["skipped"] == 2 and summary["poses"] == n
    msgs = err.getvalue().splitlines()
    assert any("skipped line 6: invalid JSON" in m for m in msgs), msgs
    assert any("skipped line 10: expected 54" in m for m in msgs), msgs


def test_run_stream_reports_a_missing_sensor_once_when_it_goes_and_comes_back(tiny, frames):
    lines = []
    for t, R in enumerate(frames[:14]):
        ori = R.tolist()
        if 4 <= t < 9:
            ori[2] = None  # left lower leg gives nothing for frames 4-8
        lines.append(json.dumps({"ori": ori}))
    out, err = io.StringIO(), io.StringIO()
    stream.run_stream(tiny, infile=io.StringIO("\n".join(lines)), outfile=out, past=4, future=2, stride=3,
                      mc_samples=1, seed=0, errfile=err)
    msgs = err.getvalue()
    assert msgs.count("no data from left_lower_leg") == 1 and "frame 4)" in msgs
    assert msgs.count("left_lower_leg back") == 1 and "frame 9)" in msgs
    rows = [json.loads(x) for x in out.getvalue().splitlines()]
    assert [r["sensor_present"][2] for r in rows] == [not 4 <= t < 9 for t in range(14)]


def test_run_stream_prints_its_speed_periodically_and_at_the_end(tiny, frames, monkeypatch):
    clock = {"t": 0.0}
    monkeypatch.setattr(stream.time, "perf_counter", lambda: clock["t"])

    def lines():  # one frame every 1/60 s of the fake clock
        for line in _lines(frames[:30]):
            clock["t"] += 1 / 60
            yield line

    out, err = io.StringIO(), io.StringIO()
    summary = stream.run_stream(tiny, infile=lines(), outfile=out, past=4, future=2, stride=3, mc_samples=1,
                                errfile=err, report_every_s=0.2)
    msgs = [m for m in err.getvalue().splitlines() if "poses/s" in m]
    assert len(msgs) >= 2, msgs  # every 0.2 s of the 0.5 s stream, and the final line
    final = msgs[-1]
    assert final.startswith("imupose predict --stream: 30 poses in 0.5 s, 60.0 poses/s"), final
    # a pose waits for future + stride - 1 later frames at most: 4 frames = 67 ms on this clock (median 33 ms)
    m = re.search(r"latency median (\d+) ms / p90 (\d+) ms \(frame arrival to pose out\), window "
                  r"(\d\.\d\d) s \+ (\d\.\d\d) s", final)
    assert m, final
    assert 0 <= int(m.group(1)) <= int(m.group(2)) <= 67
    assert (float(m.group(3)), float(m.group(4))) == (round(4 / 60, 2), round(2 / 60, 2))
    assert summary["latency_ms_p90"] <= 67 and summary["poses_per_s"] == pytest.approx(60.0)


def test_measure_reports_rates(tiny):
    r = stream.measure(tiny, seconds=0.5, past=4, future=2, stride=3, mc_samples=2)
    assert r["stride"] == 3 and r["poses_per_s"] > 0 and r["compute_ms_per_window"] > 0
    assert r["latency_ms_max"] >= r["latency_ms_mean"] >= 1e3 * 5 / 60


@pytest.mark.slow
def test_stored_novelty_widens_streamed_sigma(tiny, frames):
    """A LoadedModel's novelty term multiplies each streamed sigma by max(d, 1)^alpha of that frame's input."""
    from imupose.inference import novelty

    cfg, params = tiny
    T = 30
    x = np.asarray(features.model_inputs(jnp.asarray(frames[:T]), cfg.data, cfg.data.fps))
    stats = novelty.fit_stats(np.random.default_rng(0).normal(size=(200, x.shape[-1])) * 0.1 + x.mean(0))
    nov = dataclasses.replace(stats, alpha=np.float32(0.7))
    plain = checkpoint.LoadedModel(cfg, params, {"sigma_scale": 1.5})
    widened = checkpoint.LoadedModel(cfg, params, {"sigma_scale": 1.5, "novelty": nov})
    def sigmas(model):
        live, tail = _stream(stream.StreamingPredictor(model, past=6, future=3, stride=4, mc_samples=1), frames[:T])
        return [r.sigma for r in live + tail]

    a, b = sigmas(plain), sigmas(widened)
    f = np.asarray(novelty.factor(nov, x))
    assert f.max() > 1.5  # the test is not vacuous
    for t in range(T):
        np.testing.assert_allclose(b[t], f[t] * a[t], rtol=1e-5)


def test_warm_up_compiles_without_touching_the_stream(tiny, frames):
    pred = stream.StreamingPredictor(tiny, past=5, future=3, stride=4, mc_samples=1)
    assert pred.warm_up() > 0
    traces = pred.num_traces
    assert pred.frames_received == 0 and pred.buffered == 0
    out, rest = _stream(pred, frames[:12])
    assert [r.frame_index for r in out + rest] == list(range(12))
    assert pred.num_traces == traces  # the real windows reuse the warm-up's compilation


def test_stored_joint_scales_widen_each_joints_streamed_sigma(tiny, frames):
    """Per-joint factors (calibration.json's joint_scales) multiply each joint's streamed sigma, and offline
    prediction applies the same factors."""
    cfg, params = tiny
    T = 20
    g = np.linspace(0.5, 3.0, 15)
    plain = checkpoint.LoadedModel(cfg, params, {"sigma_scale": 1.5})
    joints = checkpoint.LoadedModel(cfg, params, {"sigma_scale": 1.5, "joint_scales": g})

    def sigmas(model):
        live, tail = _stream(stream.StreamingPredictor(model, past=6, future=3, stride=4, mc_samples=1), frames[:T])
        return np.stack([r.sigma for r in live + tail])

    a, b = sigmas(plain), sigmas(joints)
    np.testing.assert_allclose(b, a * g[None, :, None], rtol=1e-5)
    x = features.model_inputs(jnp.asarray(frames[:T]), cfg.data, cfg.data.fps)[None]
    off_a = infer.predict_offline(plain, x, num_samples=1).sigma[0]
    off_b = infer.predict_offline(joints, x, num_samples=1).sigma[0]
    np.testing.assert_allclose(np.asarray(off_b), np.asarray(off_a) * np.repeat(g, 3), rtol=1e-5)
