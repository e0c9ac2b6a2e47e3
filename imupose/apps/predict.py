"""`imupose predict`: a sensor recording -> SMPL pose, per-joint sigma and per-frame confidence (.npz/.json/.bvh)."""

from __future__ import annotations

import pathlib
import sys
import warnings
from typing import NamedTuple

import jax
import numpy as np

from imupose.core import configs, fileio, progress
from imupose.core.errors import InputError
from imupose.geometry import features, rate, root_motion, rotations, skeleton
from imupose.inference import loading, missing, rates, smoothing, stream_rates
from imupose.inference import mc_dropout as infer
from imupose.inference import stream as stream_lib
from imupose.inference.confidence import confidence
from imupose.io import amass, bvh
from imupose.io.motion import Motion

OUTPUT_SUFFIXES = (".npz", ".json", ".bvh")


class PosePrediction(NamedTuple):
    """Model output for one recording, at `fps`.

    pose: (T, 24, 3) SMPL local axis-angle (radians); the 9 unpredicted joints (root included) are 0.
    sigma: (T, 15, 3) calibrated per-component std of the predicted joints (radians, exp-map space).
    sigma_epistemic, sigma_aleatoric: (T, 15, 3) the two parts of `sigma` (eq. 7-8).
    confidence: (T,) in (0, 1], see `imupose.inference.confidence`.
    root: (T, 3) axis-angle of the pelvis sensor's orientation R_world_pelvis (for viewing; not predicted).
    input_distance: (T,) how unlike the model's calibration inputs each frame is (`imupose.inference.novelty`: 1 = a
      typical frame, > 2 rare in-domain, the sigma grows with it); NaN when the model has no novelty calibration.
    fps: frame rate of all of the above (Hz).
    trans: (T, 3) SMPL root translation in metres (Y up), estimated from the pose by
      `imupose.geometry.root_motion` (support foot held still, lowest foot on the floor y = 0; neutral SMPL legs).
      The files store it in the AMASS layout (Z up, `amass_arrays`).
    sensor_present: (6,) bool in `skeleton.SENSOR_NAMES` order: False where the recording had no sensor (its
      input was a stand-in, see `recording.fill_missing`).
    joint_observed: (15,) bool over the predicted joints (`skeleton.observed_joints`): False where no present
      sensor constrains the joint. There `sigma` is at least the joint's angle standard deviation over the
      training data (`missing.MISSING_SENSOR_SIGMA`), so sigma^2 >= sigma_epistemic^2 + sigma_aleatoric^2 for them.
    """

    pose: np.ndarray
    sigma: np.ndarray
    sigma_epistemic: np.ndarray
    sigma_aleatoric: np.ndarray
    confidence: np.ndarray
    root: np.ndarray
    input_distance: np.ndarray
    fps: float
    trans: np.ndarray | None = None
    sensor_present: np.ndarray | None = None
    joint_observed: np.ndarray | None = None


def _read_input(path, format: str, sensor_map):
    """(ori (T, 6, 3, 3) R_world_segment, fps, acc or None, name) from a recording file."""
    try:
        from imupose.io import formats
    except ImportError:  # the device readers are optional at this layer
        formats = None
    if formats is not None and hasattr(formats, "read_recording"):
        rec = formats.read_recording(path, format, sensor_map=sensor_map)
        return rec
    p = pathlib.Path(path)
    if not p.is_file():
        raise InputError(f"{p}: file not found")
    from imupose.core import npz

    d = npz.load_npz(p)
    if "ori" not in d or "fps" not in d:
        raise InputError(f"{p}: npz needs 'ori' (T, 6, 3, 3) and 'fps'")
    ori, fps = np.asarray(d["ori"], np.float32), float(d["fps"])
    if ori.ndim != 4 or ori.shape[1:] != (6, 3, 3) or ori.shape[0] == 0:
        raise InputError(f"{p}: ori must be (T, 6, 3, 3), got {ori.shape}")
    if not np.all(np.isfinite(ori)):
        raise InputError(f"{p}: ori has NaN or inf values")
    return _SimpleRecording(ori=ori, fps=fps, acc=None, calibrated=True, name=p.name)


class _SimpleRecording(NamedTuple):
    ori: np.ndarray
    fps: float
    acc: np.ndarray | None
    calibrated: bool
    name: str


def _calibrate(rec, calibration, where: str):
    """Applies an `imupose calibrate` file when given; raw (uncalibrated) recordings need one."""
    if calibration is None:
        if not getattr(rec, "calibrated", True):
            raise InputError(f"{where}: raw sensor orientations (calibrated=false) need a calibration: "
                             f"run `imupose calibrate` and pass --calibration FILE")
        return rec
    try:
        from imupose.io import sensor_calibration as cal
    except ImportError:
        raise InputError("--calibration: calibration support is not available in this installation") from None
    if hasattr(cal, "load") and hasattr(cal, "apply"):
        return cal.apply(cal.load(calibration), rec)
    raise InputError("--calibration: this version of imupose.io.sensor_calibration has no load/apply")


def predict_recording(loaded, ori, fps: float, *, acc=None, mode: str = "offline", window=None,
                      mc_samples: int = 20, seed: int = 0, present=None, smooth: bool = False) -> PosePrediction:
    """Runs the model on calibrated sensor orientations at any rate; one pose per input frame.

    Inputs at another rate than the model's (`config.data.fps`, the rate it was trained at) are converted to
    it (slerp; accelerations linearly) and the outputs back to the input's frames (`imupose.inference.rates`:
    slerp for the pose, linear for sigma and the input distance), so a 30 Hz model serves 60 Hz sensors.

    Args:
      loaded: `checkpoint.LoadedModel`.
      ori: (T, 6, 3, 3) R_world_segment in the SMPL frame, sensors in `skeleton.SENSOR_NAMES` order.
      fps: rate of `ori` (Hz).
      acc: (T, 6, 3) accelerations (m/s^2) for models with acceleration inputs, else None.
      mode, mc_samples, seed: as for `imupose predict`.
      present: (6,) bool, False for positions without a sensor (default: all present); the joints they leave
        unobserved get the `missing.missing_sensor_floor` sigma.
      window: online (past, future) in frames at the model's rate; None = `rate.ONLINE_WINDOW_S` (2.17 s, 0.5 s).
      smooth: apply the uncertainty-aware RTS smoother (`smooth_prediction`) to the result.

    Returns:
      `PosePrediction` of T frames at `fps`.
    """
    cfg = loaded.config
    if cfg.data.use_acc and acc is None:
        raise InputError(f"model {cfg.name!r} needs accelerations, and the recording has none")
    m_fps = rates.model_fps(loaded)
    window = rate.window_frames(rate.ONLINE_WINDOW_S, m_fps) if window is None else tuple(window)
    T = int(np.shape(ori)[0])
    ori_m, acc_m = rates.sensors_to_model_rate(ori, acc if cfg.data.use_acc else None, fps, m_fps)
    x = features.model_inputs(ori_m[None], cfg.data, m_fps, acc=None if acc_m is None else np.asarray(acc_m)[None])
    x = np.asarray(x)[0]
    # frames x samples x model, refused before XLA allocates it (online: 64 windows at a time)
    frames = x.shape[0] if mode == "offline" else 64 * min(x.shape[0], window[0] + window[1] + 1)
    configs.check_memory(cfg, f"--mc-samples {mc_samples} on {x.shape[0]} frames ({mode}; fewer samples, a "
                              f"shorter recording or --mode online need less)", frames=frames, sequences=mc_samples)
    key = jax.random.key(seed)
    if mode == "offline":
        bar = progress.bar(None, f"offline prediction ({x.shape[0]} frames, M={mc_samples}, one batched call)")
        try:
            p = infer.predict_offline(loaded, x[None], key=key, num_samples=mc_samples)
            jax.block_until_ready(p.mean)
        finally:
            progress.close(bar)
        p = p._replace(**{f: np.asarray(getattr(p, f))[0] for f in p._fields
                          if f != "sigma_scale" and getattr(p, f) is not None})
    elif mode == "online":
        bar = progress.bar(x.shape[0], "online prediction", unit="frame")
        try:
            p = infer.predict_online(loaded, x, key=key, num_samples=mc_samples, past=window[0], future=window[1],
                                     progress=None if bar is None else bar.update)
        finally:
            progress.close(bar)
    else:
        raise InputError(f"--mode: expected offline|online, got {mode!r}")
    p = rates.prediction_to_frames(p, cfg.data.output_kind, m_fps, T, fps)
    pose = np.asarray(rotations.so3_log(features.assemble_pose(np.asarray(p.mean), cfg.data.output_kind)), np.float32)
    shape = (T, 15, -1)
    sig, epi, ale = (np.asarray(a, np.float32).reshape(shape) for a in
                     (p.sigma, p.sigma_epistemic, p.sigma_aleatoric))
    root = np.asarray(rotations.so3_log(np.asarray(ori, np.float32)[:, skeleton.SENSOR_JOINTS.index(0)]),
                      np.float32)
    dist = np.full(T, np.nan, np.float32) if p.input_distance is None else np.asarray(p.input_distance, np.float32)
    pred = PosePrediction(pose, sig, epi, ale, confidence(sig).astype(np.float32), root, dist, float(fps))
    if smooth:  # before the missing-sensor floor, which then still holds
        if cfg.data.output_kind != "expmap":
            raise InputError(f"--smooth: needs a model with exp-map outputs (its sigma is per exp-map component); "
                             f"{cfg.name!r} outputs {cfg.data.output_kind}")
        pred = smooth_prediction(pred)
        sig = pred.sigma
    present = np.ones(len(skeleton.SENSOR_NAMES), bool) if present is None else np.asarray(present, bool)
    sig, observed = missing.floor_unobserved(sig, present, missing.missing_sensor_floor(loaded))
    pred = pred._replace(sigma=sig, confidence=confidence(sig).astype(np.float32), sensor_present=present,
                         joint_observed=observed)
    return pred._replace(trans=root_motion.root_translation(global_pose(pred), fps))


def smooth_prediction(pred: PosePrediction, accel_psd: float = smoothing.DEFAULT_ACCEL_PSD) -> PosePrediction:
    """An offline prediction smoothed by `smoothing.rts_smooth` (constant-velocity RTS on the exp-map components
    of the predicted joints, the prediction's sigma as measurement noise): the posterior mean is the pose, the
    posterior std the sigma (its epistemic and aleatoric parts scaled with it), confidence recomputed from it."""
    T, idx = pred.pose.shape[0], list(skeleton.PREDICTED_JOINTS)
    mean, post = smoothing.rts_smooth(np.asarray(pred.pose)[:, idx].reshape(T, -1),
                                      np.asarray(pred.sigma).reshape(T, -1), pred.fps, accel_psd=accel_psd)
    pose = np.array(pred.pose, np.float32)
    pose[:, idx] = mean.reshape(T, len(idx), 3)
    shape = np.shape(pred.sigma)
    epi, ale = smoothing.smooth_parts(np.asarray(pred.sigma).reshape(T, -1), post, np.asarray(
        pred.sigma_epistemic).reshape(T, -1), np.asarray(pred.sigma_aleatoric).reshape(T, -1))
    sig = post.reshape(shape).astype(np.float32)
    return pred._replace(pose=pose, sigma=sig, sigma_epistemic=epi.reshape(shape), sigma_aleatoric=ale.reshape(shape),
                         confidence=confidence(sig).astype(np.float32))


def global_pose(pred: PosePrediction) -> np.ndarray:
    """(T, 24, 3, 3) float32 local rotations of a prediction with joint 0 = the measured pelvis orientation."""
    rot = np.array(rotations.so3_exp(np.asarray(pred.pose, np.float32)), np.float32)
    rot[:, 0] = np.asarray(rotations.so3_exp(np.asarray(pred.root, np.float32)), np.float32)
    return rot


def prediction_trans(pred: PosePrediction) -> np.ndarray:
    """(T, 3) root translation of a prediction (computed from the pose when the prediction has none)."""
    if pred.trans is not None:
        return np.asarray(pred.trans, np.float32)
    return root_motion.root_translation(global_pose(pred), pred.fps)


def amass_arrays(pred: PosePrediction) -> dict:
    """The AMASS/SMPL layout of a prediction (Z-up world, as AMASS stores it; `imupose.io.amass` reads it back).

    poses: (T, 72) axis-angle radians, root orientation first, then the 23 body joints in SMPL order.
    trans: (T, 3) metres, Z up; the lowest foot is at height 0 (see `PosePrediction.trans`).
    betas: (10,) zeros (neutral shape); gender: "neutral"; mocap_framerate: Hz.
    """
    return amass.arrays_from_motion(global_pose(pred), prediction_trans(pred), pred.fps)


def write_prediction(pred: PosePrediction, out, *, info: dict | None = None) -> pathlib.Path:
    """Writes a prediction as .npz (arrays), .json (nested lists) or .bvh (SMPL skeleton), by suffix."""
    out = pathlib.Path(out)
    suffix = out.suffix.lower()
    info = dict(info or {})
    if suffix == ".npz":
        arrays = {k: getattr(pred, k) for k in PosePrediction._fields
                  if k not in ("fps", "trans") and getattr(pred, k) is not None}
        arrays["fps"] = np.float64(pred.fps)
        arrays.update(amass_arrays(pred))  # poses, trans, betas, gender, mocap_framerate
        arrays["joint_names"] = np.array(skeleton.JOINT_NAMES)
        arrays["predicted_joints"] = np.array(skeleton.PREDICTED_JOINTS, np.int32)

        def write(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
    elif suffix == ".json":
        def plain(a):
            a = np.asarray(a)
            return (a.round(6) if np.issubdtype(a.dtype, np.floating) else a).tolist()

        obj = {k: plain(getattr(pred, k)) for k in PosePrediction._fields
               if k not in ("fps", "trans") and getattr(pred, k) is not None}
        obj.update({k: (np.asarray(v).round(6).tolist() if k != "gender" else str(v)) for k, v in
                    amass_arrays(pred).items()})
        obj.update(fps=pred.fps, joint_names=list(skeleton.JOINT_NAMES),
                   predicted_joints=list(skeleton.PREDICTED_JOINTS), info=info,
                   units={"pose": "axis-angle radians (SMPL local)", "sigma": "radians (exp-map components)",
                          "poses": "axis-angle radians, AMASS layout (root first, Z-up world)",
                          "trans": "metres, AMASS layout (Z up), lowest foot at z = 0"})

        def write(tmp):
            with open(tmp, "w") as f:
                f.write(fileio.dumps_json(obj))
    elif suffix == ".bvh":
        # the measured heading, and the pelvis walked over the floor by the support foot
        motion = Motion(rot=global_pose(pred), fps=pred.fps, name="imupose predict", trans=prediction_trans(pred))

        def write(tmp):
            bvh.write_smpl_bvh(motion, tmp)
    else:
        raise InputError(f"--out {out}: unknown output type {suffix or '(none)'!r}; use .npz, .json or .bvh")
    fileio.atomic_write(out, write)
    return out


def run_predict(checkpoint="paper6", input=None, format="auto", out=None, mode="offline", window=None,
                mc_samples=None, stream=False, calibration=None, sensor_map=None, seed=0,
                stride=None, *, window_seconds=None, fps=None, view=False, port=0,
                smooth=False, precision=None, vmc=None) -> PosePrediction | dict:
    """`imupose predict`: reads a recording, predicts pose with uncertainty, writes `out`.

    The output has one pose per input frame, at the recording's rate: a model trained at another rate gets the
    recording converted to its rate and its output converted back (`predict_recording`). `window` (online
    PAST, FUTURE) and `stride` are frames at the model's rate; `window_seconds` gives the window in seconds
    instead (default `rate.ONLINE_WINDOW_S`, 2.17 s and 0.5 s). With `stream`, frames are read line by line from
    `input` (default stdin) at `fps` (default: the model's rate) and one JSON line per input frame is written to
    stdout as soon as it is available (`stream.run_stream`); `mc_samples` defaults to 4 there and to 20 otherwise.
    `precision` overrides the model's matmul precision (`loading.load_model`; "bfloat16" is faster on CPUs with bf16
    matrix units). With `smooth` (files only), the offline result is smoothed (`smooth_prediction`). With `view` (stream only),
    the poses are also drawn live in the browser viewer (`imupose.apps.view`, on
    127.0.0.1:`port`), which stays up after the stream ends until SIGINT/SIGTERM. With `vmc` ("HOST:PORT", stream
    only) every pose is also sent over the VMC protocol (`imupose.apps.vmc`, needs python-osc).
    """
    if smooth and stream:
        raise InputError("--smooth: offline only (the smoother needs the whole recording); not with --stream")
    if view and not stream:
        raise InputError("--view: only with --stream (for a file, run `imupose view OUT.npz` on the output)")
    if vmc is not None and not stream:
        raise InputError("--vmc: only with --stream (live output)")
    if stream:
        return _run_stream(checkpoint, input, window, 4 if mc_samples is None else mc_samples, seed,
                           calibration, stride, window_seconds, fps, view=view, port=port, precision=precision,
                           sinks=_sinks(vmc))
    mc_samples = 20 if mc_samples is None else mc_samples
    if input is None or input == "-":
        raise InputError("--input: a recording file is required")
    if out is None:
        raise InputError("--out: give an output file (.npz, .json or .bvh)")
    if pathlib.Path(out).suffix.lower() not in OUTPUT_SUFFIXES:
        raise InputError(f"--out {out}: unknown output type; use .npz, .json or .bvh")
    # Before any work: never a device node or FIFO, never one of the inputs (also through links).
    fileio.check_output(out, inputs=(input, calibration, sensor_map), what="--out")
    infer.check_mc_samples(mc_samples, what="--mc-samples", keyed=False)
    if mode == "offline" and (window is not None or window_seconds is not None):
        warnings.warn("--window ignored: offline mode runs the whole recording as one window (use --mode online)")
    if stride is not None:
        warnings.warn("--stride ignored: it applies to --stream (and evaluate --mode online)")
    if fps is not None:
        warnings.warn(f"--fps {fps:g} ignored: a recording file carries its own rate (--fps is for --stream)")
    # The recording first: its errors need no model, and they are the likelier ones.
    rec = _calibrate(_read_input(input, format, sensor_map), calibration, str(input))
    loaded = loading.load_model(checkpoint, precision=precision)
    model_fps = rates.model_fps(loaded)
    window = rate.window_frames(rate.ONLINE_WINDOW_S if window_seconds is None else window_seconds, model_fps) \
        if window is None else tuple(window)
    present = np.asarray(getattr(rec, "present", None) if getattr(rec, "present", None) is not None
                         else np.ones(len(skeleton.SENSOR_NAMES), bool), bool)
    pred = predict_recording(loaded, np.asarray(rec.ori, np.float32), float(rec.fps), acc=rec.acc, mode=mode,
                             window=window, mc_samples=mc_samples, seed=seed, present=present, smooth=smooth)
    info = {"smooth": f"RTS, accel_psd {smoothing.DEFAULT_ACCEL_PSD:g} rad^2/s^3" if smooth else None,
            "checkpoint": str(checkpoint), "input": str(input), "mode": mode, "window": list(window),
            "window_seconds": [w / model_fps for w in window], "model_fps": model_fps,
            "mc_samples": int(mc_samples), "seed": int(seed), "input_fps": float(rec.fps),
            "sigma_scale": float(loaded.meta.get("sigma_scale", 1.0)),
            "novelty_alpha": None if loaded.meta.get("novelty") is None else float(loaded.meta["novelty"].alpha),
            "confidence": "exp(-rms(sigma) / 10 deg) per frame",
            "missing_sensors": [n for n, p in zip(skeleton.SENSOR_NAMES, present) if not p],
            "unobserved_joints": [skeleton.JOINT_NAMES[j] for j, o in zip(skeleton.PREDICTED_JOINTS,
                                                                          pred.joint_observed) if not o]}
    path = write_prediction(pred, out, info=info)
    via = "" if rate.same_rate(rec.fps, model_fps) else f" (model at {model_fps:g} Hz; converted both ways)"
    print(f"imupose predict: {pred.pose.shape[0]} frames @ {pred.fps:g} Hz{via}, mean confidence "
          f"{float(pred.confidence.mean()):.3f}, mean sigma {np.degrees(pred.sigma.mean()):.2f} deg -> {path}")
    novel = novelty_summary(pred.input_distance)
    if novel:
        print(f"imupose predict: {novel}")
    if info["missing_sensors"]:
        print(f"imupose predict: no sensor for {', '.join(info['missing_sensors'])}: sigma of "
              f"{', '.join(info['unobserved_joints'])} is at least their angle spread over the training data "
              f"(sensor_present / joint_observed in the output)", file=sys.stderr)
    return pred


NOVEL_DISTANCE = 2.0  # input distance above which a frame counts as unlike the calibration data


def novelty_summary(input_distance) -> str:
    """One line on how unlike the calibration inputs a recording is ('' when the model has no novelty data)."""
    d = np.asarray(input_distance, np.float64)
    if d.size == 0 or not np.all(np.isfinite(d)):
        return ""
    share = float(np.mean(d > NOVEL_DISTANCE))
    line = (f"input distance median {np.median(d):.2f} (1 = a typical calibration frame); {100 * share:.0f}% of "
            f"frames above {NOVEL_DISTANCE:g}")
    if share > 0.25:
        line += ": much of this recording is unlike the training motion; sigma is widened there, expect larger errors"
    return line


def _sinks(vmc) -> list:
    """The live outputs a stream sends every pose to, besides stdout: `on_result(result, root, latency_s)` callables
    (`--vmc`: `imupose.apps.vmc.VmcSender`)."""
    if vmc is None:
        return []
    from imupose.apps import vmc as vmc_lib  # lazy: python-osc loads only with --vmc

    return [vmc_lib.VmcSender(vmc)]


def _fan_out(sinks: list):
    """One `on_result` callable for several sinks (None for none)."""
    sinks = [s for s in sinks if s is not None]
    if len(sinks) <= 1:
        return sinks[0] if sinks else None

    def on_result(result, root, latency_s):
        for s in sinks:
            s(result, root, latency_s)
    return on_result


def _run_stream(checkpoint, input, window, mc_samples, seed, calibration, stride, window_seconds=None,
                fps=None, view=False, port=0, precision=None, sinks=()) -> dict:
    import sys

    infer.check_mc_samples(mc_samples, what="--mc-samples", keyed=False)
    if fps is not None and not fps > 0:
        raise InputError(f"--fps: must be a positive number, got {fps}")
    viewer = None
    if view:
        from imupose.apps import view as view_lib  # lazy: the browser viewer (viser) loads only with --view

        viewer = view_lib.Viewer(port, title="imupose live")
    try:
        loaded = loading.load_model(checkpoint, precision=precision)
        if window is None:
            window = rate.window_frames(rate.ONLINE_WINDOW_S if window_seconds is None else window_seconds,
                                        rates.model_fps(loaded))
        pred = stream_rates.make_stream(loaded, fps=fps, past=window[0], future=window[1], stride=stride,
                                        mc_samples=mc_samples, key=jax.random.key(seed))
        settings = dict(outfile=sys.stdout, mc_samples=mc_samples, seed=seed, calibration=calibration,
                        predictor=pred,
                        on_result=_fan_out([None if viewer is None else viewer.live_pose, *sinks]))
        if viewer is not None:
            viewer.live_start(float(fps or rates.model_fps(loaded)))
            print(f"imupose predict --stream: live view at {viewer.url}", file=sys.stderr, flush=True)
        if input in (None, "-"):
            summary = stream_lib.run_stream(loaded, infile=sys.stdin, **settings)
        else:
            with open(input, encoding="utf-8") as src:
                summary = stream_lib.run_stream(loaded, infile=src, **settings)
        print(f"imupose predict --stream: {summary.get('poses')} poses from {summary.get('frames')} frames",
              file=sys.stderr, flush=True)
        if viewer is not None:
            print("imupose predict --stream: stream ended; the viewer stays up (Ctrl-C to stop)", file=sys.stderr,
                  flush=True)
            view_lib.wait_for_signal(check=viewer.check_alive)
    finally:
        if viewer is not None:
            viewer.stop()
    return summary
