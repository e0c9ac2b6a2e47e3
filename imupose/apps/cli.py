"""The `imupose` command line: argument parsing only; each command calls into the library."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import warnings

from imupose.core.errors import InputError


def _window(text: str) -> tuple[int, int]:
    try:
        past, future = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--window: expected PAST,FUTURE (e.g. 130,30), got {text!r}")
    if past < 0 or future < 0:
        raise argparse.ArgumentTypeError(f"--window: sizes must be >= 0, got {text!r}")
    return past, future


WINDOW_SECONDS_MAX = 1000.0  # seconds on either side of an online window (then also at most WINDOW_MAX frames)


def _window_seconds(text: str) -> tuple[float, float]:
    try:
        past, future = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--window-seconds: expected PAST,FUTURE (e.g. 2.17,0.5), got {text!r}")
    return past, future  # the range: check_numbers (one line, exit 2)


_WINDOW_HELP = ("online window PAST,FUTURE in frames at the model's rate (default: 2.17 s and 0.5 s, "
                "i.e. 130,30 for a 60 Hz model, 65,15 for a 30 Hz one)")
_WINDOW_S_HELP = "online window PAST,FUTURE in seconds (instead of --window; default: 2.17,0.5)"
_PRECISION_HELP = ("matmul precision of inference: bfloat16 = bf16 matmul inputs with float32 accumulation, ~1.6x "
                   "faster on CPUs with bf16 matrix units (AMX), results within ~0.02 deg (default: the model's "
                   "own, the precision it was trained with: bfloat16 for the shipped paper6, float32 for pitchroll3)")


def _fps_or_source(text: str):
    if text.strip().lower() == "source":
        return "source"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fps: expected a rate in Hz or 'source', got {text!r}") from None


SPLIT_MAX = 100.0  # each weight of --split (percentages; they need not add up to 100)


def _split(text: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(v) for v in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"--split: expected TRAIN,VAL,TEST (e.g. 70,20,10), got {text!r}")
    return parts  # the range: check_numbers (one line, exit 2)


# Ranges of numeric options, checked before a command runs (one line, exit 2; docs/errors_and_recovery.md):
# dest -> (low, high, low inclusive). Values outside give an InputError naming the option.
NUMBER_RANGES = {
    "fps": (0.0, 10000.0, False), "seconds": (0.0, 600.0, False), "mc_samples": (1, 1000, True),
    "seed": (0, 2**31 - 1, True), "workers": (0, 256, True), "stride": (1, 100_000, True),
    "novelty_alpha": (0.0, 10.0, True),
}
WINDOW_MAX = 100_000  # frames on either side of an online window


def check_numbers(a: argparse.Namespace) -> None:
    """Refuses NaN, inf and out-of-range numeric options (before anything is read or written).

    Raises:
      InputError: naming the option, its value and the allowed range.
    """
    import math

    for dest, (lo, hi, incl) in NUMBER_RANGES.items():
        v = getattr(a, dest, None)
        if not isinstance(v, (int, float)) or isinstance(v, bool):  # None, or a word such as --fps source
            continue
        opt = "--" + dest.replace("_", "-")
        if isinstance(v, float) and not math.isfinite(v):
            raise InputError(f"{opt}: must be a finite number, got {v}")
        if (v < lo if incl else v <= lo) or v > hi:
            def num(x):  # integers in full (2147483647, not 2.14748e+09), floats short
                return str(x) if isinstance(x, int) else f"{x:g}"

            shown = num(v) if len(num(v)) <= 40 else num(v)[:40] + "..."
            raise InputError(f"{opt}: must be {'>=' if incl else '>'} {num(lo)} and <= {num(hi)}, got {shown}")
    ws = getattr(a, "window_seconds", None)
    if ws is not None and not all(0 <= w <= WINDOW_SECONDS_MAX for w in ws):  # NaN and inf fail too
        raise InputError(f"--window-seconds: each side must be a finite number of seconds >= 0 and <= "
                         f"{WINDOW_SECONDS_MAX:g}, got {ws[0]:g},{ws[1]:g}")
    split = getattr(a, "split", None)
    if isinstance(split, tuple) and (not all(0 <= w <= SPLIT_MAX for w in split) or sum(split) <= 0):
        raise InputError(f"--split: each weight must be a finite number >= 0 and <= {SPLIT_MAX:g}, not all 0 "
                         f"(e.g. 70,20,10), got {','.join(f'{w:g}' for w in split)}")
    window = getattr(a, "window", None)
    if window is not None and max(window) > WINDOW_MAX:
        raise InputError(f"--window: each side must be <= {WINDOW_MAX} frames, got {window[0]},{window[1]}")


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, sort_keys=True))


# Each handler imports its module lazily so `imupose --help` stays fast.


def _cmd_demo(a):
    from imupose.apps import demo  # lazy: CLI start-up imports no JAX

    return demo.run_demo(out=a.out, checkpoint=a.checkpoint, data=a.data, seconds=a.seconds, seed=a.seed)


def _cmd_prepare(a):
    from imupose.data import bank  # lazy: CLI start-up imports no JAX

    summary = bank.prepare(
        a.sources, a.out, fps=a.fps, skeleton=a.skeleton, split=a.split, seed=a.seed,
        workers=a.workers, progress=not a.json, splits_from=a.splits_from, on_check_fail=a.on_check_fail,
    )
    for s in summary.get("skipped", []):  # every ignored input is named on stderr, not only in the summary
        print(f"imupose prepare: warning: skipped {s['file']}: {s['reason']}", file=sys.stderr)
    if a.json:
        _print_json(summary)
    else:
        print(bank.format_summary(summary))


def _cmd_inspect(a):
    from imupose.io import skeleton_report as inspect_lib  # NumPy only

    report = inspect_lib.inspect_file(a.file, skeleton=a.skeleton)
    if a.write_map:
        inspect_lib.write_map(report, a.write_map)
        print(f"imupose inspect: wrote the joint map to {a.write_map} (edit it, then pass --skeleton "
              f"{a.write_map})", file=sys.stderr)
    if a.json:
        _print_json(inspect_lib.as_json(report))
    else:
        print(inspect_lib.format_report(report))


def _cmd_info(a):
    from imupose.data import bank  # lazy: CLI start-up imports no JAX

    summary = bank.Bank(a.bank).summary()
    if a.json:
        _print_json(summary)
    else:
        print(bank.format_summary(summary))


def _cmd_train(a):
    from imupose.core import configs  # lazy: CLI start-up imports no JAX

    if not str(a.workdir).strip():
        raise InputError("--workdir: empty; give a folder for the checkpoints (default: runs/train)")
    cfg = configs.get_config(a.config, a.set)  # validate overrides before the heavy imports
    from imupose.training import train  # lazy: CLI start-up imports no JAX

    result = train.run_training(cfg, workdir=a.workdir, data=a.data, init_from=a.init_from,
                                continue_from=a.continue_from)
    on = "val MPJAE" if result.get("select_on") == "val_mpjae" else "val loss"
    print(f"training finished: best step {result['best_step']} (on {on}: {result['best_score']:.4g}), val loss there "
          f"{result['best_val_loss']:.4f}; checkpoints in {result['workdir']}")


def _cmd_evaluate(a):
    from imupose.evaluation import evaluate  # lazy: CLI start-up imports no JAX

    evaluate.run_evaluate(
        checkpoint=a.checkpoint, data=a.data, split=a.split, mode=a.mode, window=a.window,
        mc_samples=a.mc_samples, fps=a.fps, perturb=a.perturb, json_out=a.json, plots=a.plots,
        seed=a.seed, novelty_alpha=a.novelty_alpha, window_seconds=a.window_seconds, stride=a.stride, smooth=a.smooth,
        sigma_calibration=a.sigma_calibration, precision=a.precision, scale_objective=a.scale_objective,
        strict=a.strict,
    )


def _cmd_predict(a):
    from imupose.apps import predict  # lazy: CLI start-up imports no JAX

    predict.run_predict(
        checkpoint=a.checkpoint, input=a.input, format=a.format, out=a.out, mode=a.mode,
        window=a.window, mc_samples=a.mc_samples, stream=a.stream, calibration=a.calibration,
        sensor_map=a.sensor_map, seed=a.seed, stride=a.stride, window_seconds=a.window_seconds, fps=a.fps,
        smooth=a.smooth, view=a.view, port=a.port, precision=a.precision, vmc=a.vmc,
    )


def _cmd_doctor(a):
    from imupose.apps import doctor  # lazy: CLI start-up imports no JAX

    return doctor.run_doctor(a.recording, format=a.format, sensor_map=a.sensor_map, calibration=a.calibration,
                             fps=a.fps, fixes=a.fix, write_fixed=a.write_fixed, json_out=a.json,
                             checkpoint=None if a.no_model else a.checkpoint)


def _cmd_view(a):
    from imupose.apps import view  # lazy: CLI start-up imports no JAX

    view.run_view(a.prediction, truth=a.truth, truth_clip=a.truth_clip, port=a.port)


def _cmd_calibrate(a):
    from imupose.io import sensor_calibration as calibration  # lazy: CLI start-up imports no JAX

    calibration.run_calibrate(
        input=a.input, format=a.format, out=a.out, pose=a.pose, seconds=a.seconds,
        sensor_map=a.sensor_map,
    )


def _cmd_bench(a):
    from imupose.apps import bench  # lazy: CLI start-up imports no JAX

    bench.run_bench(json_out=a.json, quick=a.quick)


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows "(default: X)" after every option's help, except where the help already says what the default is
    (or the option is a flag, or required)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("default" in text or action.default is None or action.default is False
                or action.default is argparse.SUPPRESS or action.required):
            return text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="imupose",
        description="3D human pose with calibrated per-joint uncertainty from six IMUs (BiRAE).",
    )
    p.add_argument("--debug", action="store_true", help="show Python tracebacks on errors")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # --debug is accepted before or after the command name.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show Python tracebacks on errors")

    s = sub.add_parser("demo", parents=[common], help="procedural motion -> virtual IMUs -> pose with uncertainty; writes a report", description="procedural motion -> virtual IMUs -> pose with uncertainty; writes a report", formatter_class=_Formatter)
    s.add_argument("--out", default="imupose-demo", help="report folder (default: %(default)s)")
    s.add_argument("--checkpoint", default="paper6", help="checkpoint dir or shipped model name")
    s.add_argument("--data", default=None, help="'bandai': also evaluate on held-out Bandai motion (default: procedural motion only)")
    s.add_argument("--seconds", type=float, default=8.0, help="length of generated motion")
    s.add_argument("--seed", type=int, default=0, help="motion, split and dropout seed")
    s.set_defaults(func=_cmd_demo)

    s = sub.add_parser("prepare", parents=[common], help="mocap files/archives -> motion bank (SMPL-24, resampled, split)", description="mocap files/archives -> motion bank (SMPL-24, resampled, split)", formatter_class=_Formatter)
    s.add_argument("sources", nargs="+", help="BVH/AMASS files, directories, or .tar/.tar.xz/.tar.gz/.zip")
    s.add_argument("--out", required=True, help="bank directory to write")
    s.add_argument("--fps", type=_fps_or_source, default=60.0,
                   help="target frame rate in Hz, or 'source' to keep the files' capture rate (30 for the Bandai "
                        "sets; all files must share it) (default: %(default)s)")
    s.add_argument("--skeleton", default="auto",
                   help="auto (built-in by joint names, else detected by structure; see `imupose inspect`), "
                        "bandai|cmu|xsens|smpl, or a joint-map JSON file (default: %(default)s)")
    s.add_argument("--on-check-fail", default="auto", choices=["auto", "skip", "keep"],
                   help="a file failing the retargeting self-check: skip it, keep it, or auto: skip it unless a "
                        "built-in map (bandai|cmu|xsens|smpl) retargeted it; reported in meta.json either way "
                        "(default: %(default)s)")
    s.add_argument("--split", type=_split, default=(70.0, 20.0, 10.0), help="train,val,test percentages")
    s.add_argument("--seed", type=int, default=0, help="split seed")
    s.add_argument("--splits-from", default="default", metavar="BANK|FILE|default|none",
                   help="clips keep the split recorded in this bank or splits file (new clips get the per-name rule, "
                        "which never moves a clip when others are added); 'default': the shipped models' training "
                        "bank (Bandai ds1+ds2) at the default split and seed; 'none': the rule only")
    s.add_argument("--workers", type=int, default=0, help="parser processes (0 = one per core)")
    s.add_argument("--json", action="store_true", help="print a JSON summary")
    s.set_defaults(func=_cmd_prepare)

    s = sub.add_parser("inspect", parents=[common], help="the skeleton of a BVH/AMC file: joint map, units, up axis, self-check", description="the skeleton of a BVH/AMC file: joint map, units, up axis, self-check", formatter_class=_Formatter)
    s.add_argument("file", help="a .bvh file, or an .amc file with its .asf beside it")
    s.add_argument("--skeleton", default="auto",
                   help="auto|bandai|cmu|xsens|smpl or a joint-map JSON file (default: %(default)s)")
    s.add_argument("--write-map", default=None, metavar="MAP.json",
                   help="write the joint map used to this JSON file, to edit and pass as --skeleton (default: none)")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.set_defaults(func=_cmd_inspect)

    s = sub.add_parser("info", parents=[common], help="summary of an existing motion bank", description="summary of an existing motion bank", formatter_class=_Formatter)
    s.add_argument("bank", help="motion bank directory (from `imupose prepare`)")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("train", parents=[common], help="train a BiRAE model (resumes if WORKDIR has checkpoints)", description="train a BiRAE model (resumes if WORKDIR has checkpoints)", formatter_class=_Formatter)
    s.add_argument("--config", default="paper6", help="paper6|zhou6|pitchroll3|pitchroll3_rate|dip9acc|tiny")
    s.add_argument("--data", default=None, help="motion bank; default: the built-in procedural generator")
    s.add_argument("--workdir", default="runs/train", help="checkpoints, config and metrics (default: %(default)s)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set model.hidden=256 (repeatable)")
    s.add_argument("--init-from", default=None, metavar="CKPT",
                   help="start from these weights (fine-tuning: fresh optimiser, learning rate from its start; "
                        "default: random initialisation)")
    s.add_argument("--continue-from", default=None, metavar="DIR",
                   help="continue that run in a new WORKDIR: its float32 state (parameters, Adam, step, schedule) "
                        "from a training workdir; from exported weights, the schedule resumes at their step (default: a new run)")
    s.set_defaults(func=_cmd_train)

    s = sub.add_parser("evaluate", parents=[common], help="accuracy and uncertainty metrics on a bank split", description="accuracy and uncertainty metrics on a bank split", formatter_class=_Formatter)
    s.add_argument("--checkpoint", required=True, help="checkpoint dir or shipped model name")
    s.add_argument("--data", required=True, help="motion bank")
    s.add_argument("--split", default="test", choices=["train", "val", "test"], help="bank split to evaluate")
    s.add_argument("--mode", default="offline", choices=["offline", "online"],
                   help="offline: whole clips (both directions); online: sliding windows (--window, --stride)")
    s.add_argument("--window", type=_window, default=None, help=_WINDOW_HELP)
    s.add_argument("--window-seconds", type=_window_seconds, default=None, metavar="PAST,FUTURE", help=_WINDOW_S_HELP)
    s.add_argument("--mc-samples", type=int, default=20, help="MC dropout passes (1 = dropout off)")
    s.add_argument("--stride", type=int, default=None,
                   help="--mode online: the streaming predictor's scheme, one window of PAST+STRIDE+FUTURE frames "
                        "every STRIDE frames (about 1/STRIDE of the compute; 20 = predict --stream's default); "
                        "default: one window per frame")
    s.add_argument("--fps", type=float, default=None,
                   help="sensor rate in Hz: the motion and truth are resampled to it, sensors synthesised at it, "
                        "converted to the model's rate and the predictions back (default: the bank's rate)")
    s.add_argument("--perturb", default="none", choices=["none", "noise", "magnetic"],
                   help="test-time sensor perturbation (seeded)")
    s.add_argument("--json", default=None, metavar="OUT", help="write metrics JSON here (default: print the table only)")
    s.add_argument("--plots", default=None, metavar="DIR", help="write PNG plots here (default: no plots)")
    s.add_argument("--seed", type=int, default=0, help="dropout and perturbation seed")
    s.add_argument("--smooth", action="store_true",
                   help="score the predictions smoothed as `imupose predict --smooth` does (offline; default: off)")
    s.add_argument("--novelty-alpha", type=float, default=None, metavar="A",
                   help="fix the input-novelty exponent (e.g. from cross-content calibration) instead of "
                        "fitting it on val; the scale is still fitted (default: fitted on val)")
    s.add_argument("--sigma-calibration", default="val", choices=["val", "stored"],
                   help="val: fit the sigma scale and input-novelty term on the bank's val split (predicts it "
                        "too); stored: no val pass (about 1/3 of the time), uncertainty as `imupose predict` "
                        "outputs it")
    s.add_argument("--scale-objective", default="coverage", choices=["coverage", "nll"],
                   help="how the fitted sigma scales are chosen: coverage (68.27%% of the val errors within 1 "
                        "sigma) or nll (Gaussian NLL, which over-covers when errors are heavy-tailed)")
    s.add_argument("--precision", default=None, choices=["float32", "bfloat16"], help=_PRECISION_HELP)
    s.add_argument("--strict", action="store_true",
                   help="refuse when a clip of the split is among those the model trained or selected on (its "
                        "clips.json), or when the model has no such record (default: warn)")
    s.set_defaults(func=_cmd_evaluate)

    s = sub.add_parser("predict", parents=[common], help="pose + sigma from a sensor recording", description="pose + sigma from a sensor recording", formatter_class=_Formatter)
    s.add_argument("--checkpoint", default="paper6", help="checkpoint dir or shipped model name")
    s.add_argument("--input", default=None, help="recording file ('-' or --stream: stdin; default: stdin with --stream, else required)")
    s.add_argument("--format", default="auto", help="auto|transpose|dip|totalcapture|mvnx|xsens|npz|csv")
    s.add_argument("--out", default=None, help=".npz, .json or .bvh output (no default: required without --stream)")
    s.add_argument("--mode", default="offline", choices=["offline", "online"],
                   help="offline: the whole recording at once; online: sliding windows (--window)")
    s.add_argument("--window", type=_window, default=None, help=_WINDOW_HELP)
    s.add_argument("--window-seconds", type=_window_seconds, default=None, metavar="PAST,FUTURE", help=_WINDOW_S_HELP)
    s.add_argument("--mc-samples", type=int, default=None, help="MC dropout passes (default 20; 4 with --stream)")
    s.add_argument("--stream", action="store_true",
                   help="read frames line by line (JSON or 54 CSV numbers) from --input or stdin, write JSON lines")
    s.add_argument("--stride", type=int, default=None,
                   help="--stream: poses per window run, frames at the model's rate (default 1/3 s: 20 at 60 Hz)")
    s.add_argument("--fps", type=float, default=None,
                   help="--stream: rate of the input lines in Hz (default: the model's); a recording file "
                        "carries its own. Output: one pose per input frame")
    s.add_argument("--smooth", action="store_true",
                   help="smooth the result (uncertainty-aware RTS smoother on the exp-map components; its "
                        "posterior sigma is the output sigma; not with --stream; default: off)")
    s.add_argument("--calibration", default=None, help="calibration JSON from `imupose calibrate` (default: none; raw recordings need one)")
    s.add_argument("--sensor-map", default=None, help="sensor id -> body position map (JSON file or a=b,...), for mvnx and xsens files "
                        "(default: the file's own labels)")
    s.add_argument("--seed", type=int, default=0, help="dropout seed")
    s.add_argument("--view", action="store_true",
                   help="--stream: also show the poses live in the browser viewer (needs the [view] extra)")
    s.add_argument("--port", type=int, default=0, help="--view: viewer port on 127.0.0.1 (default 0: a free port)")
    s.add_argument("--vmc", nargs="?", const="127.0.0.1:39539", default=None, metavar="HOST:PORT",
                   help="--stream: also send every pose over the VMC protocol (OSC/UDP) to VSeeFace, Warudo, EVMC4U "
                        "or VMC4B (needs the [vmc] extra; HOST:PORT default 127.0.0.1:39539; default: off)")
    s.add_argument("--precision", default=None, choices=["float32", "bfloat16"], help=_PRECISION_HELP)
    s.set_defaults(func=_cmd_predict)

    s = sub.add_parser("doctor", parents=[common], help="what is wrong with a recording, and the fix (exit 3: problems found)", description="what is wrong with a recording, and the fix (exit 3: problems found)", formatter_class=_Formatter)
    s.add_argument("recording", help="recording file, any format predict reads")
    s.add_argument("--format", default="auto", help="auto|transpose|dip|totalcapture|mvnx|xsens|npz|csv")
    s.add_argument("--sensor-map", default=None, help="sensor id -> body position map (JSON file or a=b,...), for mvnx and xsens files "
                        "(default: the file's own labels)")
    s.add_argument("--calibration", default=None, help="calibration JSON from `imupose calibrate` (default: none; the body-frame checks of raw recordings need one)")
    s.add_argument("--fps", type=float, default=None, help="sample rate in Hz where the format has none (default: the file's)")
    s.add_argument("--fix", action="append", default=[], metavar="NAME",
                   help="apply a fix a report named before checking (repeatable, in order; e.g. xyzw, transpose, "
                        "up+z, mirror-x, swap-forearms, swap-head-pelvis, acc-g, interpolate-held)")
    s.add_argument("--write-fixed", default=None, metavar="OUT.npz",
                   help="write the recording after --fix as npz (the plain layout `imupose predict` reads; default: none)")
    s.add_argument("--checkpoint", default="paper6", help="model whose input distance is supporting evidence")
    s.add_argument("--no-model", action="store_true", help="physical checks only (no model is loaded)")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.set_defaults(func=_cmd_doctor)

    s = sub.add_parser("view", parents=[common], help="the pose in 3D in the browser: a prediction, AMASS npz, BVH or AMC", description="the pose in 3D in the browser: a prediction, AMASS npz, BVH or AMC", formatter_class=_Formatter)
    s.add_argument("prediction", help="`imupose predict` output (.npz/.json), an AMASS-layout .npz, a .bvh or an .amc (its .asf beside it)")
    s.add_argument("--truth", default=None, help="overlay: a .bvh, .amc or AMASS .npz file, or a motion bank directory (default: none)")
    s.add_argument("--truth-clip", default=None, help="--truth BANK: clip index or part of its name (default 0)")
    s.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (default 0: a free port)")
    s.set_defaults(func=_cmd_view)

    s = sub.add_parser("calibrate", parents=[common], help="sensor-to-segment calibration from a static pose (eq. 2)", description="sensor-to-segment calibration from a static pose (eq. 2)", formatter_class=_Formatter)
    s.add_argument("--input", required=True, help="recording with raw sensor orientations (calibrated=false)")
    s.add_argument("--format", default="auto", help="auto|transpose|dip|totalcapture|mvnx|xsens|npz|csv")
    s.add_argument("--out", required=True, help="calibration JSON to write")
    s.add_argument("--pose", default="ipose", choices=["ipose", "tpose"], help="the static pose held at the start")
    s.add_argument("--seconds", type=float, default=1.0, help="length of the static segment at the start")
    s.add_argument("--sensor-map", default=None,
                   help="sensor id -> body position map (JSON file or a=b,...), for mvnx and xsens files; "
                        "default: the file's own labels")
    s.set_defaults(func=_cmd_calibrate)

    s = sub.add_parser("bench", parents=[common], help="training and inference speed, against PyTorch when installed", description="training and inference speed, against PyTorch when installed", formatter_class=_Formatter)
    s.add_argument("--json", default=None, metavar="OUT", help="write the results as JSON here; default: none")
    s.add_argument("--quick", action="store_true", help="small shapes, few repeats")
    s.set_defaults(func=_cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    old_format = warnings.formatwarning
    if not args.debug:  # library warnings (input fixed up, resampling, a damaged checkpoint skipped): one line each
        warnings.formatwarning = lambda message, *_a, **_k: f"imupose {args.command}: warning: {message}\n"
    try:
        check_numbers(args)
        status = args.func(args)
    except KeyboardInterrupt as e:
        # Ctrl-C (or SIGTERM during training, see train.Interrupted): exit 128 + signal number, as a shell does.
        if args.debug:
            raise
        signum = int(getattr(e, "signum", signal.SIGINT))
        print(f"imupose {args.command}: interrupted" + (f" ({e})" if str(e) else ""), file=sys.stderr)
        return 128 + signum
    except (RecursionError, MemoryError) as e:
        # Last line of defence: the readers check nesting and sizes first (imupose.core.limits).
        if args.debug:
            raise
        what = "an input is nested too deeply" if isinstance(e, RecursionError) else "out of memory"
        print(f"imupose {args.command}: error: {what} ({type(e).__name__}); see the limits in "
              f"docs/errors_and_recovery.md", file=sys.stderr)
        return 2
    except (InputError, ValueError, FileNotFoundError, PermissionError, IsADirectoryError, OSError) as e:
        if args.debug:
            raise
        msg = str(e) or type(e).__name__
        print(f"imupose {args.command}: error: {msg.splitlines()[0] if msg else msg}", file=sys.stderr)
        return 2
    finally:
        warnings.formatwarning = old_format
    # A command's own status passes through (`doctor`: 3 = problems found); the others return data or None.
    return status if isinstance(status, int) and not isinstance(status, bool) else 0


if __name__ == "__main__":
    sys.exit(main())
