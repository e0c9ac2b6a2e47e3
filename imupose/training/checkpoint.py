"""Checkpoint layout, Orbax manager, loading trained weights and the shipped-weights format.

A model for inference, with its stored calibration, is loaded by `imupose.inference.loading.load_model`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import pathlib
import shutil
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from imupose.core import configs, fileio, limits, manifest, npz
from imupose.core.errors import InputError
from imupose.core.version import __version__
from imupose.network import model
from imupose.training import clip_record, parallel
from imupose.training import state as state_lib

# Layout of a training workdir:
#   WORKDIR/config.json          the run's config (configs.to_json), also copied into ckpt/
#   WORKDIR/metrics.jsonl        one JSON object per log/eval line
#   WORKDIR/calibration.json     {"sigma_scale": s[, "novelty": {...}]} once `save_sigma_scale` ran (optional)
#   WORKDIR/ckpt/config.json     config of the checkpoints (evaluate/predict need only this directory)
#   WORKDIR/ckpt/model.json      encodings: input/output kind, rate/acc inputs, fps, dims
#   WORKDIR/ckpt/<step>/state    the flax TrainState (Orbax StandardSave)
#   WORKDIR/ckpt/<step>/meta     JSON: data-pipeline position (epoch, batch_in_epoch, step), early-stopping
#                                state, config and encodings, so each step directory is self-contained
#   WORKDIR/ckpt/<step>/imupose_files.json  size and sha256 of every file under state/ and meta/, written once
#                                Orbax has committed the step; loading checks it, so a truncated or altered
#                                checkpoint is never used
# Orbax keeps LatestN(1) (for resuming) united with BestN(1) by validation loss (for evaluation).
# A shipped-weights directory (`export_weights`) holds params.npz, config.json, meta.json and README.md.

CKPT_SUBDIR = "ckpt"
MANIFEST = "imupose_files.json"
WEIGHTS_DIR = pathlib.Path(__file__).resolve().parents[1] / "weights"
SHIPPED_FORMAT = "imupose-weights-v1"


class LoadedModel(NamedTuple):
    """A trained model ready for `model.apply(params, x, config=config.model, ...)`.

    meta: dict with at least sigma_scale (float, 1.0 unless calibrated), calibration_file (the
      calibration.json it came from, or None), step, format ("orbax" | "npz"), path (the model directory),
      input_kind and output_kind; `imupose.inference.loading.load_model` adds novelty (an
      `imupose.inference.novelty.InputNovelty`, or None).
    """

    config: configs.Config
    params: Any
    meta: dict


def _score(m) -> float:
    """The selection measure a step was saved with (`train.select_on`); val_loss for steps saved before it."""
    return m.get("score", m["val_loss"])


def manager_options(*, read_only: bool = False) -> ocp.CheckpointManagerOptions:
    """Options of the conventions' recipe: best_fn on the selection score, LatestN(1) united with BestN(1)."""
    policy = ocp.checkpoint_managers.AnyPreservationPolicy([
        ocp.checkpoint_managers.LatestN(1),
        ocp.checkpoint_managers.BestN(get_metric_fn=_score, reverse=True, n=1),
    ])
    extra = {"save_interval_steps": 0, "create": False} if read_only else {}
    return ocp.CheckpointManagerOptions(
        best_fn=_score, best_mode="min", preservation_policy=policy, read_only=read_only, **extra,
    )


@contextlib.contextmanager
def _quiet_absl():
    """Orbax logs a warning for every read-only manager; loading a model for inference is not news."""
    logger = logging.getLogger("absl")
    old = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(old)


def open_manager(workdir, *, read_only: bool = False) -> ocp.CheckpointManager:
    """The CheckpointManager of WORKDIR/ckpt; use it as a context manager.

    Orbax reads every step's metrics file when it opens a directory and fails on a damaged one: read-only, that
    is an `InputError` naming the file; for training, the step is moved aside (see `restore_latest`) with a
    warning.
    """
    d = ckpt_dir(workdir)
    _check_metrics(d, move_aside=not read_only)
    if not read_only:
        parallel.barrier("open-manager")  # multi-process: after process 0 moved damaged steps aside
    return ocp.CheckpointManager(d.absolute(), options=manager_options(read_only=read_only))


def _check_metrics(d: pathlib.Path, *, move_aside: bool) -> None:
    if not d.is_dir():
        return
    for s in sorted((c for c in d.iterdir() if c.name.isdigit()), key=lambda c: int(c.name)):
        f = s / "metrics" / "metrics"
        if not f.is_file():
            continue
        try:
            ok = isinstance(limits.loads_json(f.read_text(), str(f)), dict)
            problem = "" if ok else "not a JSON object"
        except (OSError, ValueError) as e:
            problem = _first_line(e)
        if not problem:
            continue
        if not move_aside:
            raise InputError(f"{f}: damaged checkpoint metrics ({problem}); restore the file or move the step "
                             f"directory {s} away")
        if jax.process_index() != 0:  # multi-process: process 0 moves it (see open_manager)
            continue
        dest = _move_aside(s)
        warnings.warn(f"{f}: damaged checkpoint metrics ({problem}); step {s.name} moved to {dest}", stacklevel=3)


def _move_aside(src: pathlib.Path) -> pathlib.Path:
    """Renames a damaged step directory to corrupt-<step>[-n] (kept for inspection; Orbax ignores it)."""
    dest, n = src.with_name(f"corrupt-{src.name}"), 1
    while dest.exists():
        dest, n = src.with_name(f"corrupt-{src.name}-{n}"), n + 1
    src.rename(dest)
    return dest


def ckpt_dir(workdir) -> pathlib.Path:
    return pathlib.Path(workdir) / CKPT_SUBDIR


def encoding_info(cfg: configs.Config) -> dict:
    """What a consumer needs to build inputs and decode outputs of this model."""
    d = cfg.data
    return {
        "input_kind": d.input_kind, "output_kind": d.output_kind, "use_rate": d.use_rate,
        "use_acc": d.use_acc, "fps": d.fps, "input_dim": cfg.model.input_dim,
        "output_dim": cfg.model.output_dim, "aux_dim": cfg.model.aux_dim,
    }


def write_run_files(workdir, cfg: configs.Config) -> None:
    """config.json in WORKDIR and WORKDIR/ckpt, model.json (encodings) in WORKDIR/ckpt."""
    d = ckpt_dir(workdir)
    d.mkdir(parents=True, exist_ok=True)
    text = configs.to_json(cfg)
    for path in (pathlib.Path(workdir) / "config.json", d / "config.json"):
        fileio.write_text_atomic(path, text)
    fileio.write_text_atomic(d / "model.json", json.dumps(encoding_info(cfg), indent=2, sort_keys=True))
    manifest.write_model_manifest(workdir)


def finite_or_big(v: float) -> float:
    """Orbax stores metrics as JSON: NaN/inf become a large finite number (never 'best')."""
    v = float(v)
    return v if math.isfinite(v) else 1e30


def save(mngr: ocp.CheckpointManager, step: int, state, meta: dict, val_loss: float, score: float | None = None,
         val_mpjae_deg: float | None = None) -> None:
    """Saves the TrainState (a host copy, so donated device buffers can be reused) and the meta JSON, waits
    for Orbax to commit the step and writes its integrity manifest (`MANIFEST`). `score` (lower is better; default
    val_loss) picks the best step."""
    host_state = jax.device_get(state)
    mngr.save(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardSave(host_state), meta=ocp.args.JsonSave(meta)),
        metrics={"val_loss": finite_or_big(val_loss), "score": finite_or_big(val_loss if score is None else score),
                 **({} if val_mpjae_deg is None else {"val_mpjae_deg": finite_or_big(val_mpjae_deg)})},
    )
    mngr.wait_until_finished()
    d = step_dir(mngr, step)
    if jax.process_index() == 0 and d.is_dir():  # one writer on multi-host runs (a shared file system)
        write_manifest(d)


def step_dir(mngr: ocp.CheckpointManager, step: int) -> pathlib.Path:
    return pathlib.Path(str(mngr.directory)) / str(int(step))


# What `restore` reads, and metrics/ (the validation loss that picks the best step): an edited one is reported.
_MANIFEST_ITEMS = ("state", "meta", "metrics")


def write_manifest(d: pathlib.Path) -> None:
    """Records size and sha256 of every file of the committed step directory `d` that restoring reads."""
    files = {f.relative_to(d).as_posix(): {"size": f.stat().st_size, "sha256": manifest.sha256(f)}
             for item in _MANIFEST_ITEMS for f in sorted((d / item).rglob("*")) if f.is_file()}
    fileio.write_text_atomic(d / MANIFEST, json.dumps({"format": "imupose-ckpt-files-v1", "files": files}, indent=1,
                                           sort_keys=True))


def verify_step(d: pathlib.Path) -> str | None:
    """What is wrong with step directory `d` against its manifest, or None when it matches.

    A step without a manifest (saved before manifests existed, or killed between Orbax's commit and the
    manifest) is not checked here; Orbax's own reading errors still apply to it.
    """
    m = d / MANIFEST
    if not m.is_file():
        return None
    try:
        files = limits.loads_json(m.read_text(), str(m))["files"]
        items = [(str(rel), int(info["size"]), str(info["sha256"])) for rel, info in files.items()]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        return f"unreadable {MANIFEST} ({type(e).__name__})"
    for rel, size, digest in items:
        f = d / rel
        if not f.is_file():
            return f"{rel} is missing"
        got = f.stat().st_size
        if got != size:
            return f"{rel} has {got} bytes, expected {size} (truncated or partial)"
        if manifest.sha256(f) != digest:
            return f"{rel} does not match its checksum (altered or corrupt)"
    return None


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0][:200]}" if text else type(e).__name__


def restore_latest(mngr: ocp.CheckpointManager, state_like):
    """(state, meta, step) of the newest readable checkpoint, for resuming a training.

    Damaged steps newer than it (manifest mismatch, or Orbax cannot read them) are renamed to
    `corrupt-<step>[-n]` (kept for inspection, out of Orbax's way: it never saves a step below its latest)
    with a warning naming each and the problem.

    Raises:
      InputError: no step is readable (nothing is renamed then).
    """
    damaged = []
    for s in sorted(mngr.all_steps(), reverse=True):
        problem = verify_step(step_dir(mngr, s))
        if problem is None:
            try:
                state, meta = restore(mngr, s, state_like)
                break
            except Exception as e:  # noqa: BLE001 - any failure means this step is unreadable
                problem = _first_line(e)
        damaged.append((s, problem))
    else:
        detail = "; ".join(f"step {s}: {p}" for s, p in damaged)
        raise InputError(f"{mngr.directory}: no readable checkpoint to resume from ({detail}); move the damaged "
                         f"step directories away or use a new --workdir")
    if damaged:
        # Multi-process (a shared file system): every process finds the same damaged steps, process 0 alone
        # moves them, the others wait for it before reloading.
        notes = []
        for bad, problem in damaged:
            src = step_dir(mngr, bad)
            dest = _move_aside(src) if jax.process_index() == 0 else src.with_name(f"corrupt-{src.name}")
            notes.append(f"step {bad} ({problem}) moved to {dest}")
        parallel.barrier("restore-latest-moved-aside")
        mngr.reload()
        warnings.warn(f"{mngr.directory}: damaged checkpoint(s): {'; '.join(notes)}; resuming from step {s}",
                      stacklevel=2)
    return state, meta, int(s)


def restore(mngr: ocp.CheckpointManager, step: int, state_like):
    """(state, meta) of `step`, restored into the structure of `state_like` (a TrainState)."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state_like)
    out = mngr.restore(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()),
    )
    return out["state"], dict(out["meta"])


# ----------------------------------------------------------------------------- loading trained models


def available_models() -> list[str]:
    """Names of shipped models under imupose/weights/."""
    if not WEIGHTS_DIR.is_dir():
        return []
    return sorted(p.name for p in WEIGHTS_DIR.iterdir() if p.is_dir() and _is_model_dir(p))


def _is_model_dir(p: pathlib.Path) -> bool:
    return (p / "params.npz").is_file() or (p / CKPT_SUBDIR).is_dir() or (p / "config.json").is_file()


def resolve(path_or_name) -> pathlib.Path:
    """A model directory from a path (workdir, its ckpt/ dir, a step dir, shipped dir) or shipped name."""
    p = pathlib.Path(path_or_name)
    if p.exists():
        if not p.is_dir():
            raise InputError(f"{p}: expected a checkpoint directory or a shipped model name, got a file")
        return p
    name = str(path_or_name)
    if "/" not in name and "\\" not in name and (WEIGHTS_DIR / name).is_dir():
        return WEIGHTS_DIR / name
    names = available_models()
    shipped = ", ".join(names) if names else "none shipped yet (train one: imupose train --config tiny)"
    raise InputError(f"{name}: no such checkpoint directory or shipped model; shipped models: {shipped}")


def _read_config(*candidates: pathlib.Path) -> configs.Config:
    for c in candidates:
        if c.is_file():
            data = fileio.read_json(c, "a model config JSON file", expect=dict)
            try:
                return configs.from_dict(data)
            except (KeyError, TypeError, ValueError) as e:
                raise InputError(f"{c}: not a valid imupose config ({e})") from None
    raise InputError(f"{candidates[0].parent}: no config.json (is this an imupose checkpoint directory?)")


def calibration_file(*dirs: pathlib.Path) -> pathlib.Path | None:
    """The first calibration.json among `dirs`, or None."""
    for d in dirs:
        f = d / "calibration.json"
        if f.is_file():
            return f
    return None


def read_calibration(f: pathlib.Path | None) -> dict:
    """The contents of calibration.json `f` ({} when None); `InputError` when unreadable."""
    return {} if f is None else fileio.read_json(f, "a calibration JSON file", expect=dict)


# The sigma scale a calibration.json may hold: outside it every sigma underflows to 0 or overflows to inf (null in
# the outputs) in float32, and no fit on real errors gives such a value.
SIGMA_SCALE_RANGE = (1e-4, 1e4)


def _calibration(*dirs: pathlib.Path) -> dict:
    """{"sigma_scale": s, "joint_angle_std": (15, k) | None, "calibration_file": path | None} from the first
    calibration.json among `dirs`."""
    f = calibration_file(*dirs)
    data = read_calibration(f)
    raw = data.get("sigma_scale", 1.0)
    try:
        scale = float(raw) if not isinstance(raw, (bool, str)) else math.nan
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer too large for a float
        scale = math.nan
    lo, hi = SIGMA_SCALE_RANGE
    if not (lo <= scale <= hi):  # NaN fails too
        shown = repr(raw)
        raise InputError(f"{f}: sigma_scale must be a number from {lo:g} to {hi:g} (a fitted scale is about 0.3 to "
                         f"10), got {shown[:40] + '...' if len(shown) > 40 else shown}")
    std = data.get("joint_angle_std")
    if std is not None:
        try:
            std = np.asarray(std, np.float64)
        except (TypeError, ValueError, OverflowError):
            std = np.full(1, np.nan)
        if std.ndim != 2 or std.shape[0] != 15 or not np.all(np.isfinite(std)) or np.any(std < 0):
            raise InputError(f"{f}: joint_angle_std must be (15, k) finite non-negative radians")
    return {"sigma_scale": scale, "joint_angle_std": std, "joint_scales": _joint_scales(data.get("joint_scales"), f),
            "calibration_file": None if f is None else str(f)}


JOINT_SCALE_RANGE = (1e-2, 1e2)  # per-joint sigma factors (relative to sigma_scale); fitted ones are about 0.5-3


def _joint_scales(raw, f) -> np.ndarray | None:
    """(15,) per-joint sigma factors of calibration.json, or None; `InputError` unless 15 numbers in range."""
    if raw is None:
        return None
    try:
        g = np.asarray(raw, np.float64) if isinstance(raw, list) and not any(isinstance(v, bool) for v in raw) \
            else np.full(1, np.nan)
    except (TypeError, ValueError, OverflowError):
        g = np.full(1, np.nan)
    lo, hi = JOINT_SCALE_RANGE
    if g.shape != (15,) or not np.all((g >= lo) & (g <= hi)):
        raise InputError(f"{f}: joint_scales must be 15 numbers from {lo:g} to {hi:g} (one per predicted joint)")
    return g


def load_weights(path_or_name) -> LoadedModel:
    """Loads a trained model's config and parameters (for fine-tuning, export; inference: `loading.load_model`).

    Args:
      path_or_name: a training workdir (its best checkpoint is loaded), its ckpt/ directory, one step
        directory inside it, a shipped-weights directory (from `export_weights`), or the name of a
        shipped model under imupose/weights/.

    Returns:
      LoadedModel(config, params (float32), meta) with meta["sigma_scale"] from calibration.json (1.0 if
      absent) and meta["calibration_file"] (that file, or None).

    Raises:
      InputError: unknown name (the message lists shipped models), missing config, no readable checkpoint.
    """
    p = resolve(path_or_name)
    if (p / "params.npz").is_file():
        manifest.verify_model_files(p)
        return _checked_values(_load_npz(p))
    if (p / CKPT_SUBDIR).is_dir():
        manifest.verify_model_files(p)
        return _checked_values(_load_orbax(p / CKPT_SUBDIR, root=p))
    if p.name.isdigit() and (p.parent / "config.json").is_file():
        manifest.verify_model_files(p.parent.parent)
        return _checked_values(_load_orbax(p.parent, root=p.parent.parent, step=int(p.name)))
    if (p / "config.json").is_file() and any(c.name.isdigit() for c in p.iterdir()):
        manifest.verify_model_files(p.parent)
        return _checked_values(_load_orbax(p, root=p.parent))
    raise InputError(f"{p}: not an imupose checkpoint (no {CKPT_SUBDIR}/, params.npz or step directories)")


def _checked_values(loaded: LoadedModel) -> LoadedModel:
    """Refuses NaN/inf weights and a sigma scale that would give NaN or negative sigmas (the novelty term:
    `loading.load_model`)."""
    where = loaded.meta.get("path")
    for path, leaf in jax.tree_util.tree_leaves_with_path(loaded.params):
        if not bool(jnp.all(jnp.isfinite(leaf))):
            name = "/".join(str(getattr(k, "key", k)) for k in path)
            raise InputError(f"{where}: the weights hold NaN or inf values ({name}); the model is corrupt")
    s = loaded.meta.get("sigma_scale")
    lo, hi = SIGMA_SCALE_RANGE
    if not (isinstance(s, float) and lo <= s <= hi):
        raise InputError(f"{where}: calibration sigma_scale must be a number from {lo:g} to {hi:g}, got {s}")
    return loaded


def _verify_metrics(d: pathlib.Path) -> None:
    """Every step's metrics (which rank the steps) against its record: an edited one is an `InputError`."""
    for s in (c for c in d.iterdir() if c.name.isdigit() and (c / MANIFEST).is_file()):
        try:
            files = limits.loads_json((s / MANIFEST).read_text(), str(s / MANIFEST))["files"]
            entries = {rel: info for rel, info in files.items() if rel.startswith("metrics/")}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue  # verify_step reports an unreadable record for the step it loads
        for rel, info in entries.items():
            f = s / rel
            if not f.is_file() or f.stat().st_size != info.get("size") or manifest.sha256(f) != info.get("sha256"):
                raise InputError(f"{f}: checkpoint metrics do not match their record in {s / MANIFEST} (edited "
                                 f"or corrupt; they choose the best step); restore the file or move {s} away")


def _abstract_state(cfg: configs.Config):
    return jax.eval_shape(lambda k: state_lib.create_train_state(k, cfg), jax.random.key(0))


def _load_orbax(d: pathlib.Path, *, root: pathlib.Path, step: int | None = None) -> LoadedModel:
    cfg = _read_config(d / "config.json", root / "config.json")
    abstract = _abstract_state(cfg)
    _check_metrics(d, move_aside=False)
    _verify_metrics(d)
    with _quiet_absl(), ocp.CheckpointManager(d.absolute(), options=manager_options(read_only=True)) as mngr:
        steps = sorted(mngr.all_steps(), reverse=True)
        if not steps:
            raise InputError(f"{d}: no complete checkpoint in this directory")
        if step is not None:
            if step not in steps:
                raise InputError(f"{d}: no checkpoint for step {step} (have {sorted(steps)})")
            order = [step]
        else:
            best = mngr.best_step()
            order = ([best] if best is not None else []) + [s for s in steps if s != best]
        errors = []
        for s in order:
            problem = verify_step(d / str(s))
            if problem is not None:
                errors.append(f"step {s}: {problem}")
                continue
            try:
                out = mngr.restore(
                    s,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
                    ),
                )
            except Exception as e:  # noqa: BLE001 - any failure means this step is unreadable
                errors.append(f"step {s}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
                continue
            if errors:
                warnings.warn(
                    f"{d}: checkpoint(s) unreadable ({'; '.join(errors)}); loaded step {s} instead",
                    stacklevel=2,
                )
            meta = dict(out["meta"] or {})
            params = out["state"].params
            break
        else:
            raise InputError(f"{d}: no readable checkpoint ({'; '.join(errors)})")
    info = encoding_info(cfg)
    meta = {
        **info, "step": int(s), "format": "orbax", "path": str(root),
        "epoch": meta.get("epoch"), "best_val_loss": meta.get("best_val_loss"),
        **_calibration(root, d),
    }
    return LoadedModel(cfg, params, meta)


def _load_npz(d: pathlib.Path) -> LoadedModel:
    cfg = _read_config(d / "config.json")
    try:
        flat = npz.load_npz(d / "params.npz")
    except OSError as e:
        raise InputError(f"{d / 'params.npz'}: cannot read the weights ({type(e).__name__}: {e})") from None
    _check_flat_params(flat, d / "params.npz")
    params = _unflatten({k: jnp.asarray(v, jnp.float32) for k, v in flat.items()})
    expected = jax.eval_shape(lambda k: model.init(k, cfg.model, impl=_impl_of(params)), jax.random.key(0))
    got = jax.tree.map(lambda a: a.shape, params)
    if jax.tree.map(lambda a: a.shape, expected) != got:
        raise InputError(f"{d / 'params.npz'}: the weights do not match config.json (partial or corrupt?)")
    meta_file = d / "meta.json"
    extra = fileio.read_json(meta_file, "a model metadata JSON file", expect=dict) if meta_file.is_file() else {}
    meta = {
        **encoding_info(cfg), "step": extra.get("step"), "format": "npz", "path": str(d),
        **_calibration(d),
    }
    return LoadedModel(cfg, params, meta)


def _impl_of(params) -> str:
    return model.detect_impl(params)


def _flatten(tree, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if hasattr(v, "items"):
            out.update(_flatten(v, key + "/"))
        else:
            out[key] = v
    return out


def _check_flat_params(flat: dict, where) -> None:
    """Refuses a params.npz whose members are not real floating-point arrays (complex parts would be dropped,
    strings cannot be weights) or whose names do not form a tree ('X' beside 'X/kernel', empty path parts).

    Raises:
      InputError: naming the file and the member.
    """
    keys = set(flat)
    for k, v in flat.items():
        if np.asarray(v).dtype.kind != "f":
            raise InputError(f"{where}: member {k[:100]!r} has dtype {np.asarray(v).dtype}; the weights must be real "
                             f"floating-point arrays (corrupt or not an imupose params.npz)")
        parts = k.split("/")
        if "" in parts:
            raise InputError(f"{where}: member name {k[:100]!r} has an empty path part (corrupt params.npz)")
        for i in range(1, len(parts)):
            if "/".join(parts[:i]) in keys:
                raise InputError(f"{where}: members {'/'.join(parts[:i])[:100]!r} and {k[:100]!r} are both present "
                                 f"(a weight cannot also be a group of weights: corrupt params.npz)")


def _unflatten(flat: dict) -> dict:
    out: dict = {}
    for key, v in flat.items():
        node = out
        *parents, leaf = key.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return out


def save_joint_angle_std(path_or_name, std) -> pathlib.Path:
    """Stores (15, k) per-joint angle standard deviations (radians, `imupose.data.stats.joint_angle_std` of the
    training bank) in the model directory's calibration.json as "joint_angle_std": the sigma floor `imupose
    predict` gives joints without a sensor. Other keys are kept; the model files record is rewritten."""
    std = np.asarray(std, np.float64)
    if std.ndim != 2 or std.shape[0] != 15 or not np.all(np.isfinite(std)) or np.any(std < 0):
        raise ValueError(f"joint_angle_std must be (15, k) finite non-negative radians, got {std.shape}")
    d = resolve(path_or_name)
    f = d / "calibration.json"
    data = fileio.read_json(f, "a calibration JSON file", expect=dict) if f.is_file() else {}
    data["joint_angle_std"] = std.round(6).tolist()
    keys = sorted(data, key=lambda k: (k != "sigma_scale", k))
    body = ",\n".join(f"  {json.dumps(k)}: {fileio.dumps_json(data[k])}" for k in keys)
    manifest.replace_recorded(d, f, "{\n" + body + "\n}\n")  # a kill leaves the old or the new pair
    return f


def save_sigma_scale(path_or_name, s: float, novelty=None, joint_scales=None) -> pathlib.Path:
    """Stores a fitted sigma scale in the model directory's calibration.json; returns that file.

    `novelty` (an `imupose.inference.novelty.InputNovelty` fitted jointly with `s`; only its `to_dict()` is used)
    and `joint_scales` (15 per-joint factors on top of `s`) are stored with it; without them previously stored
    ones are removed, since they belong to the scale they were fitted with.
    """
    s = float(s)
    if not (SIGMA_SCALE_RANGE[0] <= s <= SIGMA_SCALE_RANGE[1]):
        raise ValueError(f"sigma scale must be a number from {SIGMA_SCALE_RANGE[0]:g} to {SIGMA_SCALE_RANGE[1]:g}, "
                         f"got {s}")
    d = resolve(path_or_name)
    if d.name.isdigit() and (d.parent / "config.json").is_file():  # a step dir: WORKDIR/ckpt/<step>
        d = d.parent
    if d.name == CKPT_SUBDIR and not (d / CKPT_SUBDIR).is_dir() and not (d / "params.npz").is_file():
        d = d.parent  # the workdir, where load_weights looks first
    f = d / "calibration.json"
    data = fileio.read_json(f, "a calibration JSON file", expect=dict) if f.is_file() else {}
    data["sigma_scale"] = s
    data.pop("novelty", None)
    data.pop("joint_scales", None)
    if novelty is not None:
        data["novelty"] = novelty.to_dict()
    if joint_scales is not None:
        data["joint_scales"] = [float(v) for v in _joint_scales(list(map(float, joint_scales)), "joint_scales")]
    # One line per key: the novelty statistics (a D x D matrix) stay on one line instead of D*D.
    keys = sorted(data, key=lambda k: (k != "sigma_scale", k))  # the scale first, for a reader
    body = ",\n".join(f"  {json.dumps(k)}: {fileio.dumps_json(data[k])}" for k in keys)
    root = d.parent if d.name == CKPT_SUBDIR and not (d / "params.npz").is_file() else d
    if (root / manifest.MODEL_MANIFEST).is_file() or (root / "params.npz").is_file() or (root / CKPT_SUBDIR).is_dir():
        manifest.replace_recorded(root, f, "{\n" + body + "\n}\n")  # a kill leaves the old or the new pair
    else:
        fileio.write_text_atomic(f, "{\n" + body + "\n}\n")
    return f


_MODEL_CARD = """# imupose model: {name}

BiRAE (Butt et al., IEEE Access 2021) trained with imupose {version}.

- config: `{name}` (see config.json); inputs `{input_kind}` ({input_dim} per frame), outputs `{output_kind}`
  ({output_dim} per frame) with a per-component sigma
- parameters: {num_params} stored as {dtype} (loaded as float32)
- exported from: `{source}`, step {step}
- sigma scale: {sigma_scale}

Training data, validation results and intended use: TODO(maintainer): fill in before shipping.
"""


def export_weights(workdir, out_dir, dtype: str = "float16") -> pathlib.Path:
    """Writes a small self-contained shipped-weights directory from a trained model.

    Args:
      workdir: anything `load_weights` accepts (its best checkpoint is exported).
      out_dir: directory to write (created; existing files are replaced): params.npz (params cast to
        `dtype`), config.json, meta.json, README.md (model card stub) and calibration.json if calibrated.
      dtype: storage dtype, "float16" (default, half the size) or "float32" (npz cannot hold bfloat16).

    Returns:
      out_dir as a Path.
    """
    if dtype not in ("float16", "float32"):
        raise ValueError(f"export dtype must be float16 or float32, got {dtype!r}")
    loaded = load_weights(workdir)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    flat = {k: np.asarray(v).astype(dtype) for k, v in _flatten(jax.device_get(loaded.params)).items()}
    tmp = out / "params.tmp.npz"
    np.savez_compressed(tmp, **flat)
    tmp.replace(out / "params.npz")
    fileio.write_text_atomic(out / "config.json", configs.to_json(loaded.config))

    meta = {
        "format": SHIPPED_FORMAT, "dtype": dtype, "step": loaded.meta.get("step"),
        "source": str(loaded.meta.get("path")), "num_params": model.num_params(loaded.params),
        "imupose_version": __version__, **encoding_info(loaded.config),
    }
    fileio.write_text_atomic(out / "meta.json", json.dumps(meta, indent=2, sort_keys=True))
    card = _MODEL_CARD.format(
        name=loaded.config.name, version=__version__, dtype=dtype, sigma_scale=loaded.meta["sigma_scale"],
        **{k: meta[k] for k in ("input_kind", "input_dim", "output_kind", "output_dim", "num_params", "source",
                                 "step")},
    )
    if not (out / "README.md").exists():
        (out / "README.md").write_text(card)
    src_cal = pathlib.Path(loaded.meta["path"]) / "calibration.json"
    if src_cal.is_file() and src_cal.resolve() != (out / "calibration.json").resolve():
        shutil.copyfile(src_cal, out / "calibration.json")
    src_clips = pathlib.Path(loaded.meta["path"]) / clip_record.RECORD  # the clips it trained and selected on
    if src_clips.is_file() and src_clips.resolve() != (out / clip_record.RECORD).resolve():
        shutil.copyfile(src_clips, out / clip_record.RECORD)
    manifest.write_model_manifest(out)
    return out
