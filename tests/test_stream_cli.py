"""`imupose predict --stream` / `--replay` as a user meets it: stdout carries only JSON lines (also with --view,
from the first line to the exit), a recording can be replayed through the streaming path, and the two
misleading inputs (a binary file to --stream, a BVH to predict) get a message that says what to do."""

import dataclasses
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from helpers.models import write_untrained_model
from imupose.apps import cli, predict
from imupose.core import configs
from imupose.simulation import sensors, synth

REPO = pathlib.Path(__file__).resolve().parents[1]
ENV = dict(os.environ, IMUPOSE_HUGEPAGES="0", PYTHONPATH=str(REPO))


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """(an untrained tiny model dir, a 40-frame 60 Hz recording .npz with ori and acc)."""
    root = tmp_path_factory.mktemp("small")
    cfg = configs.get_config("tiny")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dense=8, hidden=4))
    (root / "model").mkdir()
    model_dir = write_untrained_model(root / "model", cfg)
    m = synth.generate(4, "walk", 40 / 60, 60.0)
    imu = sensors.synthesize(m.rot, 60.0)
    rec = root / "rec.npz"
    np.savez(rec, ori=np.asarray(imu.ori, np.float32), acc=np.asarray(imu.acc, np.float32), fps=60.0)
    return model_dir, rec


def _json_lines(text: str) -> list[dict]:
    """Every line parsed as JSON (fails on any other line: stdout must carry nothing else)."""
    return [json.loads(line) for line in text.splitlines()]


def test_replay_streams_a_recording_through_the_streaming_path(small, capsys):
    model_dir, rec = small
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--replay", str(rec), "--replay-speed", "0",
                     "--mc-samples", "1", "--window-seconds", "0.1,0.05"]) == 0
    out, err = capsys.readouterr()
    rows = _json_lines(out)
    assert [r["frame"] for r in rows] == list(range(40))
    assert "40 poses from 40 frames" in err and "poses/s" in err and "window 0.10 s + 0.05 s" in err
    assert f"replaying {rec}" in err


def test_replay_lines_come_at_the_recordings_rate():
    clock = {"t": 0.0}
    waits = []

    def sleep(s):
        waits.append(s)
        clock["t"] += s

    rec = predict._SimpleRecording(np.tile(np.eye(3, dtype=np.float32), (5, 6, 1, 1)), 50.0, None, True, "r")
    times = [clock["t"] for _ in predict.replay_lines(rec, 1.0, clock=lambda: clock["t"], sleep=sleep)]
    np.testing.assert_allclose(times, np.arange(5) / 50.0)
    line = next(predict.replay_lines(rec._replace(), 0.0))
    assert json.loads(line)["ori"][0] == np.eye(3).tolist()


def test_replay_sends_null_for_a_sensor_the_recording_lacks():
    from imupose.io import recording

    ori = np.tile(np.eye(3, dtype=np.float32), (2, 6, 1, 1))
    present = np.array([True, True, False, True, True, True])
    rec = recording.Recording(ori=ori, fps=60.0, calibrated=True, name="r", present=present)
    obj = json.loads(next(predict.replay_lines(rec, 0.0)))
    assert obj["ori"][2] is None and obj["ori"][0] is not None


def test_stream_of_a_binary_file_says_to_use_replay(small, tmp_path, capsys):
    model_dir, _ = small
    pt = tmp_path / "ori.pt"
    pt.write_bytes(b"PK\x03\x04\x80\x02\x00\x00" + bytes(range(256)))  # a torch zip-pickle starts like this
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--stream", "--input", str(pt)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "codec" not in err
    assert "--stream reads JSON or CSV lines" in err and f"--replay {pt}" in err


def test_a_bvh_given_to_predict_points_to_prepare_and_view(tmp_path, capsys):
    bvh = tmp_path / "take.bvh"
    bvh.write_text("HIERARCHY\nROOT Hips\n{\n}\n")
    assert cli.main(["predict", "--input", str(bvh), "--out", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--format" not in err
    assert "motion capture" in err and "not IMU data" in err and "imupose prepare" in err and "imupose view" in err


def test_replay_refuses_a_negative_speed_and_input_together(small, tmp_path, capsys):
    model_dir, rec = small
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--replay", str(rec), "--replay-speed", "-1"]) == 2
    assert "--replay-speed" in capsys.readouterr().err
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--replay", str(rec), "--input", str(rec)]) == 2
    assert "--replay" in capsys.readouterr().err


def _has_viser() -> bool:
    try:
        import viser  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not _has_viser(), reason="the [view] extra (viser) is not installed")
def test_the_viewer_library_prints_nothing_on_stdout(capfd):
    from imupose.apps import view

    v = view.Viewer(0)
    v.stop()
    out, err = capfd.readouterr()
    assert out == "", out  # viser's banner box and "Server stopped" go to stderr
    assert "viser" in err


@pytest.mark.slow
@pytest.mark.skipif(not _has_viser(), reason="the [view] extra (viser) is not installed")
def test_stream_with_view_keeps_stdout_json_only_to_the_exit(small):
    """A `--view` run in a child process: stdout and stderr apart, stopped by SIGINT after the stream ended."""
    model_dir, rec = small
    p = subprocess.Popen([sys.executable, "-m", "imupose", "predict", "--checkpoint", str(model_dir), "--replay",
                          str(rec), "--replay-speed", "0", "--mc-samples", "1", "--view", "--port", "0"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=REPO)
    try:
        err = ""
        t0 = time.time()
        while "stream ended" not in err and time.time() - t0 < 120 and p.poll() is None:
            err += p.stderr.readline()
        assert "stream ended" in err, err
        time.sleep(1.0)  # the viewer's signal handler is installed right after that line
        p.send_signal(signal.SIGINT)
        out, rest = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err + rest
    rows = _json_lines(out)  # the first line to the last, including what the viewer prints when it stops
    assert [r["frame"] for r in rows] == list(range(40))
    assert "viser" in err + rest  # the library's banner went to stderr


@pytest.mark.skipif(not _has_viser(), reason="the [view] extra (viser) is not installed")
def test_view_port_below_1024_or_in_use_is_a_one_line_error(tmp_path, capsys):
    import socket

    npz = tmp_path / "p.npz"
    T = 4
    sig = np.full((T, 15, 3), 0.01, np.float32)
    pred = predict.PosePrediction(np.zeros((T, 24, 3), np.float32), sig, sig, sig, np.ones(T, np.float32),
                                  np.zeros((T, 3), np.float32), np.ones(T, np.float32), 30.0)
    predict.write_prediction(pred, npz)
    assert cli.main(["view", str(npz), "--port", "80"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--port 80: ports below 1024" in err
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        assert cli.main(["view", str(npz), "--port", str(busy)]) == 2
        err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--port {busy}: in use" in err


def test_an_uncalibrated_models_output_says_so(small, tmp_path, capsys):
    model_dir, rec = small
    out = tmp_path / "p.npz"
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--input", str(rec), "--out", str(out),
                     "--mc-samples", "1"]) == 0
    assert "no stored calibration" in capsys.readouterr().err
    with np.load(out) as z:
        assert not bool(z["sigma_calibrated"])
    assert cli.main(["predict", "--input", str(rec), "--out", str(out), "--mc-samples", "1"]) == 0  # paper6
    assert "no stored calibration" not in capsys.readouterr().err
    with np.load(out) as z:
        assert bool(z["sigma_calibrated"])
