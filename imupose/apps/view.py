"""`imupose view`: the predicted pose in 3D in the browser (a prediction file, a BVH, or live from a stream).

Built on `viser` (the optional `[view]` extra): it serves a three.js scene from Python and pushes updates to
the page over a websocket, and its client is one HTML file inside the wheel, so the page needs no network.
The server binds 127.0.0.1 only. The page shows the SMPL-24 skeleton (drag to orbit, scroll to zoom), its
joints coloured by sigma with a colour bar, play/pause and a frame slider, and for a chosen joint and
exp-map component its angle with the +-1 sigma band over time; `--truth` overlays a reference motion in red.
"""

from __future__ import annotations

import pathlib
import signal
import sys
import threading
import time
from typing import NamedTuple

import numpy as np

from imupose.apps import view_server
from imupose.core import fileio
from imupose.core.errors import InputError
from imupose.data import bank as bank_lib
from imupose.geometry import root_motion, rotations, skeleton
from imupose.io import amass, mocap

SIGMA_MAX_DEG = 20.0  # top of the sigma colour scale (degrees)
COLORMAP = "viridis"
PRED_BONE_RGB = (150, 190, 235)
TRUTH_RGB = (220, 40, 40)
UNPREDICTED_RGB = (150, 150, 150)
BONES = tuple((p, j) for j, p in enumerate(skeleton.PARENTS) if p >= 0)
COMPONENTS = ("x", "y", "z")
MAX_PLAYBACK_FPS = 30.0  # redraws per second while playing (frames are skipped above it)
INITIAL_CAMERA = (0.9, 1.25, 1.75)  # metres from the pelvis' start: the skeleton fills most of the view
CURSOR_FPS = 5.0  # chart cursor updates per second while playing (each resends the chart's data)
MIN_FPS, MAX_FPS = 1e-3, 10000.0  # frame rates the viewer accepts in a file (the CLI's --fps goes to 10000)


class Clip(NamedTuple):
    """One motion to draw, at `fps`.

    pos: (T, 24, 3) float32 world joint positions in metres (Y up), root translation included.
    angle_deg: (T, 15, 3) exp-map components of the predicted joints' local rotations (degrees).
    sigma_deg: (T, 15, 3) their sigma (degrees), or None for a motion without uncertainty (truth, BVH).
    """

    name: str
    fps: float
    pos: np.ndarray
    angle_deg: np.ndarray
    sigma_deg: np.ndarray | None


def _viser():
    try:
        import viser
    except ImportError:
        raise InputError("the viewer needs the optional viser package: pip install 'imupose[view]'") from None
    return viser


def clip_from_rotations(name: str, rot, trans, fps: float, sigma=None) -> Clip:
    """A `Clip` from (T, 24, 3, 3) local rotations (joint 0 global), (T, 3) SMPL trans (m) and (T, 15, 3) sigma
    (radians, or None)."""
    rot = np.asarray(rot, np.float32)
    rel = root_motion.joint_positions(rot)
    pelvis = np.asarray(skeleton.OFFSETS[0], np.float64) + np.asarray(trans, np.float64)
    pos = (rel + pelvis[:, None]).astype(np.float32)
    aa = np.asarray(rotations.so3_log(rot[:, list(skeleton.PREDICTED_JOINTS)]), np.float64)
    sig = None if sigma is None else np.degrees(np.asarray(sigma, np.float64)).astype(np.float32)
    return Clip(name, float(fps), pos, np.degrees(aa).astype(np.float32), sig)


def _arrays(path: pathlib.Path) -> dict:
    if path.suffix.lower() == ".json":
        obj = fileio.read_json(path, "a prediction JSON object", expect=dict)  # size and depth limits
        return {k: (v if k in ("gender", "info", "units", "joint_names") else np.asarray(v)) for k, v in obj.items()}
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise InputError(f"{path}: cannot read npz ({e})") from None
    except Exception as e:  # zipfile.BadZipFile
        raise InputError(f"{path}: cannot read npz ({type(e).__name__}: {e})") from None


def load_clip(path) -> Clip:
    """A prediction (`imupose predict` .npz/.json), an AMASS-layout .npz, or a BVH or AMC file as a `Clip`."""
    p = pathlib.Path(path)
    fileio.check_regular_file(p)
    if p.suffix.lower() in (".bvh", ".amc"):
        m = mocap.read_motion(p)
        trans = np.zeros((m.num_frames, 3), np.float32) if m.trans is None else m.trans
        return clip_from_rotations(p.name, m.rot, trans, m.fps)
    if p.suffix.lower() not in (".npz", ".json"):
        raise InputError(f"{p}: expected a prediction (.npz/.json), a .bvh or an .amc file")
    a = _arrays(p)
    sigma = a.get("sigma")
    if "poses" in a and "trans" in a:
        fps = _clip_fps(a.get("mocap_framerate", a.get("fps")), p)
        m = amass.motion_from_arrays(a["poses"], a["trans"], fps, p.name)
        rot, trans = m.rot, m.trans
    elif "pose" in a and "root" in a and "fps" in a:  # a prediction written before the AMASS keys
        fps = _clip_fps(a["fps"], p)
        if np.ndim(a["pose"]) < 1 or len(a["pose"]) == 0:
            raise InputError(f"{p}: the prediction has no frames")
        rot = np.array(rotations.so3_exp(np.asarray(a["pose"], np.float32)), np.float32)
        rot[:, 0] = np.asarray(rotations.so3_exp(np.asarray(a["root"], np.float32)))
        trans = root_motion.root_translation(rot, fps)
    else:
        raise InputError(f"{p}: not a prediction or AMASS motion (needs 'poses' and 'trans', or 'pose', 'root' "
                         f"and 'fps'; keys: {', '.join(sorted(a)) or 'none'})")
    if sigma is not None and np.shape(sigma)[1:] != (15, 3):
        sigma = None
    if len(rot) == 0:
        raise InputError(f"{p}: the motion has no frames")
    return clip_from_rotations(p.name, rot, trans, fps, sigma)


def _clip_fps(value, p: pathlib.Path) -> float:
    """The frame rate stored in a prediction or AMASS file: one number in [MIN_FPS, MAX_FPS]."""
    arr = np.asarray(value) if value is not None else np.zeros(0)
    if arr.size != 1 or arr.dtype.kind not in "iuf":
        raise InputError(f"{p}: fps must be one number, got {arr.size} value(s) of dtype {arr.dtype}")
    fps = float(arr.reshape(-1)[0])
    if not (np.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise InputError(f"{p}: fps {fps:g} is outside the viewer's range [{MIN_FPS:g}, {MAX_FPS:g}] Hz")
    return fps


def load_truth(spec, clip: str | None = None) -> Clip:
    """--truth: a BVH, AMC or AMASS .npz file, or a motion bank directory (`clip`: index or name substring)."""
    p = pathlib.Path(spec)
    if p.is_dir():
        b = bank_lib.Bank(p)
        if clip is None or str(clip).isdigit():
            i = int(clip or 0)
            if not 0 <= i < len(b):
                raise InputError(f"--truth-clip: {i} is outside the bank's {len(b)} clips")
        else:
            hits = [k for k, n in enumerate(b.names) if str(clip) in n]
            if not hits:
                raise InputError(f"--truth-clip: no clip of {p} has {clip!r} in its name")
            i = hits[0]
        m = b.motion(i)
        trans = np.zeros((m.num_frames, 3), np.float32) if m.trans is None else m.trans
        return clip_from_rotations(m.name.rsplit("/", 1)[-1], m.rot, trans, m.fps)
    c = load_clip(p)
    return c._replace(sigma_deg=None)


def joint_sigma_deg(clip: Clip) -> np.ndarray | None:
    """(T, 24) rms sigma over the 3 components per joint (degrees), NaN for the joints the model does not predict."""
    if clip.sigma_deg is None:
        return None
    out = np.full(clip.pos.shape[:2], np.nan, np.float32)
    out[:, list(skeleton.PREDICTED_JOINTS)] = np.sqrt(np.mean(np.square(clip.sigma_deg), axis=-1))
    return out


SCALES = ("this clip's range", f"fixed 0-{SIGMA_MAX_DEG:g} deg")  # the sigma colour scale choices


def sigma_colors(sig_deg, top: float = SIGMA_MAX_DEG) -> np.ndarray:
    """(..., 3) uint8 colours of sigmas in degrees (viridis over 0..top; grey where NaN)."""
    from matplotlib import colormaps

    s = np.asarray(sig_deg, np.float64)
    rgb = (colormaps[COLORMAP](np.clip(np.nan_to_num(s) / float(top), 0, 1))[..., :3] * 255).astype(np.uint8)
    rgb[np.isnan(s)] = UNPREDICTED_RGB
    return rgb


def data_scale_top(sig_deg) -> float:
    """The top of a colour scale fitted to the data: the 99th percentile of the joint sigmas (degrees), rounded up
    to 1, 2 or 5 times a power of ten, so that in-domain sigmas (1-3 deg) spread over the colours."""
    s = np.asarray(sig_deg, np.float64)
    s = s[np.isfinite(s)]
    if s.size == 0:
        return SIGMA_MAX_DEG
    p = max(float(np.percentile(s, 99)), 0.1)
    base = 10.0 ** np.floor(np.log10(p))
    return float(next(m * base for m in (1, 2, 5, 10) if m * base >= p - 1e-9))


def colorbar_html(top: float = SIGMA_MAX_DEG, scale: str | None = None, truth: bool = False,
                  sigma: bool = True) -> str:
    """An HTML colour bar of the sigma scale (0..top degrees) with its units, which scale it is, and the truth's
    colour only when a truth is drawn."""
    from matplotlib import colormaps

    truth_note = f'; <span style="color:rgb{TRUTH_RGB}">red: truth</span>' if truth else ""
    if not sigma:
        return (f'<div id="imupose-colorbar" style="font-size:12px;padding:4px 0"><b>no sigma</b> in this file '
                f"(motion only): joints drawn in one colour{truth_note}</div>")
    cmap = colormaps[COLORMAP]
    stops = ", ".join("rgb({},{},{}) {}%".format(*(int(255 * c) for c in cmap(f)[:3]), int(100 * f))
                      for f in np.linspace(0, 1, 6))
    ticks = "".join(f"<span>{v:g}</span>" for v in np.linspace(0, top, 5)[:-1])
    which = f"; scale: {scale}" if scale else ""
    return (f'<div id="imupose-colorbar" style="font-size:12px;padding:4px 0">'
            f"<b>joint sigma</b> (deg, rms of the 3 exp-map components; grey: not predicted{truth_note})"
            f'<div style="height:12px;border-radius:3px;background:linear-gradient(to right, {stops})"></div>'
            f'<div style="display:flex;justify-content:space-between">{ticks}<span>'
            f"&ge;{top:g}</span></div><div>colours 0-{top:g} deg{which}</div></div>")


def _bones(pos: np.ndarray) -> np.ndarray:
    """(23, 2, 3) bone segments of (24, 3) joint positions."""
    return np.stack([pos[[p for p, _ in BONES]], pos[[j for _, j in BONES]]], 1)


def check_port(port: int) -> None:
    """Refuses a --port that cannot be served on 127.0.0.1 with a one-line InputError (0 = any free port)."""
    import errno
    import socket

    if port == 0 or not 0 < port <= 65535:
        return  # 0: the OS picks; the range is checked by the caller
    if port < 1024:  # refused even where it would work (root): system services live there
        raise InputError(f"--port {port}: ports below 1024 are privileged (system services); use one from 1024 to "
                         f"65535, or 0 for any free port")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise InputError(f"--port {port}: in use by another program; give another port, or 0 for any "
                                 f"free one") from None
            raise InputError(f"--port {port}: cannot listen on 127.0.0.1:{port} ({e.strerror})") from None


def _quiet_library() -> None:
    """viser prints its banner box and "Server stopped" with rich on stdout whatever `verbose` says; stdout carries
    only data (the stream's JSON lines), so rich's global console writes to stderr instead."""
    try:
        import rich
    except ImportError:
        return
    rich.get_console().stderr = True


class Viewer:
    """A viser server with the skeleton scene and the controls; `show(clip, truth)` or `live_*` for streams."""

    def __init__(self, port: int = 0, title: str = "imupose"):
        _viser()
        if not 0 <= int(port) <= 65535:
            raise InputError(f"--port: expected 0..65535, got {port}")
        check_port(int(port))
        _quiet_library()
        # Only the viewer's own page may connect (403 for other origins); a failing server thread is an error.
        self.server, self._failure = view_server.start(int(port), title)
        if int(port) and self.server.get_port() != int(port):  # viser moves on to the next free port silently
            got = self.server.get_port()
            self.server.stop()
            raise InputError(f"--port {port}: in use by another program (the next free one was {got}); give "
                             f"another port, or 0 for any free one")
        self.server.scene.set_up_direction("+y")
        # Everything under /world, which `render` shifts so the camera follows the prediction's pelvis.
        self.world = self.server.scene.add_frame("/world", show_axes=False)
        self.server.scene.add_grid("/world/floor", width=40.0, height=40.0, plane="xz", cell_size=0.5,
                                   section_size=2.5)
        self.server.initial_camera.position = INITIAL_CAMERA  # close enough that the body fills the view
        self.server.initial_camera.look_at = (0.0, 0.85, 0.0)
        self._lock = threading.Lock()
        self.clip: Clip | None = None
        self.truth: Clip | None = None
        self._pred_nodes = None
        self._truth_nodes = None
        self._plot = None
        self._plot_data = None
        self._cursor_at = 0.0
        self._sig = None
        self.status = self.server.gui.add_markdown("loading...")
        self.top = SIGMA_MAX_DEG  # the colour scale's top (degrees)
        self.colorbar = self.server.gui.add_html(colorbar_html(scale=SCALES[1]))

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.get_port()}/"

    def _skeleton_nodes(self, name: str, pos, joint_rgb, bone_rgb, size: float):
        bones = self.server.scene.add_line_segments(f"/world/{name}/bones", _bones(pos), bone_rgb,
                                                    thickness=size * 0.5)
        joints = self.server.scene.add_point_cloud(f"/world/{name}/joints", pos, joint_rgb, point_size=size,
                                                   point_shape="circle", precision="float32", point_shading="flat")
        return bones, joints

    def _draw(self, nodes, pos, joint_rgb=None):
        bones, joints = nodes
        bones.points = _bones(pos)
        joints.points = np.asarray(pos, np.float32)
        if joint_rgb is not None:
            joints.colors = joint_rgb

    # --- a file ---------------------------------------------------------------------------------------

    def show(self, clip: Clip, truth: Clip | None = None) -> None:
        """Draws `clip` (and `truth`, started at the clip's first pelvis position) with play/pause and a slider."""
        if truth is not None:  # same start on the floor plan: the overlay compares poses, not start points
            shift = clip.pos[0, 0] - truth.pos[0, 0]
            shift[1] = 0.0
            truth = truth._replace(pos=truth.pos + shift)
        self.clip, self.truth = clip, truth
        self._sig = joint_sigma_deg(clip)
        gui = self.server.gui
        T = clip.pos.shape[0]
        self.play = gui.add_checkbox("play", initial_value=False)
        self.walk = gui.add_checkbox("root translation", initial_value=True,
                                     hint="off: both skeletons stay over the start point")
        self.follow = gui.add_checkbox("follow", initial_value=True, hint="the view follows the pelvis")
        self.frame = gui.add_slider("frame", min=0, max=max(T - 1, 1), step=1, initial_value=0)
        self.scale = gui.add_dropdown("sigma colours", SCALES, initial_value=SCALES[0],
                                      hint="the colour scale: fitted to this clip's sigmas, or fixed 0-20 deg")
        self.scale.on_update(lambda _e: self._set_scale())
        self._set_scale(render=False)
        names = [skeleton.JOINT_NAMES[j] for j in skeleton.PREDICTED_JOINTS]
        self.joint = gui.add_dropdown("joint", names, initial_value="left_knee")
        self.component = gui.add_dropdown("component", COMPONENTS, initial_value="x")
        self._pred_nodes = self._skeleton_nodes("prediction", clip.pos[0], self._rgb(0), PRED_BONE_RGB, 0.05)
        if truth is not None:
            self._truth_nodes = self._skeleton_nodes("truth", truth.pos[0], TRUTH_RGB, TRUTH_RGB, 0.03)
        self.frame.on_update(lambda _e: self.render(int(self.frame.value)))
        self.walk.on_update(lambda _e: self.render(int(self.frame.value)))
        self.follow.on_update(lambda _e: self.render(int(self.frame.value)))
        self.joint.on_update(lambda _e: self._update_plot())
        self.component.on_update(lambda _e: self._update_plot())
        self._update_plot()
        self.render(0)
        threading.Thread(target=self._player, daemon=True).start()

    def _set_scale(self, render: bool = True) -> None:
        """Applies the chosen colour scale (`SCALES`) and says which on the colour bar."""
        fitted = self.scale.value == SCALES[0] and self._sig is not None
        self.top = data_scale_top(self._sig) if fitted else SIGMA_MAX_DEG
        what = f"{SCALES[0]} (99th percentile of its joint sigmas)" if fitted else SCALES[1]
        self.colorbar.content = colorbar_html(self.top, what, truth=self.truth is not None,
                                              sigma=self._sig is not None)
        if render:
            self.render(int(self.frame.value))

    def _rgb(self, t: int):
        if self._sig is None:
            return np.broadcast_to(np.array(PRED_BONE_RGB, np.uint8), (24, 3)).copy()
        return sigma_colors(self._sig[t], self.top)

    def _placed(self, c: Clip, t: int) -> np.ndarray:
        pos = c.pos[min(t, len(c.pos) - 1)]
        if not self.walk.value:
            start = self.clip.pos[0, 0].copy()
            d = pos[0] - start
            d[1] = 0.0
            pos = pos - d
        return pos

    def render(self, t: int) -> None:
        """Shows frame t (and the truth at the same time)."""
        c = self.clip
        t = int(np.clip(t, 0, len(c.pos) - 1))
        with self._lock:
            pos = self._placed(c, t)
            self.world.position = (-pos[0, 0], 0.0, -pos[0, 2]) if self.follow.value else (0.0, 0.0, 0.0)
            self._draw(self._pred_nodes, pos, self._rgb(t))
            line = f"**{c.name}**  t = {t / c.fps:.2f} s, frame {t} / {len(c.pos) - 1} @ {c.fps:g} Hz"
            if self.truth is not None:
                tt = int(round(t / c.fps * self.truth.fps))
                self._draw(self._truth_nodes, self._placed(self.truth, tt))
                line += f"; truth: {self.truth.name}"
            if self._sig is not None:
                line += f"; mean joint sigma {np.nanmean(self._sig[t]):.1f} deg"
            self.status.content = line
        self._move_cursor(t)

    def _move_cursor(self, t: int, force: bool = False) -> None:
        """Moves the chart's current-frame marker to frame t (at most CURSOR_FPS times a second unless forced)."""
        if self._plot is None or self._plot_data is None:
            return
        now = time.monotonic()
        if not force and now - self._cursor_at < 1.0 / CURSOR_FPS and t != 0:
            return
        self._cursor_at = now
        data = list(self._plot_data)
        cur = np.full(len(data[0]), np.nan)
        cur[t] = data[1][t]
        data[-1] = cur
        self._plot.data = tuple(data)

    def _update_plot(self) -> None:
        c = self.clip
        k = [skeleton.JOINT_NAMES[j] for j in skeleton.PREDICTED_JOINTS].index(self.joint.value)
        d = COMPONENTS.index(self.component.value)
        t = np.arange(len(c.pos), dtype=np.float64) / c.fps
        mean = c.angle_deg[:, k, d].astype(np.float64)
        data = [t, mean]
        what = "prediction" if c.sigma_deg is not None else "motion"
        series = [{"label": "time (s)"}, {"label": f"{what} (deg)", "stroke": "rgb(40,90,200)", "width": 2}]
        bands = None
        if c.sigma_deg is not None:
            s = c.sigma_deg[:, k, d].astype(np.float64)
            data += [mean + s, mean - s]
            series += [{"label": "+1 sigma", "stroke": "rgba(40,90,200,0.3)"},
                       {"label": "-1 sigma", "stroke": "rgba(40,90,200,0.3)"}]
            bands = ({"series": (2, 3), "fill": "rgba(40,90,200,0.2)"},)
        if self.truth is not None:
            tt = np.clip(np.round(t * self.truth.fps).astype(int), 0, len(self.truth.pos) - 1)
            data.append(self.truth.angle_deg[tt, k, d].astype(np.float64))
            series.append({"label": "truth (deg)", "stroke": f"rgb{TRUTH_RGB}", "width": 1.5})
        title = f"{self.joint.value} exp-map {self.component.value} (deg)" + (
            ", prediction +-1 sigma" if c.sigma_deg is not None else f", {c.name}")
        if self.truth is not None:
            title += " and truth"
        # the current frame: one large dot on the curve, moved by `render`
        frame = int(self.frame.value) if hasattr(self, "frame") else 0
        cur = np.full(len(t), np.nan)
        cur[min(frame, len(t) - 1)] = mean[min(frame, len(t) - 1)]
        data.append(cur)
        series.append({"label": "current frame", "stroke": "rgb(230,120,0)", "width": 0,
                       "points": {"show": True, "size": 11, "fill": "rgb(230,120,0)"}})
        if self._plot is not None:
            self._plot.remove()
        self._plot_data = tuple(data)
        self._cursor_at = 0.0
        # the y range from the finite values: the cursor series is NaN but at one frame, and uPlot's own range of a
        # series with NaN comes out NaN (no axis, no curves)
        finite = np.concatenate([np.asarray(a, np.float64)[np.isfinite(a)] for a in data[1:]] or [np.zeros(1)])
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (-1.0, 1.0)
        pad = max(0.05 * (hi - lo), 0.5)
        self._plot = self.server.gui.add_uplot(tuple(data), tuple(series), title=title, bands=bands, aspect=1.6,
                                              scales={"x": {"time": False}, "y": {"range": [lo - pad, hi + pad]}})

    def _player(self) -> None:
        period = 1.0 / min(max(self.clip.fps, 1.0), MAX_PLAYBACK_FPS)  # at most 1 s between redraws
        step = max(1, int(round(self.clip.fps * period)))
        while True:
            time.sleep(period)
            if self.play.value:
                t = (int(self.frame.value) + step) % len(self.clip.pos)
                self.frame.value = t
                self.render(t)

    # --- live ------------------------------------------------------------------------------------------

    def live_start(self, fps: float) -> None:
        """Prepares the scene for streamed poses (`live_pose`)."""
        self.live_fps = float(fps)
        rest = skeleton.rest_positions() + np.array([0, -skeleton.rest_positions()[:, 1].min(), 0], np.float32)
        self._pred_nodes = self._skeleton_nodes("prediction", rest, sigma_colors(np.full(24, np.nan)),
                                                PRED_BONE_RGB, 0.05)
        self._live_hist: list[np.ndarray] = []
        self.live_count = 0
        self.status.content = "waiting for the first pose..."

    def live_pose(self, result, root, latency_s: float) -> None:
        """Draws one streamed pose (`imupose.inference.stream.StreamResult`, (3, 3) R_world_pelvis)."""
        rot = np.array(rotations.so3_exp(np.asarray(result.pose, np.float32)), np.float32)
        rot[0] = np.asarray(root, np.float32)
        rel = root_motion.joint_positions(rot[None])[0]
        feet = [j for leg in root_motion.FOOT_POINTS for j in leg]
        pos = (rel - np.array([0.0, rel[feet, 1].min(), 0.0])).astype(np.float32)  # pelvis over the origin
        sig = np.full(24, np.nan, np.float32)
        sig[list(skeleton.PREDICTED_JOINTS)] = np.degrees(np.sqrt(np.mean(np.square(result.sigma), axis=-1)))
        with self._lock:
            self._draw(self._pred_nodes, pos, sigma_colors(sig))
            self.live_count += 1
            self.status.content = (f"**live** pose {self.live_count} (frame {result.frame_index}), latency "
                                   f"{1000 * latency_s:.0f} ms (from its frame's arrival; it waited for "
                                   f"{result.latency_frames} later frames at {self.live_fps:g} Hz), mean joint sigma {np.nanmean(sig):.1f} deg, "
                                   f"confidence {result.confidence:.2f}")

    def check_alive(self) -> None:
        """Raises `InputError` if the server thread has failed or ended."""
        view_server.check_alive(self.server, self._failure)

    def stop(self) -> None:
        self._failure.close()
        self.server.stop()


def wait_for_signal(stop_event: threading.Event | None = None, check=None) -> int:
    """Blocks until SIGINT or SIGTERM (or `stop_event`); returns the signal number (0 for the event).

    `check`: None, or a callable run every 0.2 s that raises to end the wait (`Viewer.check_alive`)."""
    got = {"sig": 0}
    ev = stop_event or threading.Event()

    def handler(signum, _frame):
        got["sig"] = signum
        ev.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        while not ev.wait(0.2):
            if check is not None:
                check()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return got["sig"]


def announce(viewer: Viewer, what: str) -> None:
    print(f"imupose view: {what} at {viewer.url}  (Ctrl-C to stop)", flush=True)


def run_view(path, truth=None, truth_clip=None, port: int = 0) -> int:
    """`imupose view PRED [--truth T]`: serves the viewer until SIGINT/SIGTERM; returns 0."""
    clip = load_clip(path)
    ref = None if truth is None else load_truth(truth, truth_clip)
    viewer = Viewer(port)
    try:
        viewer.show(clip, ref)
        announce(viewer, f"{clip.name} ({len(clip.pos)} frames)")
        wait_for_signal(check=viewer.check_alive)
    finally:
        viewer.stop()
    print("imupose view: stopped", file=sys.stderr)
    return 0
