"""Data sources: a motion bank (or the procedural generator) -> virtual IMUs -> model batches."""

from __future__ import annotations

import dataclasses
import functools
import pathlib
from typing import Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from imupose.simulation import augment, perturb as body_lib, sensors, synth
from imupose.data import bank as bank_lib
from imupose.data import sharding
from imupose.core import configs, shapes
from imupose.geometry import features, rate, rotations, skeleton
from imupose.data.batch import Batch, RawBatch
from imupose.core.errors import InputError
from imupose.io.motion import Motion

# Size of the procedural training set used when no bank is given (`imupose train` without --data).
SYNTH_SEQUENCES = {"tiny": 24}
SYNTH_DEFAULT_SEQUENCES = 400
SYNTH_SECONDS = 10.0


def sensor_readings(
    key: jax.Array | None,
    rot: jax.Array,
    mask: jax.Array,
    *,
    data_cfg: configs.DataConfig,
    fps: float,
    augment_sensors: bool,
    augment_motion: bool,
    perturb: str = "none",
    body: body_lib.BodyPerturbation | None = None,
):
    """The motion (after motion augmentation) and its virtual sensors (after sensor noise / perturbation).

    Args: as `batch_from_motion`.

    Returns:
      (rot (B, T, 24, 3, 3), mask (B, T), ori (B, T, 6, 3, 3) R_world_segment, acc (B, T, 6, 3) m/s^2).
    """
    aug = data_cfg.augment
    k_mirror, k_heading, k_sensor, k_perturb = (
        jax.random.split(key, 4) if key is not None else (None,) * 4
    )
    if augment_motion and aug.mirror_prob > 0:
        flip = jax.random.bernoulli(k_mirror, aug.mirror_prob, rot.shape[:1])
        rot = jnp.where(flip[:, None, None, None, None], skeleton.mirror_local_rotations(rot), rot)
    if augment_motion and aug.heading:
        rot = jax.vmap(augment.random_heading)(jax.random.split(k_heading, rot.shape[0]), rot)
    if augment_motion and aug.posture_deg > 0:
        k_posture = jax.random.fold_in(key, 6)  # fold_in: the other augmentations' keys stay what they were
        rot = jax.vmap(lambda k, r: augment.posture_offsets(k, r, aug.posture_deg))(
            jax.random.split(k_posture, rot.shape[0]), rot)
    if augment_motion and aug.time_warp > 0:
        # fold_in keeps the other augmentations' keys what they were before warping existed
        rot, warped = augment.time_warp(jax.random.fold_in(key, 5), rot, fps, aug.time_warp, mask)
        mask = warped * mask
    if body is None:
        sd = jax.vmap(lambda r: sensors.synthesize(r, fps))(rot)
    else:
        sd = body_lib.synthesize_bodies(key, rot, fps, body)
    ori, acc = sd.ori, sd.acc
    if augment_sensors:
        ori = jax.vmap(lambda k, o: augment.apply_sensor_noise(k, o, fps, aug))(
            jax.random.split(k_sensor, ori.shape[0]), ori
        )
    if perturb == "noise":
        noisy = dataclasses.replace(aug, noise_deg=2.0, impulse_prob=0.01, impulse_deg=10.0)
        ori = jax.vmap(lambda k, o: augment.apply_sensor_noise(k, o, fps, noisy))(
            jax.random.split(k_perturb, ori.shape[0]), ori
        )
    elif perturb == "magnetic":
        ori = jax.vmap(lambda k, o: augment.magnetic_interference(k, o, fps))(
            jax.random.split(k_perturb, ori.shape[0]), ori
        )
    elif perturb != "none":
        raise ValueError(f"perturb: expected none|noise|magnetic, got {perturb!r}")
    return rot, mask, ori, acc


def batch_from_motion(
    key: jax.Array | None,
    rot: jax.Array,
    mask: jax.Array,
    *,
    data_cfg: configs.DataConfig,
    fps: float,
    augment_sensors: bool,
    augment_motion: bool,
    perturb: str = "none",
    body: body_lib.BodyPerturbation | None = None,
) -> Batch:
    """Turns motion windows into model inputs and targets (pure, jit-able).

    Args:
      key: data key (augmentation); unused when nothing is augmented.
      rot: (B, T, 24, 3, 3) SMPL-24 local rotations.
      mask: (B, T) 1 for real frames.
      data_cfg: encodings and augmentation settings.
      fps: frame rate of `rot` (Hz), for rates, accelerations and drift.
      augment_sensors: apply the sensor noise of `data_cfg.augment`.
      augment_motion: apply mirroring, random heading, posture offsets and time warping of `data_cfg.augment`.
      perturb: "none" | "noise" | "magnetic": test-time sensor perturbations (evaluation studies).
      body: the perturbation hook for other bodies and sensor placements (`perturb.synthesize_bodies`, with
        `key` itself); None = the SMPL neutral body with nominal sensor placements.

    Returns:
      `Batch` with padded frames zeroed in x, y and aux.
    """
    rot, mask, ori, acc = sensor_readings(key, rot, mask, data_cfg=data_cfg, fps=fps, augment_sensors=augment_sensors,
                                          augment_motion=augment_motion, perturb=perturb, body=body)
    x = features.model_inputs(ori, data_cfg, fps, acc=acc if data_cfg.use_acc else None)
    y = features.targets(rot, data_cfg.output_kind)
    if data_cfg.use_rate:
        aux = features.aux_targets(x, data_cfg)
    else:
        aux = jnp.zeros(x.shape[:-1] + (0,), x.dtype)
    m = mask.astype(x.dtype)[..., None]
    return Batch(x=x * m, y=y * m, mask=mask.astype(x.dtype), aux=aux * m)


class DataSource:
    """Training windows and validation sequences of one bank, as the training loop consumes them.

    `train_epoch(epoch, start)` is a pure function of (seed, epoch), so a resumed run that skips
    `start` batches sees exactly the data of an uninterrupted one.
    """

    def __init__(self, cfg: configs.Config, bank):
        self.cfg = cfg
        self.bank = bank
        self.fps = float(bank.fps)
        if abs(self.fps - cfg.data.fps) > 1e-6:  # the config's rate is what the model records as its own
            raise InputError(f"the bank is at {self.fps:g} Hz but the config expects data.fps={cfg.data.fps:g}; "
                             f"pass --set data.fps={self.fps:g} (the model records the rate it is trained at)")
        # Several processes (jax.distributed): each reads and builds only its own rows of every batch, and
        # `make_batch` assembles the global batch from them; the stream is the one-process stream.
        B = cfg.train.batch_size
        self._rows = sharding.process_rows(B) if jax.process_count() > 1 and B % jax.device_count() == 0 else None
        self.sampler = bank_lib.WindowSampler(
            bank, "train", configs.window_frames(cfg.data), B, seed=cfg.train.seed,
            min_length=cfg.data.min_length, rows=self._rows,
        )
        if self.sampler.num_batches() == 0:
            raise InputError(
                f"no training windows: the bank's train split has {len(bank.split('train'))} sequences"
            )
        aug = cfg.data.augment
        self._augment_sensors = any(
            (aug.noise_deg, aug.impulse_prob, aug.drift_deg_per_s, aug.mounting_deg)
        )
        self._augment_motion = bool(aug.mirror_prob or aug.heading or aug.time_warp or aug.posture_deg)
        self._make = batch_fn(cfg.data, self.fps)
        self._val: list[Batch] | None = None

    def num_train_batches(self) -> int:
        return self.sampler.num_batches()

    def train_epoch(self, epoch: int, start: int = 0) -> Iterator[RawBatch]:
        return self.sampler.epoch_batches(epoch, start=start)

    def make_batch(self, key: jax.Array, raw: RawBatch, *, augment: bool) -> Batch:
        """The model batch of `raw` (`train_epoch`'s). Multi-process: `raw` holds this process's rows; the
        batch is built as one global computation on the rows' devices (each process computing its rows) and
        returned as global arrays, equal to the one-process batch (the augmentation's random numbers do not
        depend on the sharding)."""
        if self._rows is not None:
            rows = sharding.rows_sharding()
            rot, mask = sharding.global_rows((raw.rot, raw.mask), self.cfg.train.batch_size, rows)
            key = sharding.global_copy(key, sharding.replicated(rows.mesh))
        else:
            rot, mask = jnp.asarray(raw.rot), jnp.asarray(raw.mask)
        return self._make(
            key, rot, mask,
            augment_sensors=augment and self._augment_sensors,
            augment_motion=augment and self._augment_motion,
        )

    def val_batches(self) -> list[Batch]:
        """Whole validation clips, batched; sensor augmentation (if any) with a fixed key."""
        if self._val is None:
            key = jax.random.fold_in(jax.random.key(self.cfg.train.seed), 1_000_003)
            self._val = []
            for i, ev in enumerate(sequence_batches(self.bank, "val", self.cfg.train.batch_size)):
                self._val.append(
                    self._make(
                        jax.random.fold_in(key, i), jnp.asarray(ev.rot), jnp.asarray(ev.mask),
                        augment_sensors=self._augment_sensors, augment_motion=False,
                    )
                )
        return self._val


class EvalBatch(NamedTuple):
    """Whole sequences for evaluation: padded motion plus which sequences they are."""

    rot: np.ndarray  # (B, T, 24, 3, 3)
    mask: np.ndarray  # (B, T)
    indices: tuple[int, ...]  # bank indices of the rows
    names: tuple[str, ...]


def sequence_batches(
    bank, split: str, batch_size: int, *, fps: float | None = None, max_frames: int = 0,
    pad_multiple: int = 64,
) -> list[EvalBatch]:
    """Whole clips of a split, sorted by length and padded per batch (+ optional resampling).

    Args:
      bank: a `bank.Bank` or `bank.MemoryBank`.
      split: "train" | "val" | "test".
      batch_size: sequences per batch.
      fps: resample each clip to this rate first (slerp), as in the frame-rate study.
      max_frames: 0 = whole clips; otherwise cut clips to at most this many frames.
      pad_multiple: pad each batch's length up to a multiple of this, so that a split compiles the
        model for a handful of shapes instead of one per batch.
    """
    idx = list(bank.split(split))
    motions = []
    for i in idx:
        m = bank.motion(i)
        rot = np.asarray(m.rot, np.float32)
        if fps is not None and abs(fps - m.fps) > 1e-6:
            rot = np.asarray(rotations.resample_rotations(rot, m.fps, fps), np.float32)
        if max_frames:
            rot = rot[:max_frames]
        motions.append((i, m.name, rot))
    motions.sort(key=lambda t: t[2].shape[0])
    out = []
    for s in range(0, len(motions), batch_size):
        chunk = motions[s : s + batch_size]
        t_max = max(r.shape[0] for _, _, r in chunk)
        t_max = -(-t_max // pad_multiple) * pad_multiple
        rot = np.tile(np.eye(3, dtype=np.float32), (len(chunk), t_max, 24, 1, 1))
        mask = np.zeros((len(chunk), t_max), np.float32)
        for j, (_, _, r) in enumerate(chunk):
            rot[j, : r.shape[0]] = r
            mask[j, : r.shape[0]] = 1.0
        out.append(EvalBatch(rot, mask, tuple(c[0] for c in chunk), tuple(c[1] for c in chunk)))
    return out


_STATIC = ("augment_sensors", "augment_motion", "perturb")


@functools.cache
def batch_fn(data_cfg: configs.DataConfig, fps: float):
    """`batch_from_motion` jitted once per (data config, rate), for training, validation and evaluation batches:
    fn(key, rot, mask, *, augment_sensors, augment_motion, perturb="none", body=None) (the flags static)."""
    return jax.jit(functools.partial(batch_from_motion, data_cfg=data_cfg, fps=fps), static_argnames=_STATIC)


@functools.cache
def readings_fn(data_cfg: configs.DataConfig, fps: float):
    """`sensor_readings` jitted once per (data config, rate), for evaluation at another rate than the model's."""
    return jax.jit(functools.partial(sensor_readings, data_cfg=data_cfg, fps=fps), static_argnames=_STATIC)


def _row_inputs(ori, acc, data_cfg: configs.DataConfig, fps: float):
    """(T, D) model inputs of one row's (T, 6, 3, 3) orientations (and (T, 6, 3) accelerations or None)."""
    return features.model_inputs(ori[None], data_cfg, fps, acc=None if acc is None else acc[None])[0]


def converted_batch(data_cfg: configs.DataConfig, readings, fps: float, model_fps: float) -> Batch:
    """A model batch at `model_fps` from sensor readings at `fps` (`sensor_readings`' output).

    Each row's orientations are slerped to the model's rate (accelerations linearly, `geometry.rate`) and its
    inputs computed there; the targets stay at `fps`. So x and mask are (B, T', ...) at the model's rate (T'
    a multiple of 64, rows padded and masked) while y is (B, T, O) at `fps`, masked by the readings' mask.
    """
    rot, mask, ori, acc = (np.asarray(a) for a in readings)
    lengths = mask.sum(axis=1).astype(int)
    n_model = [rate.num_frames_at(int(n), fps, model_fps) if n else 0 for n in lengths]
    T2 = max(-(-max(n_model) // 64) * 64, 64)
    x = np.zeros((rot.shape[0], T2, configs.input_dim(data_cfg)), np.float32)
    m2 = np.zeros((rot.shape[0], T2), np.float32)
    for b, (n, k) in enumerate(zip(lengths, n_model)):
        if not k:
            continue
        o = np.asarray(rate.to_rate(ori[b, :n], fps, model_fps), np.float32)
        a = rate.linear_to_rate(acc[b, :n], fps, model_fps) if data_cfg.use_acc else None
        x[b, :k] = shapes.framewise(_row_inputs, o, a, data_cfg=data_cfg, fps=model_fps)
        m2[b, :k] = 1.0
    y = np.asarray(features.targets(rot, data_cfg.output_kind)) * mask[..., None]
    aux = (np.asarray(features.aux_targets(jnp.asarray(x), data_cfg)) * m2[..., None] if data_cfg.use_rate
           else np.zeros(x.shape[:-1] + (0,), np.float32))
    return Batch(x=x, y=y.astype(np.float32), mask=m2, aux=aux)


def make_eval_batches(
    cfg: configs.Config, bank, split: str = "test", *, fps: float | None = None,
    perturb: str = "none", body: body_lib.BodyPerturbation | None = None, seed: int = 0, batch_size: int = 4,
    model_fps: float | None = None,
) -> Iterator[tuple[Batch, EvalBatch]]:
    """Model-ready whole clips of a split (clean sensors unless `perturb` or `body`), with their motion: the one
    evaluation batch iterator.

    Rows are padded to `batch_size` (copies of the first row; `EvalBatch.names`/`indices` list only
    the real rows) and frames to `core.shapes.bucket_length` sizes, so a split of clips of many lengths
    compiles sensor synthesis and the model for a handful of shapes instead of one per batch
    (on bank-ds2, compiling took ~80% of an evaluation without this). Batch i uses the key
    fold_in(key(seed), i) for the perturbations.

    Args:
      perturb: "none" | "noise" | "magnetic" sensor perturbation (see `batch_from_motion`).
      body: the perturbation hook for other bodies and sensor placements
        (`perturb.BodyPerturbation.of(bone_std, placement)`, one random body per clip), or None; with zero
        strengths the inputs equal the clean ones.

    The sensors are synthesised at `fps` (default the bank's rate). When `model_fps` (the rate the model was
    trained at) differs from it, the model inputs are converted to `model_fps` (`converted_batch`: Batch.x
    and Batch.mask at the model's rate, Batch.y at `fps`); the caller converts the predictions back.

    Yields:
      (Batch, EvalBatch) pairs; the EvalBatch's `rot` and `mask` are the padded ground truth at `fps`.
    """
    rate_in = float(fps or bank.fps)
    convert = model_fps is not None and not rate.same_rate(rate_in, model_fps)
    make = (readings_fn if convert else batch_fn)(cfg.data, rate_in)
    key = jax.random.key(seed)
    for i, ev in enumerate(bucketed_sequence_batches(bank, split, batch_size, fps=fps)):
        out = make(jax.random.fold_in(key, i), ev.rot, ev.mask, augment_sensors=False, augment_motion=False,
                   perturb=perturb, body=body)
        yield (converted_batch(cfg.data, out, rate_in, float(model_fps)) if convert else out), ev


def bucketed_sequence_batches(bank, split: str, batch_size: int, *, fps: float | None = None) -> Iterator[EvalBatch]:
    """`sequence_batches` with every batch padded to `batch_size` rows (copies of the first row) and
    its length to a `core.shapes.bucket_length` size, so that few shapes get compiled."""
    for ev in sequence_batches(bank, split, batch_size, fps=fps, pad_multiple=1):
        B, T = ev.mask.shape
        T2 = shapes.bucket_length(T, 64)
        rot = np.tile(np.eye(3, dtype=np.float32), (batch_size, T2, 24, 1, 1))
        mask = np.zeros((batch_size, T2), np.float32)
        rot[:B, :T], mask[:B, :T] = ev.rot, ev.mask
        rot[B:], mask[B:] = rot[0], mask[0]
        yield ev._replace(rot=rot, mask=mask)


def synthetic_bank(cfg: configs.Config, *, seed: int | None = None, n: int | None = None):
    """The procedural-motion bank used when no --data is given (deterministic per seed)."""
    n = n or SYNTH_SEQUENCES.get(cfg.name, SYNTH_DEFAULT_SEQUENCES)
    seconds = SYNTH_SECONDS if cfg.name != "tiny" else max(2.0, configs.window_frames(cfg.data) / cfg.data.fps)
    motions = synth.generate_set(cfg.train.seed if seed is None else seed, n, seconds, cfg.data.fps)
    return bank_lib.MemoryBank(motions, seed=cfg.train.seed if seed is None else seed)


def open_bank(path: str | pathlib.Path):
    p = pathlib.Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such motion bank (make one with `imupose prepare SRC --out {p}`)")
    return bank_lib.Bank(p)


def make_source(cfg: configs.Config, data: str | None) -> DataSource:
    """The training data source for `imupose train`: a bank directory, or None = procedural motion."""
    bank = synthetic_bank(cfg) if data is None else open_bank(data)
    if abs(float(bank.fps) - cfg.data.fps) > 1e-6:
        raise InputError(
            f"{data}: the bank is at {bank.fps:g} fps but the config expects data.fps={cfg.data.fps:g}; "
            f"re-run `imupose prepare --fps {cfg.data.fps:g}` or pass --set data.fps={bank.fps:g}"
        )
    return DataSource(cfg, bank)


def motion_to_batch(cfg: configs.Config, motion: Motion) -> tuple[Batch, EvalBatch]:
    """One clean sequence as a batch of one (for demos and notebooks)."""
    rot = np.asarray(motion.rot, np.float32)[None]
    mask = np.ones(rot.shape[:2], np.float32)
    ev = EvalBatch(rot, mask, (0,), (motion.name,))
    b = batch_from_motion(None, jnp.asarray(rot), jnp.asarray(mask), data_cfg=cfg.data, fps=motion.fps,
                          augment_sensors=False, augment_motion=False)
    return b, ev
