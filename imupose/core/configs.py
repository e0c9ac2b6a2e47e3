"""Named experiment configurations as frozen dataclasses, overridable with `key=value` strings."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import jax

from imupose.core import limits, smpl


def _static_dataclass(cls):
    """Frozen dataclass registered as a pytree whose fields are all static metadata."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=[], meta_fields=names)


@_static_dataclass
class ModelConfig:
    """BiRAE hyperparameters: the only config the model sees.

    The output size follows `DataConfig.output_kind` (45 for exp maps of 15 joints).
    """

    input_dim: int = 30  # 5 sensors x paper6
    output_dim: int = smpl.NUM_PREDICTED * 3  # 45: 15 joints x exp map (radians)
    aux_dim: int = 0  # > 0 adds an auxiliary head (pitchroll3+rate: 15 rate components)
    dense: int = 512
    hidden: int = 512  # LSTM units per direction
    num_layers: int = 2
    dropout: float = 0.2
    sigma_floor: float = 1e-3  # radians; sigma = softplus(raw) + floor keeps the NLL bounded
    matmul_dtype: str = "float32"  # "bfloat16": bf16 matmuls with float32 accumulation


@_static_dataclass
class AugmentConfig:
    """Sensor and motion augmentation (all off = the paper's clean phase). Degrees and seconds."""

    noise_deg: float = 0.0  # Gaussian orientation noise, std per axis
    impulse_prob: float = 0.0  # probability per frame and sensor of an impulse spike
    impulse_deg: float = 0.0  # spike magnitude (std, degrees)
    drift_deg_per_s: float = 0.0  # std of the random gyro bias about the vertical axis
    mounting_deg: float = 0.0  # std of a fixed per-sequence sensor-to-segment misalignment
    mirror_prob: float = 0.0  # left-right mirroring of whole motions
    heading: bool = False  # random whole-body heading
    time_warp: float = 0.0  # max relative speed change, e.g. 0.2 = 0.8x..1.2x
    posture_deg: float = 0.0  # std per axis of a constant random rotation per sequence on every non-root joint


@_static_dataclass
class DataConfig:
    input_kind: str = "paper6"  # paper6 | zhou6 | pitchroll3 | rotmat9
    output_kind: str = "expmap"  # expmap | zhou6 | rotmat9
    use_rate: bool = False  # append root-frame angular rates (pitchroll3+rate)
    use_acc: bool = False  # append root-frame accelerations (dip9acc)
    fps: float = 60.0  # the rate the model is trained at (Hz); inference converts other input rates to it
    window: int = 300  # training subsequence length (frames at `fps`), unless window_s is set
    window_s: float = 0.0  # > 0: the training window in seconds (window_frames converts it at `fps`)
    min_length: int = 0  # drop subsequences shorter than this (paper: 200); 0 = pad and mask
    augment: AugmentConfig = AugmentConfig()


@_static_dataclass
class TrainConfig:
    batch_size: int = 16
    learning_rate: float = 1e-3
    decay_rate: float = 0.9
    decay_steps: int = 5000
    clip_norm: float = 1.0
    max_epochs: int = 2000
    max_steps: int = 0  # 0 = no limit
    max_minutes: float = 0.0  # wall-clock budget, 0 = no limit
    patience: int = 20  # early stopping, in evaluations without improvement
    eval_every: int = 0  # steps between evaluations; 0 = once per epoch
    aux_weight: float = 1.0  # weight of the auxiliary rate-reconstruction loss
    seed: int = 0
    # The best step, kept and exported, and early stopping's measure: "val_mpjae" (mean geodesic joint angle error;
    # sigma is rescaled by the calibration afterwards) or "val_loss" (Gaussian NLL, which rises when sigma shrinks
    # even while the error still falls)
    select_on: str = "val_mpjae"


@_static_dataclass
class Config:
    name: str = "paper6"
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()


ENCODING_DIMS = {"paper6": 6, "zhou6": 6, "pitchroll3": 3, "rotmat9": 9}
OUTPUT_DIMS = {"expmap": 3, "zhou6": 6, "rotmat9": 9}
NUM_INPUT_SENSORS = smpl.NUM_SENSORS - 1  # six sensors, root-relative (eq. 1) leaves five


def window_frames(data: DataConfig) -> int:
    """Training window length in frames: round(window_s * fps) when window_s > 0, else `window`."""
    return max(int(round(data.window_s * data.fps)), 1) if data.window_s > 0 else int(data.window)


def input_dim(data: DataConfig) -> int:
    """Model input size per frame for a data config."""
    d = NUM_INPUT_SENSORS * ENCODING_DIMS[data.input_kind]
    if data.use_rate:
        d += NUM_INPUT_SENSORS * 3
    if data.use_acc:
        d += smpl.NUM_SENSORS * 3  # five root-relative sensor accelerations plus the root's own, as in DIP
    return d


def _with_dims(cfg: Config) -> Config:
    """Fills the model's input/output/aux sizes from the data config."""
    model = dataclasses.replace(
        cfg.model,
        input_dim=input_dim(cfg.data),
        output_dim=smpl.NUM_PREDICTED * OUTPUT_DIMS[cfg.data.output_kind],
        aux_dim=NUM_INPUT_SENSORS * 3 if cfg.data.use_rate else 0,
    )
    return dataclasses.replace(cfg, model=model)


def _paper6() -> Config:
    return Config(name="paper6")


def _zhou6() -> Config:
    return Config(name="zhou6", data=DataConfig(input_kind="zhou6", output_kind="zhou6"))


def _pitchroll3() -> Config:
    return Config(name="pitchroll3", data=DataConfig(input_kind="pitchroll3"))


def _pitchroll3_rate() -> Config:
    return Config(name="pitchroll3_rate", data=DataConfig(input_kind="pitchroll3", use_rate=True))


def _dip9acc() -> Config:
    return Config(
        name="dip9acc", data=DataConfig(input_kind="rotmat9", output_kind="rotmat9", use_acc=True)
    )


def _tiny() -> Config:
    """CI and tests only: a few seconds of training on CPU."""
    return Config(
        name="tiny",
        model=ModelConfig(dense=32, hidden=16),
        data=DataConfig(window=60),
        train=TrainConfig(batch_size=4, max_epochs=2, max_steps=12, eval_every=6, patience=5),
    )


_CONFIGS = {
    "paper6": _paper6,
    "zhou6": _zhou6,
    "pitchroll3": _pitchroll3,
    "pitchroll3_rate": _pitchroll3_rate,
    "dip9acc": _dip9acc,
    "tiny": _tiny,
}

CONFIG_NAMES = tuple(_CONFIGS)


def get_config(name: str, overrides: tuple[str, ...] | list[str] = ()) -> Config:
    """Returns the named config with `section.field=value` overrides applied.

    Model sizes that follow from the data config (input/output/aux dims) are filled in last.

    Raises:
      ValueError: unknown config name, unknown key, or a value of the wrong type.
    """
    if name not in _CONFIGS:
        raise ValueError(f"unknown config {name!r}; choose one of {', '.join(CONFIG_NAMES)}")
    cfg = _CONFIGS[name]()
    cfg = _with_dims(apply_overrides(cfg, overrides))
    check_memory(cfg, "--set" if overrides else f"config {name}")
    return cfg


def _parse_value(text: str, current: Any, key: str):
    if isinstance(current, bool):
        low = text.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"--set {key}: expected a boolean, got {text!r}")
    for typ in (int, float, str):
        if isinstance(current, typ):
            try:
                return typ(text)
            except ValueError:
                raise ValueError(
                    f"--set {key}: expected {typ.__name__}, got {text!r}"
                ) from None
    raise ValueError(f"--set {key}: cannot override a field of type {type(current).__name__}")


# Allowed ranges of config values: (low, high, low inclusive); None = unbounded. Floats must be finite; every int
# is also below INT_MAX (the seed and step counters feed 32-bit JAX integers). docs/errors_and_recovery.md
# lists these; a model's memory is checked separately (`check_memory`).
INT_MAX = 2**31 - 1
_RANGES = {
    "input_dim": (1, 4096, True), "output_dim": (1, 4096, True), "aux_dim": (0, 4096, True),
    "dense": (1, 16384, True), "hidden": (1, 8192, True), "num_layers": (1, 16, True),
    "dropout": (0.0, 0.99, True), "sigma_floor": (0.0, 10.0, False),
    "fps": (1.0, 10000.0, True), "window": (1, 1_000_000, True), "window_s": (0.0, 100_000.0, True), "min_length": (0, 1_000_000, True),
    "batch_size": (1, 65536, True), "learning_rate": (0.0, 100.0, True), "decay_rate": (0.0, None, False),
    "decay_steps": (1, None, True), "clip_norm": (0.0, None, False), "max_epochs": (0, None, True),
    "max_steps": (0, None, True), "max_minutes": (0.0, None, True), "patience": (1, None, True),
    "eval_every": (0, None, True), "aux_weight": (0.0, None, True), "seed": (0, INT_MAX, True),
    "impulse_prob": (0.0, 1.0, True), "mirror_prob": (0.0, 1.0, True), "time_warp": (0.0, 0.9, True),
    "posture_deg": (0.0, 45.0, True), "noise_deg": (0.0, 90.0, True), "impulse_deg": (0.0, 180.0, True),
    "drift_deg_per_s": (0.0, 360.0, True), "mounting_deg": (0.0, 180.0, True),
}
_CHOICES = {"input_kind": ("paper6", "zhou6", "pitchroll3", "rotmat9"),
            "output_kind": ("expmap", "zhou6", "rotmat9"), "matmul_dtype": ("float32", "bfloat16"),
            "select_on": ("val_mpjae", "val_loss")}


def _check_value(obj, name: str, value, key: str) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"--set {key}: must be a finite number, got {value}")
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > INT_MAX:
        raise ValueError(f"--set {key}: must be at most {INT_MAX} in magnitude, got {str(value)[:30]}"
                         f"{'...' if len(str(value)) > 30 else ''}")
    if name in _CHOICES and value not in _CHOICES[name]:
        raise ValueError(f"--set {key}: expected one of {', '.join(_CHOICES[name])}, got {value!r}")
    if isinstance(obj, AugmentConfig) and isinstance(value, (int, float)) and name not in _RANGES:
        lo, hi, incl = 0.0, None, True  # augmentation magnitudes: non-negative
    elif name in _RANGES:
        lo, hi, incl = _RANGES[name]
    else:
        return
    if (lo is not None and (value < lo if incl else value <= lo)) or (hi is not None and value > hi):
        bound = f"{'>=' if incl else '>'} {lo}" + (f" and <= {hi}" if hi is not None else "")
        raise ValueError(f"--set {key}: must be {bound}, got {value}")


def _replace_path(obj, path: list[str], text: str, key: str):
    field_names = {f.name for f in dataclasses.fields(obj)}
    head = path[0]
    if head not in field_names:
        raise ValueError(
            f"--set {key}: unknown key {head!r} in {type(obj).__name__}; "
            f"valid keys: {', '.join(sorted(field_names))}"
        )
    current = getattr(obj, head)
    if len(path) == 1:
        if dataclasses.is_dataclass(current):
            raise ValueError(f"--set {key}: {head!r} is a section; name one of its fields")
        value = _parse_value(text, current, key)
        _check_value(obj, head, value, key)
        return dataclasses.replace(obj, **{head: value})
    if not dataclasses.is_dataclass(current):
        raise ValueError(f"--set {key}: {head!r} is not a section")
    return dataclasses.replace(obj, **{head: _replace_path(current, path[1:], text, key)})


def apply_overrides(cfg: Config, overrides) -> Config:
    """Applies `a.b=value` strings to a config; unknown keys fail."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected key=value, e.g. model.hidden=256")
        key, text = item.split("=", 1)
        cfg = _replace_path(cfg, key.strip().split("."), text, key)
    return cfg


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def _checked(cls, d, where: str):
    """`cls(**d)` with every field of the type and range a `--set` override would need."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} in {cls.__name__}")
    defaults = cls()
    out = {}
    for name, value in d.items():
        current = getattr(defaults, name)
        if dataclasses.is_dataclass(current):
            continue
        key = f"{where}.{name}"
        if isinstance(current, bool):
            ok = isinstance(value, bool)
        elif isinstance(current, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(current, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            value = float(value) if ok else value
        else:
            ok = isinstance(value, str)
        if not ok:
            raise ValueError(f"{key}: expected {type(current).__name__}, got {json.dumps(value)[:40]}")
        _check_value(defaults, name, value, key)
        out[name] = value
    return out


def from_dict(d: dict) -> Config:
    """Inverse of `to_dict` (used to restore the config stored with a checkpoint).

    Raises:
      ValueError: a missing section, an unknown key, or a value of the wrong type or out of range (the same
        ranges as `--set`); the message names the key.
    """
    if not isinstance(d, dict):
        raise ValueError(f"config: expected a JSON object, got {type(d).__name__}")
    try:
        data = _checked(DataConfig, d["data"], "data")
        data["augment"] = AugmentConfig(**_checked(AugmentConfig, d["data"].get("augment", {}), "data.augment"))
        name = d["name"]
        model, train = (_checked(ModelConfig, d["model"], "model"), _checked(TrainConfig, d["train"], "train"))
    except KeyError as e:
        raise ValueError(f"config: missing section {e}") from None
    if not isinstance(name, str):
        raise ValueError(f"name: expected str, got {json.dumps(name)[:40]}")
    cfg = Config(name=name, model=ModelConfig(**model), data=DataConfig(**data), train=TrainConfig(**train))
    check_memory(cfg, "config")
    return cfg


def param_count(m: ModelConfig) -> int:
    """Parameters of a BiRAE of config `m` (dense layer, BiLSTM stack, heads); matches `model.num_params`."""
    n = m.input_dim * m.dense + m.dense
    width = m.dense
    for _ in range(m.num_layers):
        n += 2 * (4 * m.hidden * (width + m.hidden) + 4 * m.hidden)
        width = 2 * m.hidden
    n += 2 * (width * m.output_dim + m.output_dim)
    if m.aux_dim:
        n += width * m.aux_dim + m.aux_dim
    return int(n)


def activation_bytes(m: ModelConfig, frames: float, sequences: float = 1.0, *, training: bool = False) -> float:
    """A rough upper estimate of the float32 activations of `sequences` x `frames` frames through model `m`
    (the dense output, and per layer the gate pre-activations and both directions' outputs; training keeps
    every layer's for the backward pass, and about triples that)."""
    per_layer = 4 * m.hidden * 2 + 2 * m.hidden * 3
    per_frame = m.dense + m.input_dim + 3 * m.output_dim + per_layer * (m.num_layers if training else 2)
    return 4.0 * float(frames) * float(sequences) * per_frame * (3 if training else 1)


def check_memory(cfg: Config, where: str, *, frames: float | None = None, sequences: float | None = None) -> None:
    """Refuses a model whose parameters (x4 with the optimiser state and gradients) or training batch would not
    fit the memory budget (`imupose.core.limits`), before XLA sees it (it aborts natively on huge buffers).

    Args:
      cfg: the config; frames, sequences: the activation shape to check instead of the training batch
        (window x batch_size).

    Raises:
      InputError: naming the estimate, the budget and IMUPOSE_MEMORY_BUDGET.
    """
    m = cfg.model
    limits.check_bytes(4.0 * 4 * param_count(m), where, f"a model of {param_count(m):,} parameters (dense "
                                                        f"{m.dense}, hidden {m.hidden}, {m.num_layers} layers)")
    if frames is None:
        window = window_frames(cfg.data)  # data.window, or data.window_s at data.fps
        limits.check_bytes(activation_bytes(m, window, cfg.train.batch_size, training=True), where,
                           f"a training batch of {cfg.train.batch_size} x {window} frames (data.window_s "
                           f"{cfg.data.window_s:g} s at data.fps {cfg.data.fps:g})" if cfg.data.window_s > 0 else
                           f"a training batch of {cfg.train.batch_size} x {window} frames")
    else:
        limits.check_bytes(activation_bytes(m, frames, sequences or 1), where,
                           f"inference on {sequences or 1:g} x {frames:g} frames")


def to_json(cfg: Config) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)
