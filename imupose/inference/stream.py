"""Streaming pose prediction: one frame in at a time, poses with sigma out, bounded memory (strided windows)."""

from __future__ import annotations

import collections
import functools
import json
import math
import time
from typing import IO, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from imupose.core import configs, fileio, limits
from imupose.core.smpl import NUM_SENSORS
from imupose.core.errors import InputError
from imupose.geometry import features, rate, rotations, skeleton
from imupose.inference import mc_dropout as infer
from imupose.inference import missing
from imupose.inference.confidence import confidence
from imupose.io import recording
from imupose.io import sensor_calibration as cal_lib
from imupose.simulation import sensors, synth

# Stride scheme (real-sensors issue): every `stride` frames one window of past + stride + future frames runs
# through the model (MC dropout, M passes vmapped) and the `stride` poses in its middle are emitted, so each has
# >= `past` frames of context before it (fewer at the start of the stream) and >= `future` after it (fewer at
# the end, in `flush`). Latency of a pose: up to future + stride - 1 frames of waiting plus one window's compute.
#
# DEFAULT_STRIDE was picked by measuring (`measure`) a paper-size model (paper6, hidden 512, 2 layers) with window
# [130, 30] and M = 4 on the project's 2-core CPU machine while a training job shared it (load average 5.5-6.5):
# stride 20 sustained 61-67 poses/s (about 300-330 ms per 180-frame window), stride 15 only 44-47 poses/s (it
# falls behind 60 Hz, and then latency grows without bound). Keeping up comes first, so 20. Latency is then
# (30 + 20) / 60 s = 0.83 s plus one window's compute: about 1.15 s under that load. It stays under 1 s only
# while a window takes < 167 ms, i.e. on an otherwise idle machine (not measured here).
DEFAULT_STRIDE = 20
# The same in seconds (1/3 s), converted at the model's rate (`rate.seconds_to_frames`): 20 frames at 60 Hz.
DEFAULT_STRIDE_S = DEFAULT_STRIDE / 60.0
CSV_VALUES = 6 * 9  # six row-major 3x3 matrices per line
CSV_VALUES_ACC = CSV_VALUES + 6 * 3  # ... optionally followed by six 3-vectors of acceleration


class StreamResult(NamedTuple):
    """One streamed pose.

    frame_index: index of the frame (0-based, in push order) this pose belongs to.
    pose: (24, 3) float32 SMPL local axis-angle in radians; the 9 joints the model does not predict (root
      included) are zero.
    sigma: (15, d) float32 calibrated std of the predicted joints (`skeleton.PREDICTED_JOINTS` order) in the
      model's output space: exp-map radians, d = 3, for the paper models.
    confidence: float in (0, 1]: exp(-rms(sigma) / 10 deg), the same definition as `imupose predict`
      (`confidence.confidence`): 1 = no uncertainty, 0.37 at an rms sigma of 10 degrees.
    latency_frames: frames pushed after this one before it was emitted (<= stride + future - 1 while streaming).
    window: (start, end) frame range [start, end) of the window that produced the pose.
    """

    frame_index: int
    pose: np.ndarray
    sigma: np.ndarray
    confidence: float
    latency_frames: int
    window: tuple[int, int]


def _resolve(model) -> tuple[configs.Config, Any, infer.SigmaCalibration]:
    """(full config, params, stored calibration) of a LoadedModel or a (Config, params) pair (`infer.resolve`)."""
    r = infer.resolve(model)
    if not isinstance(r.config, configs.Config):
        given = model.config if hasattr(model, "config") else model[0]
        raise TypeError("streaming needs the full configs.Config (its data section builds the inputs), "
                        f"got {type(given).__name__}")
    return r.config, r.params, r.calibration


@functools.cache
def _window_fn(cfg: configs.Config, length: int, stride: int, num_samples: int):
    """(jitted window function, trace counter) for one fixed window shape; cached so it compiles once.

    fn(params, ori (L, 6, 3, 3), acc (L, 6, 3) | None, n_valid, offset, key, scale, novelty) -> pose (S, 24, 3)
    and sigma (S, O) of the window rows [offset, offset + S). Rows >= n_valid are padding (copies of the last
    valid frame) and are masked out of the model. `novelty` (an `InputNovelty` or None) widens sigma per frame.
    """
    data, apply_fn = cfg.data, infer.model_apply_fn(cfg.model)
    rates = features.rate_slice(data)
    counter = {"traces": 0}

    def fn(params, ori, acc, n_valid, offset, key, scale, nov, joint_scales=None):
        counter["traces"] += 1  # runs at trace time only
        x = features.model_inputs(ori, data, data.fps, acc=acc)  # (L, D)
        t = jnp.arange(length, dtype=jnp.int32)
        if data.use_rate:
            # Edge padding makes the last valid frame's forward-difference rate 0; the unpadded window repeats
            # the previous frame's rate there (`encodings.angular_rate`), so copy it (a 1-frame window stays 0).
            prev = jnp.concatenate([x[:1], x[:-1]], axis=0)
            last = (t == n_valid - 1) & (n_valid > 1)
            x = x.at[:, rates].set(jnp.where(last[:, None], prev[:, rates], x[:, rates]))
        mask = (t < n_valid).astype(jnp.float32)[None]
        means, sigmas = infer.mc_dropout_sample(apply_fn, params, x[None], key, num_samples=num_samples, mask=mask)
        mean, sigma, _, _ = infer.combine_mc(means, sigmas)  # (1, L, O), eq. 7-8
        f, _ = infer.sigma_factor(infer.SigmaCalibration(scale, nov, joint_scales), x, mean.shape[-1])  # (L, 1|O)
        mean = jax.lax.dynamic_slice_in_dim(mean[0], offset, stride, axis=0)
        sigma = jax.lax.dynamic_slice_in_dim(sigma[0] * f, offset, stride, axis=0)
        pose = rotations.so3_log(features.assemble_pose(mean, data.output_kind))  # (S, 24, 3)
        return pose, sigma

    return jax.jit(fn), counter


class StreamingPredictor:
    """Poses with uncertainty from six sensor orientations pushed one frame at a time.

    Memory is bounded: only the last past + stride + future frames are kept (a deque). Every `stride` frames one
    window of that length runs (one compiled shape: the first windows of a stream are padded and masked) and the
    `stride` poses in its middle are returned; `flush` emits the rest at the end of the stream.

    Args:
      model: a `checkpoint.LoadedModel` (its stored calibration scales sigma: meta["sigma_scale"] and the
        input-novelty term meta["novelty"]) or a (configs.Config, params) pair.
      past, future: context frames (at the model's rate) before / after each emitted pose; None =
        `rate.ONLINE_WINDOW_S` (2.17 s, 0.5 s: the paper's 130, 30 at 60 Hz).
      stride: poses per window, frames at the model's rate (default `DEFAULT_STRIDE_S`: 20 at 60 Hz); latency
        grows with it, compute per pose falls.
      mc_samples: MC dropout passes M (1 = dropout off, deterministic, aleatoric sigma only).
      key: dropout key; window k uses fold_in(key, k). May be None when mc_samples == 1.

    Inputs are at the model's frame rate (`config.data.fps`, 60 Hz for the shipped models); for sensors at another
    rate use `imupose.inference.stream_rates.ResampledStream`, which wraps this class.
    """

    def __init__(self, model, *, past: int | None = None, future: int | None = None, stride: int | None = None,
                 mc_samples: int = 4, key: jax.Array | None = None):
        self.config, self.params, self.calibration = _resolve(model)
        past, future, stride = stream_sizes(self.config.data.fps, past, future, stride)
        if past < 0 or future < 0 or stride < 1:
            raise ValueError(f"need past >= 0, future >= 0, stride >= 1; got {past}, {future}, {stride}")
        infer.check_mc_samples(mc_samples, key, what="mc_samples")
        self.past, self.future, self.stride, self.mc_samples = int(past), int(future), stride, int(mc_samples)
        self.window_length = self.past + self.stride + self.future
        # One window of window_length frames x M samples runs at a time: refused before XLA allocates it.
        configs.check_memory(self.config, f"--window {self.past},{self.future} with --mc-samples {self.mc_samples} "
                                          f"(a stream window of {self.window_length} frames; a shorter window or "
                                          f"fewer samples need less)", frames=self.window_length,
                             sequences=self.mc_samples)
        self.use_acc = self.config.data.use_acc
        self._key = jax.random.key(0) if key is None else key
        self._fn, self._counter = _window_fn(self.config, self.window_length, self.stride, self.mc_samples)
        self.reset()

    def reset(self) -> None:
        """Forgets all frames; the next push starts a new stream at frame 0."""
        self._buf: collections.deque = collections.deque(maxlen=self.window_length)
        self._received = 0  # frames pushed
        self._next = 0  # first frame not yet emitted
        self._windows = 0
        self._closed = False
        self.compute_s_total, self.compute_s_max = 0.0, 0.0

    def warm_up(self) -> float:
        """Compiles (and runs once) the window function on a dummy window, so that the first real window does not
        wait for XLA; the stream's state is untouched. Returns the seconds it took."""
        t0 = time.perf_counter()
        ori = np.broadcast_to(np.eye(3, dtype=np.float32), (self.window_length, 6, 3, 3)).copy()
        acc = np.zeros((self.window_length, 6, 3), np.float32) if self.use_acc else None
        out = self._fn(self.params, ori, acc, np.int32(self.window_length), np.int32(0), self._key,
                       np.float32(self.calibration.scale), self.calibration.novelty, self.calibration.joint_scales)
        jax.block_until_ready(out)
        return time.perf_counter() - t0

    @property
    def buffered(self) -> int:
        """Frames held in memory now (never more than past + stride + future)."""
        return len(self._buf)

    @property
    def frames_received(self) -> int:
        return self._received

    @property
    def windows_run(self) -> int:
        return self._windows

    @property
    def num_traces(self) -> int:
        """How often the window function was traced (compiled) for this shape, over all predictors."""
        return self._counter["traces"]

    def push(self, ori, acc=None) -> list[StreamResult]:
        """Adds one frame; returns the poses that became available (usually none, `stride` every stride frames).

        Args:
          ori: (6, 3, 3) global sensor orientations R_world_segment in the SMPL frame (Y up), sensors in
            `skeleton.SENSOR_NAMES` order: left forearm, right forearm, left lower leg, right lower leg, head,
            pelvis.
          acc: (6, 3) world accelerations in m/s^2; required by models with acceleration inputs, else ignored.

        Raises:
          InputError: wrong shape or NaN/inf values; a missing acc for an acceleration model.
          RuntimeError: push after `flush` (call `reset` first).
        """
        if self._closed:
            raise RuntimeError("StreamingPredictor: push after flush; call reset() to start a new stream")
        ori = np.asarray(ori, np.float32)
        if ori.shape != (6, 3, 3):
            raise InputError(f"push: ori must be (6, 3, 3) sensor orientations, got {ori.shape}")
        if not np.all(np.isfinite(ori)):
            raise InputError("push: ori has NaN or inf values")
        if self.use_acc:
            if acc is None:
                raise InputError(f"push: model {self.config.name!r} needs accelerations (acc (6, 3))")
            acc = np.asarray(acc, np.float32)
            if acc.shape != (6, 3) or not np.all(np.isfinite(acc)):
                raise InputError(f"push: acc must be (6, 3) finite values, got shape {acc.shape}")
        else:
            acc = None
        self._buf.append((ori, acc))
        self._received += 1
        if self._received >= self._next + self.stride + self.future:
            return self._run(self._next, self._next + self.stride + self.future)
        return []

    def flush(self) -> list[StreamResult]:
        """Emits every frame not yet emitted (windows clipped at the end of the stream) and closes the stream."""
        out = []
        while self._next < self._received:
            out += self._run(self._next, min(self._received, self._next + self.stride + self.future))
        self._closed = True
        return out

    def _run(self, first: int, end: int) -> list[StreamResult]:
        """Runs the window [max(0, first - past), end) and returns frames [first, min(first + stride, end))."""
        start = max(0, first - self.past)
        n = end - start
        held0 = self._received - len(self._buf)  # frame index of self._buf[0]
        frames = [self._buf[i - held0] for i in range(start, end)]
        pad = self.window_length - n
        ori = np.stack([f[0] for f in frames] + [frames[-1][0]] * pad)
        acc = np.stack([f[1] for f in frames] + [frames[-1][1]] * pad) if self.use_acc else None
        key = jax.random.fold_in(self._key, self._windows)
        t0 = time.perf_counter()
        pose, sigma = self._fn(self.params, ori, acc, np.int32(n), np.int32(first - start), key,
                               np.float32(self.calibration.scale), self.calibration.novelty,
                               self.calibration.joint_scales)
        pose, sigma = np.asarray(pose), np.asarray(sigma)
        dt = time.perf_counter() - t0
        self.compute_s_total += dt
        self.compute_s_max = max(self.compute_s_max, dt)
        self._windows += 1
        count = min(self.stride, end - first)
        sigma = sigma[:count].reshape(count, skeleton.NUM_PREDICTED, -1)
        conf = confidence(sigma)
        out = [StreamResult(first + j, pose[j], sigma[j], float(conf[j]), self._received - 1 - (first + j),
                            (start, end)) for j in range(count)]
        self._next = first + count
        return out


def stream_sizes(model_fps: float, past=None, future=None, stride=None) -> tuple[int, int, int]:
    """(past, future, stride) in frames at the model's rate; each None is its default in seconds
    (`rate.ONLINE_WINDOW_S`, `DEFAULT_STRIDE_S`) converted at `model_fps`."""
    p, f = rate.window_frames(rate.ONLINE_WINDOW_S, model_fps)
    return (p if past is None else int(past), f if future is None else int(future),
            max(rate.seconds_to_frames(DEFAULT_STRIDE_S, model_fps), 1) if stride is None else int(stride))


# ----------------------------------------------------------------------------------------------- line streams


def _parse_line(text: str, lineno: int, need_acc: bool) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(ori (6, 3, 3), acc (6, 3) | None, present (6,) bool) of one input line (JSON object or CSV numbers).

    In a JSON line a sensor that gave nothing this frame is `null` in "ori" (and in "acc"): it is marked absent
    in `present` and its rows are identity placeholders (`run_stream` fills them with the pelvis orientation,
    as `recording.fill_missing` does for files). The pelvis sensor is required; CSV lines carry all six.
    """
    where = f"line {lineno}"
    present = np.ones(NUM_SENSORS, bool)
    if text.startswith("{"):
        limits.check_json_size(len(text), where)
        depth, cap = limits.json_depth(text), limits.json_max_depth()
        if depth > cap:
            raise InputError(f"{where}: JSON nested {depth} levels deep, over the limit of {cap} (raise it with "
                             f"IMUPOSE_JSON_MAX_DEPTH)")
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"{where}: invalid JSON ({e.msg} at column {e.colno})") from None
        except RecursionError:
            raise InputError(f"{where}: JSON nested too deeply") from None
        if not isinstance(obj, dict) or "ori" not in obj:
            raise InputError(f'{where}: expected a JSON object with "ori" (six 3x3 matrices)')
        raw_ori, raw_acc = obj["ori"], obj.get("acc")
        if isinstance(raw_ori, list) and len(raw_ori) == NUM_SENSORS and any(o is None for o in raw_ori):
            present = np.array([o is not None for o in raw_ori])
            if not present[skeleton.ROOT_SENSOR]:
                raise InputError(f"{where}: the pelvis sensor is null; every input is relative to it, so it is "
                                 f"required in every frame (other sensors may be null when they gave nothing)")
            raw_ori = [np.eye(3).tolist() if o is None else o for o in raw_ori]
            if isinstance(raw_acc, list) and len(raw_acc) == NUM_SENSORS:
                raw_acc = [[0.0, 0.0, 0.0] if a is None and not p else a for a, p in zip(raw_acc, present)]
        ori = _numbers(raw_ori, (6, 3, 3), where, "ori")
        acc = _numbers(raw_acc, (6, 3), where, "acc") if raw_acc is not None else None
    else:
        parts = [p for p in text.replace(";", ",").split(",")]
        if len(parts) not in (CSV_VALUES, CSV_VALUES_ACC):
            raise InputError(f"{where}: expected {CSV_VALUES} comma-separated numbers (six row-major 3x3 "
                             f"matrices in sensor order; {CSV_VALUES_ACC} with accelerations) or a JSON "
                             f"object, got {len(parts)} values")
        try:
            vals = np.array([float(p) for p in parts], np.float64)
        except ValueError:
            bad = next(p for p in parts if not _is_float(p))
            raise InputError(f"{where}: not a number: {bad.strip()!r}") from None
        ori = vals[:CSV_VALUES].reshape(6, 3, 3)
        acc = vals[CSV_VALUES:].reshape(6, 3) if len(vals) == CSV_VALUES_ACC else None
    for name, a in (("ori", ori), ("acc", acc)):
        if a is not None and not np.all(np.isfinite(a)):
            raise InputError(f"{where}: {name} has NaN or inf values")
    ori = recording.validate_rotations(ori, where)
    if need_acc and acc is None:
        raise InputError(f"{where}: this model needs accelerations; add \"acc\" (six 3-vectors, m/s^2)")
    return ori, acc, present


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _numbers(value, shape: tuple[int, ...], where: str, name: str) -> np.ndarray:
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer too large for a float
        raise InputError(f"{where}: {name} must be finite numbers of shape {shape}") from None
    if a.shape != shape and a.size == math.prod(shape):
        a = a.reshape(shape)  # flat lists are fine too
    if a.shape != shape:
        raise InputError(f"{where}: {name} must have shape {shape}, got {a.shape}")
    return a


def _result_json(r: StreamResult, present: np.ndarray, observed: np.ndarray) -> str:
    """One output line (keys: `prediction_schema.STREAM_FIELDS`)."""
    return fileio.dumps_json({"frame": r.frame_index, "pose": np.round(r.pose.astype(np.float64), 6).tolist(),
                              "sigma": np.round(r.sigma.astype(np.float64), 6).tolist(),
                              "confidence": round(r.confidence, 6),
                              "sensor_present": [bool(v) for v in present],
                              "joint_observed": [bool(v) for v in observed]})


ON_ERROR = ("skip", "stop")  # what a stream does with a bad input line
REPORT_EVERY_S = 5.0  # seconds between the speed lines on stderr
MAX_LINE_REPORTS = 20  # bad lines reported one by one; the rest are counted in the final speed line


class StreamStats:
    """Speed of a stream, for the stderr lines: poses/s, latency (frame arrival to pose out) and the window."""

    def __init__(self, window_s: tuple[float, float], every_s: float = REPORT_EVERY_S, history: int = 65536):
        self.window_s, self.every_s = window_s, float(every_s)
        self.t0 = self._last = time.perf_counter()
        self.poses, self._since = 0, 0
        self.latencies: collections.deque = collections.deque(maxlen=history)  # seconds, the last `history` poses
        self._recent: list[float] = []

    def add(self, latency_s: float) -> None:
        self.poses += 1
        self.latencies.append(latency_s)
        self._recent.append(latency_s)

    def due(self) -> bool:
        return self.every_s > 0 and time.perf_counter() - self._last >= self.every_s

    def line(self, final: bool = False) -> str:
        """'N poses, R poses/s, latency median M ms / p90 P ms (frame arrival to pose out), window A s + B s'."""
        now = time.perf_counter()
        if final:
            lat, n, dt = list(self.latencies), self.poses, now - self.t0
        else:
            lat, n, dt = self._recent, len(self._recent), now - self._last
        self._last, self._recent = now, []
        rate = n / dt if dt > 0 else 0.0
        ms = (f"latency median {1e3 * float(np.median(lat)):.0f} ms / p90 {1e3 * float(np.percentile(lat, 90)):.0f} ms"
              if lat else "latency -")
        what = f"{self.poses} poses in {now - self.t0:.1f} s" if final else f"{self.poses} poses"
        return (f"{what}, {rate:.1f} poses/s{'' if final else ' (last ' + f'{dt:.0f} s)'}, {ms} (frame arrival to "
                f"pose out), window {self.window_s[0]:.2f} s + {self.window_s[1]:.2f} s")


def window_seconds(pred) -> tuple[float, float]:
    """(past, future) of a predictor's window in seconds (a `StreamingPredictor` or a wrapper with `.inner`)."""
    inner = getattr(pred, "inner", pred)
    fps = float(inner.config.data.fps)
    return inner.past / fps, inner.future / fps


def run_stream(model, *, infile: IO[str], outfile: IO[str], past: int | None = None, future: int | None = None,
               stride: int | None = None, mc_samples: int = 4, seed: int = 0, fmt: str = "json",
               calibration=None, predictor=None, on_result=None, on_error: str = "skip", errfile=None,
               report_every_s: float = REPORT_EVERY_S, label: str = "imupose predict --stream") -> dict:
    """Streams poses for frames read line by line (the back-end of `imupose predict --stream` and `--replay`).

    Input lines (blank lines and lines starting with '#' are skipped), at the model's rate (or at any rate with a
    `stream_rates.ResampledStream` as `predictor`: one pose per input line), sensors in
    `skeleton.SENSOR_NAMES` order:
      JSON: {"ori": [[[r00, r01, r02], [..], [..]], ... six matrices], "acc": [[ax, ay, az], ... six]}
            ("acc" optional, m/s^2; flat lists of 54 / 18 numbers are accepted too), or
      CSV:  54 numbers, the six row-major 3x3 matrices, optionally followed by 18 acceleration values.
    Orientations are calibrated R_world_segment in the SMPL frame, unless `calibration` is given: then they are
    raw R_inertial_sensor and acc (if any) is the accelerometer's specific force in sensor axes. In JSON a sensor
    that gave nothing this frame may be `null` (not the pelvis): its input is the pelvis orientation (a neutral
    limb) and the joints it drives get at least the model's joint-angle std as sigma
    (`missing.floor_unobserved`), as `imupose predict` does for files. A sensor that goes missing is reported
    once on `errfile` when it goes and once when it comes back.

    Output (fmt "json"): one line per pose, written and flushed as soon as it is available (keys, shapes and
    units: `imupose.io.prediction_schema.STREAM_FIELDS`):
      {"frame": i, "pose": 24 x [x, y, z] axis-angle rad, "sigma": 15 x [..] rad, "confidence": c,
       "sensor_present": 6 bools, "joint_observed": 15 bools}
    At the end of the input (and when a bad line stops the stream) every buffered pose is flushed first.

    Args:
      model: `checkpoint.LoadedModel` or (Config, params).
      infile, outfile: text streams (e.g. sys.stdin, sys.stdout); `infile` may be any iterable of lines.
      past, future, stride, mc_samples: as for `StreamingPredictor` (frames at the model's rate; None = the
        defaults in seconds).
      seed: dropout seed.
      predictor: the predictor to push the lines into (e.g. `stream_rates.make_stream(model, fps=...)`); None =
        a `StreamingPredictor` of `model` with the settings above.
      fmt: output format; only "json" (JSON lines).
      calibration: None, an `imupose.io.sensor_calibration.SensorCalibration`, or the path of its JSON file.
      on_result: None, or a callable on_result(result, root, latency_s) called for every pose after it is
        written: the `StreamResult`, the (3, 3) pelvis-sensor orientation R_world_pelvis of its frame, and
        the wall-clock seconds from reading that frame's line to writing its pose (the live viewer uses it).
      on_error: "skip" (default: a bad line is reported on `errfile` with its line number and reason, and the
        stream goes on) or "stop" (the buffered poses are flushed, then the InputError is raised).
      errfile: where messages go (bad lines, missing sensors, the speed lines); None = sys.stderr.
      report_every_s: a speed line (`StreamStats.line`) on `errfile` every so many seconds and one at the end;
        0 = only at the end; None = never.
      label: the prefix of every message.

    Returns:
      {"frames": frames read, "poses": poses written, "windows": windows run, "skipped": bad lines skipped,
       "latency_ms_median", "latency_ms_p90", "poses_per_s", "compute_s_mean", ...}

    Raises:
      InputError: with on_error "stop", a bad line (the message names its line number and the problem); an
        unknown fmt or on_error.
    """
    import sys

    if fmt != "json":
        raise InputError(f"--stream: unknown output format {fmt!r}; only 'json' (JSON lines) is supported")
    if on_error not in ON_ERROR:
        raise InputError(f"--on-error: expected one of {', '.join(ON_ERROR)}, got {on_error!r}")
    pred = predictor if predictor is not None else StreamingPredictor(
        model, past=past, future=future, stride=stride, mc_samples=mc_samples, key=jax.random.key(seed))
    cal = _load_calibration(calibration)
    stats = StreamStats(window_seconds(pred), every_s=report_every_s or 0.0)

    def say(msg: str) -> None:
        f = errfile if errfile is not None else sys.stderr
        print(f"{label}: {msg}", file=f, flush=True)

    written, skipped = 0, 0
    pending: dict[int, tuple[np.ndarray, float]] = {}  # frame -> (pelvis orientation, time read)
    absent: dict[int, np.ndarray] = {}  # frame -> present mask, for frames with a null sensor
    all_present, floor = np.ones(NUM_SENSORS, bool), missing.missing_sensor_floor(model)
    was_present = all_present

    def emit(results):
        nonlocal written
        for r in results:
            present = absent.pop(r.frame_index, all_present)
            sigma, observed = missing.floor_unobserved(r.sigma, present, floor)
            if sigma is not r.sigma:
                r = r._replace(sigma=sigma, confidence=float(confidence(sigma[None])[0]))
            outfile.write(_result_json(r, present, observed) + "\n")
            outfile.flush()
            written += 1
            root, t_read = pending.pop(r.frame_index, (np.eye(3, dtype=np.float32), time.perf_counter()))
            latency = time.perf_counter() - t_read
            stats.add(latency)
            if on_result is not None:
                on_result(r, root, latency)
        if report_every_s is not None and stats.due():
            say(stats.line())

    lineno, failed = 0, True
    try:
        for lineno, line in _bounded_lines(infile):
            t_read = time.perf_counter()
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            try:
                ori, acc, present = _parse_line(text, lineno, pred.use_acc and cal is None)
                if cal is not None:
                    ori, acc = _apply_calibration(cal, ori, acc, lineno, pred.use_acc)
            except InputError as e:
                if on_error == "stop":
                    raise
                skipped += 1
                if skipped <= MAX_LINE_REPORTS:
                    say(f"skipped {e}" + (" (further bad lines are only counted)" if skipped == MAX_LINE_REPORTS
                                          else ""))
                continue
            frame = pred.frames_received
            if not np.array_equal(present, was_present):
                gone = [n for n, a, b in zip(skeleton.SENSOR_NAMES, was_present, present) if a and not b]
                back = [n for n, a, b in zip(skeleton.SENSOR_NAMES, was_present, present) if b and not a]
                if gone:
                    say(f"line {lineno} (frame {frame}): no data from {', '.join(gone)} (null); its joints get "
                        f"the missing-sensor sigma until it comes back")
                if back:
                    say(f"line {lineno} (frame {frame}): {', '.join(back)} back")
                was_present = present
            if not present.all():  # stand-ins after calibration: the (calibrated) pelvis orientation
                ori = recording.fill_missing(ori[None], present)[0]
                absent[frame] = present
            pending[frame] = (np.array(ori[skeleton.ROOT_SENSOR], np.float32), t_read)
            emit(pred.push(ori, acc))
        failed = False
    finally:  # the end of the input, or a stop: every buffered pose still goes out
        if pred.frames_received > 0:
            emit(pred.flush())
        if report_every_s is not None and (written or not failed):  # an error before any pose: its line alone
            say(stats.line(final=True) + (f"; {skipped} bad lines skipped" if skipped else ""))
    lat = np.asarray(stats.latencies, np.float64)
    elapsed = time.perf_counter() - stats.t0
    return {"frames": pred.frames_received, "poses": written, "windows": pred.windows_run, "skipped": skipped,
            "lines": lineno, "stride": pred.stride, "window_seconds": list(stats.window_s),
            "poses_per_s": written / elapsed if elapsed > 0 else 0.0,
            "latency_ms_median": float(1e3 * np.median(lat)) if lat.size else None,
            "latency_ms_p90": float(1e3 * np.percentile(lat, 90)) if lat.size else None,
            "compute_s_mean": pred.compute_s_total / max(pred.windows_run, 1), "compute_s_max": pred.compute_s_max}


def _bounded_lines(infile):
    """(line number, line) of a text stream, each line read with at most IMUPOSE_JSON_MAX_SIZE characters: a
    line that does not end within it (a stream without newlines, /dev/zero) is refused, not read whole."""
    cap = int(limits.limit("IMUPOSE_JSON_MAX_SIZE"))
    lineno = 0
    if not hasattr(infile, "readline"):  # an iterable of lines (`--replay`): checked one by one
        infile = _Lines(iter(infile))
    while True:
        line = infile.readline(cap + 1)
        if not line:
            return
        lineno += 1
        if len(line) > cap:
            raise InputError(f"line {lineno}: longer than {cap} characters, over the limit for one line "
                             f"(IMUPOSE_JSON_MAX_SIZE; a frame's line is a few KB)")
        yield lineno, line


class _Lines:
    """`readline(n)` over an iterator of lines (each returned whole; `_bounded_lines` checks its length)."""

    def __init__(self, it):
        self._it = it

    def readline(self, _n: int = -1) -> str:
        return next(self._it, "")


def _load_calibration(calibration):
    if calibration is None:
        return None
    return calibration if isinstance(calibration, cal_lib.SensorCalibration) else cal_lib.load(calibration)


def _apply_calibration(cal, ori, acc, lineno: int, need_acc: bool):
    """Eq. 2 for one frame: R_T_B = R_T_I R_I_S R_B_S^T; acc f (sensor axes) -> R_T_S f - g (as calibration.apply)."""
    R_T_S = np.einsum("sij,sjk->sik", cal.R_T_I, ori)
    seg = np.einsum("sij,skj->sik", R_T_S, cal.R_B_S)
    if need_acc:
        if acc is None:
            raise InputError(f"line {lineno}: this model needs accelerations; add \"acc\" (six 3-vectors)")
        acc = np.einsum("sij,sj->si", R_T_S, acc) - np.array([0.0, cal_lib.GRAVITY, 0.0])
    return seg, acc


# ----------------------------------------------------------------------------------------------- benchmark


def measure(model, *, seconds: float = 10.0, fps: float = 60.0, past: int = 130, future: int = 30,
            stride: int | None = None, mc_samples: int = 4, seed: int = 0) -> dict:
    """Streaming throughput and latency for the benchmark suite.

    Feeds `seconds` of procedural motion (`synth`, virtual sensors) as fast as possible after one warm-up
    window (compilation excluded); poses_per_s is the sustained rate of `push` (no final flush). Latency = (future + stride) / fps + compute time of one window: the first
    pose of a window waits for future + stride - 1 more frames, then for the window's compute.

    Returns:
      dict(poses_per_s, latency_ms_mean, latency_ms_max, stride, compute_ms_per_window, windows, mc_samples,
      window=[past, future]).
    """
    cfg, params, cal = _resolve(model)
    n = max(round(seconds * fps), 1)
    motion = synth.generate(seed, "mixed", n / fps + 1.0, fps)
    data = sensors.synthesize(motion.rot, fps)
    ori, acc = np.asarray(data.ori, np.float32), np.asarray(data.acc, np.float32)
    pred = StreamingPredictor((cfg, params), past=past, future=future, stride=stride, mc_samples=mc_samples,
                              key=jax.random.key(seed))
    pred.calibration = cal
    for t in range(pred.stride + future):  # warm-up: compile and run one window
        pred.push(ori[t], acc[t])
    pred.reset()
    poses = 0
    t0 = time.perf_counter()
    for t in range(n):
        poses += len(pred.push(ori[t], acc[t]))
    wall = time.perf_counter() - t0  # sustained rate: the end-of-stream flush is not part of it
    windows = max(pred.windows_run, 1)
    compute_ms = 1e3 * pred.compute_s_total / windows
    wait_ms = 1e3 * (future + pred.stride) / fps
    return {"poses_per_s": poses / wall, "latency_ms_mean": wait_ms + compute_ms,
            "latency_ms_max": wait_ms + 1e3 * pred.compute_s_max, "stride": pred.stride,
            "compute_ms_per_window": compute_ms, "windows": pred.windows_run, "mc_samples": mc_samples,
            "window": [past, future]}
