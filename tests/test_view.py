"""`imupose view`: loading predictions for the viewer, and the page itself in headless Chromium.

The browser tests drive Debian's `chromium` with playwright (never a downloaded browser). Without a browser,
playwright or viser they skip with the reason; under CI=true that is a failure. Outside requests (anything not
served by the viewer on 127.0.0.1) are blocked and recorded: the page must need no network.
With IMUPOSE_SCREENSHOTS=DIR the screenshots of the real recording and of the demo's prediction are saved there
(docs/ holds the committed ones).
"""

import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import pytest

from imupose.apps import predict
from imupose.apps import view
from imupose.core.errors import InputError
from imupose.geometry import rotations, skeleton
from imupose.io import bvh
from imupose.simulation import sensors, synth

REPO = pathlib.Path(__file__).resolve().parents[1]
CHROMIUM = os.environ.get("IMUPOSE_CHROMIUM", "/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 1280, "height": 800}
SCENE = (slice(170, 740), slice(90, 900))  # rows, columns of the 3D view clear of the panel, notice and axes
ENV = dict(os.environ, IMUPOSE_HUGEPAGES="0", PYTHONPATH=str(REPO))


def _prediction_file(path, T=120, low=1.0, high=19.0, seed=0):
    """A prediction of a procedural walk: sigma `low` degrees for the first half of the frames, `high` after."""
    m = synth.generate(seed, "walk", T / 60.0, 60.0)
    pose = np.array(rotations.so3_log(m.rot), np.float32)
    root = pose[:, 0].copy()
    pose[:, 0] = 0.0
    sig = np.full((T, 15, 3), np.radians(low), np.float32)
    sig[T // 2:] = np.radians(high)
    pred = predict.PosePrediction(pose, sig, sig, sig * 0, np.ones(T, np.float32), root, np.ones(T, np.float32), 60.0)
    return predict.write_prediction(pred._replace(trans=predict.prediction_trans(pred)), path), m


# --- loading (no browser) ---------------------------------------------------------------------------------


def test_prediction_npz_json_and_bvh_load_as_the_same_motion(tmp_path):
    npz, m = _prediction_file(tmp_path / "p.npz")
    a = view.load_clip(npz)
    b = view.load_clip(predict.write_prediction(_read_pred(npz), tmp_path / "p.json"))
    c = view.load_clip(predict.write_prediction(_read_pred(npz), tmp_path / "p.bvh"))
    assert a.pos.shape == (120, 24, 3) and a.sigma_deg.shape == (120, 15, 3) and c.sigma_deg is None
    np.testing.assert_allclose(a.pos, b.pos, atol=1e-4)
    np.testing.assert_allclose(a.pos, c.pos, atol=2e-3)
    feet = [7, 8, 10, 11]
    np.testing.assert_allclose(a.pos[0, feet, 1].min(), 0.0, atol=1e-4)  # on the floor
    assert np.linalg.norm(a.pos[-1, 0, [0, 2]] - a.pos[0, 0, [0, 2]]) > 0.5  # walks
    np.testing.assert_allclose(a.sigma_deg[0], 1.0, rtol=1e-4)
    # the truth-free angle of the chosen joint is the model's exp-map component, in degrees
    np.testing.assert_allclose(a.angle_deg[:, 3], np.degrees(np.asarray(
        rotations.so3_log(m.rot[:, skeleton.PREDICTED_JOINTS[3]]))), atol=1e-2)


def _has_viser() -> bool:
    try:
        import viser  # noqa: F401
    except ImportError:
        return False
    return True


def _read_pred(npz) -> predict.PosePrediction:
    with np.load(npz) as z:
        return predict.PosePrediction(*(z[k] for k in predict.PosePrediction._fields[:7]), float(z["fps"]))


def test_joint_colours_follow_sigma_and_unpredicted_joints_are_grey():
    rgb = view.sigma_colors([0.0, 10.0, 40.0, np.nan])
    assert rgb.dtype == np.uint8 and rgb.shape == (4, 3)
    assert tuple(rgb[3]) == view.UNPREDICTED_RGB
    assert rgb[0, 2] > rgb[0, 1] and rgb[2, 0] > 200 and rgb[2, 2] < 100  # viridis: purple -> yellow
    assert "deg" in view.colorbar_html()


def test_colour_scale_fits_the_data_and_the_bar_says_which():
    assert view.data_scale_top(np.linspace(1.0, 2.9, 50)) == 5.0  # in-domain sigmas: 0-5 deg, not 0-20
    assert view.data_scale_top(np.linspace(1.0, 19.0, 50)) == 20.0
    assert view.data_scale_top([np.nan]) == view.SIGMA_MAX_DEG
    def spread(top):
        low, high = view.sigma_colors([1.0, 2.9], top=top).astype(int)
        return np.abs(low - high).sum()

    assert spread(5.0) > 2 * spread(view.SIGMA_MAX_DEG)  # 1 and 3 deg differ far more on the fitted scale
    bar = view.colorbar_html(5.0, "this clip's range")
    assert "colours 0-5 deg; scale: this clip's range" in bar and "red: truth" not in bar
    assert "red: truth" in view.colorbar_html(truth=True)
    assert "no sigma" in view.colorbar_html(sigma=False) and "joint sigma" not in view.colorbar_html(sigma=False)


@pytest.mark.skipif(not _has_viser(), reason="the [view] extra (viser) is not installed")
def test_chart_labels_cursor_and_scale_follow_the_file(tmp_path):
    npz, m = _prediction_file(tmp_path / "p.npz", low=1.0, high=2.5)
    plain = tmp_path / "m.bvh"
    bvh.write_smpl_bvh(m, plain)
    v = view.Viewer(0)
    try:
        v.show(view.load_clip(npz))
        assert "+-1 sigma" in v._plot.title and v.top == 5.0 and "colours 0-5 deg" in v.colorbar.content
        assert "red: truth" not in v.colorbar.content
        v.scale.value = view.SCALES[1]
        v._set_scale()
        assert v.top == view.SIGMA_MAX_DEG and "fixed 0-20 deg" in v.colorbar.content
        v._move_cursor(37, force=True)
        cur = np.asarray(v._plot.data[-1])
        assert np.flatnonzero(np.isfinite(cur)).tolist() == [37]  # the current-frame marker
        assert v._plot.series[-1]["label"] == "current frame"
    finally:
        v.stop()
    v = view.Viewer(0)
    try:
        v.show(view.load_clip(plain))
        assert "sigma" not in v._plot.title and "prediction" not in str(v._plot.series)
        assert "no sigma" in v.colorbar.content and "red: truth" not in v.colorbar.content
    finally:
        v.stop()


def test_bad_files_are_one_line_input_errors(tmp_path):
    (tmp_path / "x.npz").write_bytes(b"junk")
    np.savez(tmp_path / "k.npz", a=np.zeros(3))
    for p in (tmp_path / "missing.npz", tmp_path / "x.npz", tmp_path / "k.npz", tmp_path / "x.txt"):
        if p.name == "x.txt":
            p.write_text("hi")
        with pytest.raises(InputError):
            view.load_clip(p)


def test_view_cli_errors_exit_2(tmp_path, capsys):
    from imupose.apps import cli

    assert cli.main(["view", str(tmp_path / "nope.npz")]) == 2
    assert "file not found" in capsys.readouterr().err
    assert cli.main(["predict", "--input", "x", "--out", "y.npz", "--view"]) == 2
    assert "--view: only with --stream" in capsys.readouterr().err


# --- the page in a browser -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    missing = []
    if not os.path.exists(CHROMIUM):
        missing.append(f"no browser at {CHROMIUM} (apt-get install chromium)")
    for mod in ("playwright", "viser"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(f"python package {mod} not installed (pip install -e '.[view]')")
    if missing:
        if os.environ.get("CI") == "true":
            pytest.fail("browser tests need: " + "; ".join(missing))
        pytest.skip("browser tests need: " + "; ".join(missing))
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="imupose-chromium-")
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, args=FLAGS, headless=True,
                                                    viewport=VIEWPORT)
        ctx.outside = []

        def route(r):
            url = r.request.url
            if url.startswith(("http://127.0.0.1:", "data:", "blob:")):
                r.continue_()
            else:
                ctx.outside.append(url)
                r.abort()

        ctx.route("**/*", route)
        yield ctx
        ctx.close()
    shutil.rmtree(profile, ignore_errors=True)


class Served:
    """An `imupose` command that serves the viewer: its URL, output lines, and a clean stop by signal."""

    def __init__(self, args, stdin=None):
        self.p = subprocess.Popen([sys.executable, "-m", "imupose", *args], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, stdin=stdin, text=True, env=ENV, cwd=REPO)
        self.lines, self.url = [], None
        threading.Thread(target=self._read, daemon=True).start()
        t0 = time.time()
        while self.url is None and time.time() - t0 < 180 and self.p.poll() is None:
            time.sleep(0.1)
        if self.url is None:
            self.stop()  # leave no server behind
            pytest.fail("no URL printed:\n" + "".join(self.lines))

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line)
            m = re.search(r"(imupose view|live view)\b.*?(http://127\.0\.0\.1:\d+/)", line)
            if m and self.url is None:
                self.url = m.group(2)

    def stop(self, sig=signal.SIGTERM) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
        try:
            return self.p.wait(30)
        finally:
            if self.p.poll() is None:
                self.p.kill()


def _open(browser, url):
    page = browser.new_page()
    page.goto(url)
    page.get_by_text("joint sigma").first.wait_for(timeout=60_000)
    page.wait_for_timeout(3000)  # first WebGL frames (SwiftShader)
    close = page.locator("button.mantine-Notification-closeButton, .mantine-Notification-root button")
    if close.count():
        close.first.click()
        page.wait_for_timeout(500)
    return page


def _shot(page, path=None) -> np.ndarray:
    import io

    from matplotlib import image

    png = page.screenshot(path=path)
    if os.environ.get("IMUPOSE_DEBUG_SHOTS"):
        pathlib.Path(os.environ["IMUPOSE_DEBUG_SHOTS"], f"{time.time():.0f}.png").write_bytes(png)
    return (image.imread(io.BytesIO(png), format="png")[..., :3] * 255).astype(np.int16)


def _mask(img, rgb, tol=40):
    """Pixels of the 3D view within `tol` of colour `rgb`."""
    return np.all(np.abs(img[SCENE] - np.asarray(rgb)) < tol, axis=-1)


def _status(page) -> str:
    return page.inner_text("body")


def _wait_for(page, text: str, present: bool = True, timeout_s: float = 60.0) -> None:
    """Polls the page until `text` is (or is no longer) shown; then one more second for the 3D frame."""
    t0 = time.time()
    while (text in _status(page)) != present:
        assert time.time() - t0 < timeout_s, f"{text!r} {'never' if present else 'still'} shown: {_status(page)[:300]}"
        page.wait_for_timeout(250)
    page.wait_for_timeout(1000)


def _scene_changed(a, b) -> int:
    return int(np.count_nonzero(np.any(np.abs(a[SCENE] - b[SCENE]) > 40, axis=-1)))


VIRIDIS_LOW = view.sigma_colors([1.0])[0]
VIRIDIS_HIGH = view.sigma_colors([19.0])[0]


@pytest.mark.slow
def test_page_draws_the_skeleton_scrubs_and_colours_by_sigma(browser, tmp_path):
    npz, m = _prediction_file(tmp_path / "walk.npz")
    truth = tmp_path / "truth.bvh"
    bvh.write_smpl_bvh(m, truth)
    srv = Served(["view", str(npz), "--truth", str(truth), "--port", "0"])
    try:
        page = _open(browser, srv.url)
        a = _shot(page)
        assert "frame 0 / 119" in _status(page)
        assert "red: truth" in _status(page) and "scale: this clip's range" in _status(page)
        assert "colours 0-20 deg" in _status(page)  # sigma 1..19 deg: the fitted scale tops at 20
        assert _mask(a, VIRIDIS_LOW).sum() > 50, "joints with low sigma are drawn"
        assert _mask(a, VIRIDIS_HIGH).sum() < 10
        assert _mask(a, view.TRUTH_RGB).sum() > 50, "the truth overlay is drawn"
        slider = page.get_by_role("slider").first
        slider.focus()
        for _ in range(20):
            page.keyboard.press("ArrowRight")
        _wait_for(page, "frame 20 / 119")
        b = _shot(page)
        assert _scene_changed(a, b) > 200, "scrubbing moves the skeleton"
        page.keyboard.press("End")
        _wait_for(page, "frame 119 / 119")
        c = _shot(page)
        assert _mask(c, VIRIDIS_HIGH).sum() > 50, "joints turn yellow where sigma is high"
        assert _mask(c, VIRIDIS_LOW).sum() < 10
        page.get_by_text("play", exact=True).click()  # the checkbox's label starts playback
        _wait_for(page, "frame 119 / 119", present=False)  # play advances the frame
        page.close()
        assert browser.outside == [], f"the page requested outside resources: {browser.outside}"
    finally:
        rc = srv.stop(signal.SIGTERM)
    assert rc == 0, "".join(srv.lines)
    assert "stopped" in "".join(srv.lines)


def _jsonl_lines(seconds=4.0, seed=2):
    motion = synth.generate(seed, "walk", seconds, 60.0)
    ori = np.asarray(sensors.synthesize(motion.rot, 60.0).ori, np.float64)
    return [json.dumps({"ori": np.round(R, 6).tolist()}) + "\n" for R in ori]


@pytest.mark.slow
def test_live_view_shows_streamed_poses_with_latency(browser):
    lines = _jsonl_lines()
    srv = Served(["predict", "--stream", "--view", "--port", "0", "--checkpoint", "paper6", "--mc-samples", "2"],
                 stdin=subprocess.PIPE)
    try:
        page = _open(browser, srv.url)
        before = _shot(page)

        def feed():  # 60 frames per second, as a sensor would send them
            for line in lines:
                srv.p.stdin.write(line)
                srv.p.stdin.flush()
                time.sleep(1 / 60)
            srv.p.stdin.close()

        threading.Thread(target=feed, daemon=True).start()
        counts = []
        t0 = time.time()
        while time.time() - t0 < 240:
            m = re.search(r"live pose (\d+) \(frame \d+\), latency (\d+) ms", _status(page))
            if m:
                counts.append(int(m.group(1)))
                if counts[-1] == len(lines):
                    break
            page.wait_for_timeout(300)
        assert counts and counts[-1] == len(lines), f"poses seen: {counts[-5:]}; output: {''.join(srv.lines)[-800:]}"
        assert len(set(counts)) >= 2, "poses arrive one after another"
        after = _shot(page)
        assert _scene_changed(before, after) > 100, "the streamed pose replaces the rest pose"
        assert (_mask(after, VIRIDIS_LOW, tol=60) | _mask(after, view.sigma_colors([6.0])[0], tol=60)).sum() > 30
        page.close()
    finally:
        rc = srv.stop(signal.SIGINT)
    assert rc == 0, "".join(srv.lines)[-2000:]
    out = "".join(srv.lines)
    assert f"{len(lines)} poses from {len(lines)} frames" in out
    assert sum(1 for line in out.splitlines() if line.startswith('{"frame"')) == len(lines)  # stdout still streams


def _save_dir():
    d = os.environ.get("IMUPOSE_SCREENSHOTS")
    return None if not d else pathlib.Path(d)


def _moving_skeleton(browser, pred_file, shot_name, args=()):
    srv = Served(["view", str(pred_file), "--port", "0", *args])
    try:
        page = _open(browser, srv.url)
        a = _shot(page)
        slider = page.get_by_role("slider").first
        slider.focus()
        for _ in range(90):
            page.keyboard.press("ArrowRight")
        _wait_for(page, "frame 90 /")
        save = _save_dir()
        b = _shot(page, None if save is None else str(save / shot_name))
        colored = ~np.all(np.abs(b[SCENE] - b[SCENE].mean(axis=(0, 1))) < 30, axis=-1)
        assert colored.sum() > 500, "not blank"
        assert _scene_changed(a, b) > 200, "the skeleton moves"
        page.close()
        assert browser.outside == []
    finally:
        assert srv.stop() == 0


@pytest.mark.slow
def test_real_transpose_recording_in_the_viewer(browser, shared_data, tmp_path):
    rec = shared_data / "real-imu" / "transpose_example" / "ori.pt"
    out = tmp_path / "transpose.npz"
    r = subprocess.run([sys.executable, "-m", "imupose", "predict", "--checkpoint", "paper6", "--input", str(rec),
                        "--format", "transpose", "--out", str(out)], env=ENV, cwd=REPO, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    _moving_skeleton(browser, out, "view-transpose.png")
@pytest.mark.slow
def test_demo_prediction_in_the_viewer(browser, tmp_path):
    from imupose.apps import demo

    files = demo.write_view_files(tmp_path, seed=0)
    _moving_skeleton(browser, files["prediction"], "view-demo.png", ("--truth", str(files["truth"])))
