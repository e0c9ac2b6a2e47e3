"""The in-memory sensor recording type, its validation, and the plain CSV/npz layouts.

Every device reader (`io.transpose`, `io.dip`, `io.mvnx`, `io.xsens_mt`) returns a `Recording`;
`imupose.io.formats.read_recording` dispatches on the format name or the file extension.

Plain layouts (for anyone writing their own exporter)
-----------------------------------------------------
Both layouts hold the six sensors in the order of `core.smpl.SENSOR_NAMES`:
left_forearm, right_forearm, left_lower_leg, right_lower_leg, head, pelvis.

npz (`numpy.savez`; read with `allow_pickle=False`, so only plain numeric/string arrays):
  ori          (T, 6, 3, 3) float rotation matrices, or
  quat         (T, 6, 4) float unit quaternions wxyz (scalar first) -- one of the two is required
  acc          (T, 6, 3) optional, m/s^2
  gyro         (T, 6, 3) optional, rad/s, sensor frame
  mag          (T, 6, 3) optional, any unit, sensor frame
  timestamps   (T,) optional, seconds, strictly increasing
  fps          () optional if timestamps are given
  calibrated   () optional bool, default True: `ori` are segment orientations R_world_segment in the SMPL
               frame (Y up, the body faces +Z, left = +X) and `acc` is free acceleration (gravity removed) in
               that frame -- the layout of the TransPose example, ready for the model. False: `ori` are raw
               sensor orientations R_inertial_sensor from each sensor's fusion and need `imupose calibrate`;
               `acc` is then the accelerometer's specific force in sensor axes (gravity included).
  acc_frame    () optional str overriding the acc convention above: "world" | "inertial" | "sensor"
  sensor_names (6,) optional str: must be the six names above (reorder your arrays instead)
  present      (6,) optional bool, default all True: False where there was no sensor (its `ori` rows are a
               stand-in); `imupose predict` then widens the sigma of the joints that sensor drives.
  Any other array is ignored, with a warning naming it.

csv (comma separated, one row per frame, '#' lines are comments):
  # fps=60            optional comment lines `# key=value` with keys fps, calibrated (true/false), acc_frame
  time,left_forearm_qw,left_forearm_qx,left_forearm_qy,left_forearm_qz,left_forearm_ax,...
  A header row names the columns; order does not matter. `time` (seconds) is optional when fps is given.
  Per sensor NAME either NAME_qw NAME_qx NAME_qy NAME_qz (quaternion wxyz) or NAME_r00 ... NAME_r22 (matrix,
  row-major), and optionally NAME_ax/ay/az (acc), NAME_gx/gy/gz (gyro), NAME_mx/my/mz (mag).

Validation (every `Recording` is checked on construction): shapes, NaN/inf, sensor count and names, timestamps;
rotation matrices with an orthonormality error max|R^T R - I| up to `ORTHO_WARN` are accepted, up to `ORTHO_MAX`
re-orthonormalised (SVD) with a warning, beyond that (or with det < 0) rejected with `InputError`; quaternions with
|norm - 1| up to `QUAT_NORM_MAX` are normalised (with a warning past `QUAT_NORM_WARN`), otherwise rejected.
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np

from imupose.core import fileio, limits, npz
from imupose.core.smpl import NUM_SENSORS, SENSOR_NAMES
from imupose.geometry import rotations_np
from imupose.core.errors import InputError

ACC_FRAMES = ("world", "inertial", "sensor")

ORTHO_WARN = 1e-4  # float32 round-off of stored matrices stays well below this
ORTHO_MAX = 5e-2  # ~3 degrees of shear: beyond this the data is not a rotation
VALIDATE_FACTOR = 8  # peak memory of checking a recording's orientations, in multiples of their float32 size
QUAT_NORM_WARN = 1e-3
QUAT_NORM_MAX = 5e-2



@dataclasses.dataclass(frozen=True)
class Recording:
    """Six body-worn IMUs over time, in the order of `SENSOR_NAMES`.

    Attributes:
      ori: (T, 6, 3, 3) float32 rotations. calibrated=True: segment orientations R_world_segment in the SMPL
        frame (model-ready). calibrated=False: raw sensor orientations R_inertial_sensor, each sensor in its own
        fusion frame (apply `calibration.apply` first).
      fps: sample rate (Hz).
      acc: (T, 6, 3) float32 m/s^2 or None, in the frame named by `acc_frame`: "world" = free acceleration
        (gravity removed) in the calibrated SMPL frame; "inertial" = free acceleration in each sensor's inertial
        frame; "sensor" = accelerometer specific force in sensor axes (gravity included, +9.81 up at rest).
      gyro: (T, 6, 3) float32 rad/s in sensor axes, or None.
      mag: (T, 6, 3) float32 (any unit) in sensor axes, or None.
      timestamps: (T,) float64 seconds (strictly increasing), or None (uniform at `fps`).
      calibrated: see `ori`.
      present: (6,) bool; False where the device had no sensor at that position (its `ori` is then a stand-in:
        the pelvis orientation, i.e. a straight neutral limb; never a measurement).
      sensor_names: the six position names (always `SENSOR_NAMES`).
      source_ids: (6,) the device's own label for each position ("" where missing).
      gt: (T, 72) float32 SMPL axis-angle ground truth (DIP-IMU, TotalCapture) or None.
      name: a readable identifier (usually the file name).
      acc_frame: see `acc`.
    """

    ori: np.ndarray
    fps: float
    acc: np.ndarray | None = None
    gyro: np.ndarray | None = None
    mag: np.ndarray | None = None
    timestamps: np.ndarray | None = None
    calibrated: bool = True
    present: np.ndarray | None = None
    sensor_names: tuple[str, ...] = SENSOR_NAMES
    source_ids: tuple[str, ...] = ()
    gt: np.ndarray | None = None
    name: str = ""
    acc_frame: str = "world"

    def __post_init__(self):
        where = self.name or "recording"

        def set_(k, v):  # the dataclass is frozen; validation normalises fields in place
            object.__setattr__(self, k, v)

        ori = np.asarray(self.ori)
        if ori.ndim != 4 or ori.shape[1:] != (NUM_SENSORS, 3, 3):
            raise InputError(f"{where}: orientations must be (T, 6, 3, 3) (six sensors: "
                             f"{', '.join(SENSOR_NAMES)}), got {ori.shape}")
        if ori.shape[0] == 0:
            raise InputError(f"{where}: no frames")
        t = ori.shape[0]
        # before the checks below allocate: validating takes about VALIDATE_FACTOR x the orientations' float32 size
        limits.check_bytes(VALIDATE_FACTOR * 4.0 * ori.size, where, f"checking the orientations of {t} frames")
        _check_finite(ori, where, "orientations")
        set_("ori", validate_rotations(ori, where).astype(np.float32))
        for key in ("acc", "gyro", "mag"):
            v = getattr(self, key)
            if v is None:
                continue
            v = np.asarray(v)
            if v.shape != (t, NUM_SENSORS, 3):
                raise InputError(f"{where}: {key} must be ({t}, 6, 3) to match the orientations, got {v.shape}")
            _check_finite(v, where, key)
            set_(key, v.astype(np.float32))
        try:
            fps = float(self.fps)
        except (TypeError, ValueError):
            raise InputError(f"{where}: frame rate must be a number, got {self.fps!r}") from None
        if not (np.isfinite(fps) and 0 < fps <= 10000):
            raise InputError(f"{where}: frame rate must be in (0, 10000] Hz, got {self.fps!r}")
        set_("fps", fps)
        if self.timestamps is not None:
            ts = np.asarray(self.timestamps, np.float64)
            if ts.shape != (t,):
                raise InputError(f"{where}: timestamps must be ({t},), got {ts.shape}")
            _check_finite(ts, where, "timestamps")
            if t > 1 and not np.all(np.diff(ts) > 0):
                raise InputError(f"{where}: timestamps must be strictly increasing")
            set_("timestamps", ts)
        if tuple(self.sensor_names) != SENSOR_NAMES:
            raise InputError(f"{where}: sensors must be {list(SENSOR_NAMES)} in this order, "
                             f"got {list(self.sensor_names)}")
        set_("sensor_names", SENSOR_NAMES)
        present = np.ones(NUM_SENSORS, bool) if self.present is None else np.asarray(self.present, bool)
        if present.shape != (NUM_SENSORS,):
            raise InputError(f"{where}: present must be (6,), got {present.shape}")
        if not present.any():
            raise InputError(f"{where}: none of the six sensor positions has data")
        set_("present", present)
        ids = tuple(str(s) for s in self.source_ids) or tuple(n if p else "" for n, p in zip(SENSOR_NAMES, present))
        if len(ids) != NUM_SENSORS:
            raise InputError(f"{where}: source_ids must name 6 sensors, got {len(ids)}")
        set_("source_ids", ids)
        if self.gt is not None:
            gt = np.asarray(self.gt)
            if gt.shape != (t, 72):
                raise InputError(f"{where}: ground truth must be ({t}, 72), got {gt.shape}")
            set_("gt", gt.astype(np.float32))
        if self.acc_frame not in ACC_FRAMES:
            raise InputError(f"{where}: acc_frame must be one of {ACC_FRAMES}, got {self.acc_frame!r}")
        set_("calibrated", bool(self.calibrated))

    @property
    def num_frames(self) -> int:
        return int(self.ori.shape[0])

    @property
    def missing(self) -> tuple[str, ...]:
        """Names of the positions without a sensor."""
        return tuple(n for n, p in zip(SENSOR_NAMES, self.present) if not p)

    def times(self) -> np.ndarray:
        """(T,) float64 seconds: the timestamps, or a uniform grid at `fps` starting at 0."""
        if self.timestamps is not None:
            return self.timestamps
        return np.arange(self.num_frames, dtype=np.float64) / self.fps

    def slice(self, start: int, stop: int | None) -> Recording:
        """Frames [start, stop) as a new Recording."""
        sl = slice(start, stop)

        def cut(v):
            return None if v is None else v[sl]

        return dataclasses.replace(self, ori=self.ori[sl], acc=cut(self.acc), gyro=cut(self.gyro),
                                   mag=cut(self.mag), timestamps=cut(self.timestamps), gt=cut(self.gt))


def _check_finite(x: np.ndarray, where: str, what: str) -> None:
    if not np.issubdtype(x.dtype, np.number):
        raise InputError(f"{where}: {what} must be numeric, got dtype {x.dtype}")
    bad = ~np.isfinite(x)
    if bad.any():
        frames = np.unique(np.nonzero(bad)[0])
        raise InputError(f"{where}: {what} contain NaN or inf in {frames.size} frame(s), first at frame "
                         f"{int(frames[0])}")


def validate_rotations(R: np.ndarray, where: str) -> np.ndarray:
    """Checks (..., 3, 3) rotation matrices; re-orthonormalises small errors with a warning.

    Raises:
      InputError: NaN/inf, an orthonormality error above `ORTHO_MAX`, or a reflection (det < 0).
    """
    R = np.asarray(R)
    _check_finite(R, where, "orientations")
    err = rotations_np.max_orthonormality_error(R)
    worst = float(err.max()) if err.size else 0.0
    if worst > ORTHO_MAX:
        idx = np.unravel_index(int(np.argmax(err)), err.shape)
        raise InputError(f"{where}: orientation at index {tuple(int(i) for i in idx)} is not a rotation matrix "
                         f"(max |R^T R - I| = {worst:.3g} > {ORTHO_MAX})")
    det = np.linalg.det(R.astype(np.float64))
    if (det < 0).any():
        raise InputError(f"{where}: {int((det < 0).sum())} orientation matrices are reflections (det < 0)")
    if worst > ORTHO_WARN:
        warnings.warn(f"{where}: {int((err > ORTHO_WARN).sum())} orientation matrices were not orthonormal "
                      f"(max |R^T R - I| = {worst:.2g}); re-orthonormalised", stacklevel=3)
        return rotations_np.project_to_so3(R).astype(R.dtype)
    return R


def quats_to_matrices(q: np.ndarray, where: str) -> np.ndarray:
    """(..., 4) quaternions wxyz -> (..., 3, 3) float64 rotation matrices, after a norm check.

    Quaternions with |norm - 1| <= QUAT_NORM_MAX are normalised (warning past QUAT_NORM_WARN).

    Raises:
      InputError: NaN/inf, wrong last dimension, or a norm further than QUAT_NORM_MAX from 1.
    """
    q = np.asarray(q, np.float64)
    if q.shape[-1:] != (4,):
        raise InputError(f"{where}: quaternions must be (..., 4) wxyz, got {q.shape}")
    _check_finite(q, where, "quaternions")
    n = np.linalg.norm(q, axis=-1)
    dev = np.abs(n - 1.0)
    worst = float(dev.max()) if dev.size else 0.0
    if worst > QUAT_NORM_MAX:
        raise InputError(f"{where}: quaternion norm {float(n.flat[int(np.argmax(dev))]):.4g} is not 1 "
                         f"(tolerance {QUAT_NORM_MAX})")
    if worst > QUAT_NORM_WARN:
        warnings.warn(f"{where}: {int((dev > QUAT_NORM_WARN).sum())} quaternions were not of unit norm "
                      f"(max |norm - 1| = {worst:.2g}); normalised", stacklevel=3)
    return rotations_np.quat_to_matrix(q)


def fill_missing(ori: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Stand-in orientations for absent positions: the pelvis orientation (else identity). (T,6,3,3)."""
    ori = np.array(ori, copy=True)
    pelvis = SENSOR_NAMES.index("pelvis")
    fill = ori[:, pelvis] if present[pelvis] else np.broadcast_to(np.eye(3), ori[:, 0].shape)
    for i in np.nonzero(~np.asarray(present, bool))[0]:
        ori[:, i] = fill
    return ori


def warn_missing(present: np.ndarray, where: str) -> None:
    missing = [n for n, p in zip(SENSOR_NAMES, present) if not p]
    if missing:
        warnings.warn(f"{where}: no sensor for {', '.join(missing)}; these positions are filled with the "
                      f"pelvis orientation (neutral) and marked absent in Recording.present", stacklevel=3)


# ---------------------------------------------------------------------------------------------- plain layouts


def _parse_bool(v, where: str) -> bool:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    s = str(v).strip().lower()
    if s in ("1", "true", "yes", "y", "t"):
        return True
    if s in ("0", "false", "no", "n", "f"):
        return False
    raise InputError(f"{where}: 'calibrated' must be true or false, got {v!r}")


def _fps_from(timestamps, fps, where: str) -> float:
    if fps is not None:
        return fps
    if timestamps is None or len(timestamps) < 2:
        raise InputError(f"{where}: give a frame rate (fps) or at least two timestamps")
    dt = np.diff(np.asarray(timestamps, np.float64))
    if not np.all(np.isfinite(dt)) or not np.all(dt > 0):
        raise InputError(f"{where}: timestamps must be finite and strictly increasing")
    return float(1.0 / np.median(dt))


def _check_rate(timestamps, fps, where: str) -> None:
    """A file that states both a frame rate and timestamps must agree with itself (2% tolerance)."""
    if timestamps is None or fps is None or len(timestamps) < 3:
        return
    dt = np.diff(np.asarray(timestamps, np.float64))
    if not (np.all(np.isfinite(dt)) and np.all(dt > 0)):
        return  # `Recording` reports these
    implied = 1.0 / float(np.median(dt))
    if abs(implied - fps) > 0.02 * fps:
        raise InputError(f"{where}: mismatched frame rates: the timestamps imply {implied:.4g} Hz but the file "
                         f"states fps={fps:g}; fix one of them")


def load_npz_arrays(path) -> dict[str, np.ndarray]:
    """All arrays of an .npz with `allow_pickle=False`; any corruption is an `InputError`."""
    return npz.load_npz(path, str(path))


def read_npz(path, fps: float | None = None) -> Recording:
    """Reads the plain npz layout (see the module docstring); `allow_pickle=False`."""
    where = str(path)
    data = load_npz_arrays(path)
    if "ori" in data:
        ori = np.asarray(data["ori"])
    elif "quat" in data:
        ori = quats_to_matrices(data["quat"], where)
    else:
        raise InputError(f"{where}: npz needs an 'ori' (T,6,3,3) or 'quat' (T,6,4) array; has {sorted(data)}")
    if "sensor_names" in data and tuple(str(s) for s in np.atleast_1d(data["sensor_names"])) != SENSOR_NAMES:
        raise InputError(f"{where}: sensor_names must be {list(SENSOR_NAMES)}, got {list(data['sensor_names'])}")
    ts = data.get("timestamps")
    try:
        if fps is None and "fps" in data:
            fps = float(np.asarray(data["fps"]).reshape(()))
            _check_rate(ts, fps, where)
        calibrated = _parse_bool(data["calibrated"].reshape(()), where) if "calibrated" in data else True
        acc_frame = str(data["acc_frame"].reshape(())) if "acc_frame" in data else (
            "world" if calibrated else "sensor")
    except (TypeError, ValueError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"{where}: 'fps', 'calibrated' and 'acc_frame' must be single values ({e})") from None
    unknown = sorted(set(data) - set(NPZ_KEYS))
    if unknown:
        warnings.warn(f"{where}: ignored array(s) {', '.join(unknown)} (the npz layout reads "
                      f"{', '.join(NPZ_KEYS)})", stacklevel=2)
    present = None
    if "present" in data:
        present = np.asarray(data["present"]).astype(bool).reshape(-1)
        if present.shape != (NUM_SENSORS,):
            raise InputError(f"{where}: 'present' must be (6,) bool, got {np.shape(data['present'])}")
    return Recording(ori=ori, fps=_fps_from(ts, fps, where), acc=data.get("acc"), gyro=data.get("gyro"),
                     mag=data.get("mag"), timestamps=ts, calibrated=calibrated, name=os.path.basename(where),
                     acc_frame=acc_frame, present=present)


NPZ_KEYS = ("ori", "quat", "acc", "gyro", "mag", "timestamps", "fps", "calibrated", "acc_frame", "sensor_names",
            "present")


def write_npz(path, rec: Recording) -> None:
    """Writes `rec` in the plain npz layout."""
    arrays = {"ori": rec.ori, "fps": np.float64(rec.fps), "calibrated": np.bool_(rec.calibrated),
              "acc_frame": np.str_(rec.acc_frame), "sensor_names": np.array(SENSOR_NAMES)}
    for k in ("acc", "gyro", "mag", "timestamps"):
        if getattr(rec, k) is not None:
            arrays[k] = getattr(rec, k)
    if rec.present is not None and not np.all(rec.present):
        arrays["present"] = np.asarray(rec.present, bool)
    np.savez(path, **arrays)


_VEC = {"acc": "a", "gyro": "g", "mag": "m"}


CSV_PARSE_FACTOR = 10  # peak memory of parsing a CSV, in multiples of its size (the text, a str per cell, arrays)


def read_csv(path, fps: float | None = None) -> Recording:
    """Reads the plain CSV layout (see the module docstring)."""
    where = str(path)
    size = fileio.check_regular_file(where).st_size  # a FIFO or /dev/zero is refused, not read without end
    limits.check_bytes(CSV_PARSE_FACTOR * float(size), where, f"parsing a CSV of {size} bytes")
    try:
        text = fileio.read_bytes(where).decode("utf-8-sig")  # a UTF-8 byte order mark is not part of the header
    except UnicodeDecodeError:
        raise InputError(f"{where}: not a UTF-8 text file") from None
    meta, rows = {}, []
    for line in text.splitlines():
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            for part in s[1:].replace(";", ",").split(","):
                if "=" in part:
                    k, v = part.split("=", 1)
                    meta[k.strip().lower()] = v.strip()
            continue
        rows.append([c.strip() for c in s.split(",")])
    if not rows:
        raise InputError(f"{where}: empty CSV (no header row)")
    header, body = rows[0], rows[1:]
    if not body:
        raise InputError(f"{where}: CSV has a header but no data rows")
    col = {h.lower(): i for i, h in enumerate(header)}
    if len(col) != len(header):
        raise InputError(f"{where}: duplicate column names in the header")
    try:
        table = np.array([[float(c) for c in r] for r in body if len(r) == len(header)], np.float64)
    except ValueError as e:
        raise InputError(f"{where}: non-numeric value in the data rows ({e})") from None
    if table.shape[0] != len(body):
        bad = next(i for i, r in enumerate(body) if len(r) != len(header))
        raise InputError(f"{where}: data row {bad + 1} has {len(body[bad])} columns, header has {len(header)}")

    def cols(names):
        if all(n in col for n in names):
            return table[:, [col[n] for n in names]]
        if any(n in col for n in names):
            raise InputError(f"{where}: incomplete columns, need all of {names}")
        return None

    ori, vecs = [], {k: [] for k in _VEC}
    for s in SENSOR_NAMES:
        q = cols([f"{s}_q{c}" for c in "wxyz"])
        m = cols([f"{s}_r{i}{j}" for i in range(3) for j in range(3)])
        if q is not None:
            ori.append(quats_to_matrices(q, f"{where} ({s})"))
        elif m is not None:
            ori.append(m.reshape(-1, 3, 3))
        else:
            raise InputError(f"{where}: no orientation columns for sensor {s!r} (need {s}_qw..{s}_qz or "
                             f"{s}_r00..{s}_r22)")
        for k, c in _VEC.items():
            vecs[k].append(cols([f"{s}_{c}{a}" for a in "xyz"]))
    out = {}
    for k, v in vecs.items():
        if all(x is None for x in v):
            out[k] = None
        elif any(x is None for x in v):
            raise InputError(f"{where}: {k} columns present for some sensors but not all")
        else:
            out[k] = np.stack(v, axis=1)
    ts = table[:, col["time"]] if "time" in col else None
    if fps is None and "fps" in meta:
        try:
            fps = float(meta["fps"])
        except ValueError:
            raise InputError(f"{where}: '# fps=' must be a number, got {meta['fps']!r}") from None
        _check_rate(ts, fps, where)
    calibrated = _parse_bool(meta["calibrated"], where) if "calibrated" in meta else True
    acc_frame = meta.get("acc_frame", "world" if calibrated else "sensor")
    return Recording(ori=np.stack(ori, axis=1), fps=_fps_from(ts, fps, where), timestamps=ts,
                     calibrated=calibrated, name=os.path.basename(where), acc_frame=acc_frame, **out)


def write_csv(path, rec: Recording) -> None:
    """Writes `rec` in the plain CSV layout (matrices as NAME_rIJ columns)."""
    header, blocks = ["time"], [rec.times()[:, None]]
    for i, s in enumerate(SENSOR_NAMES):
        header += [f"{s}_r{a}{b}" for a in range(3) for b in range(3)]
        blocks.append(rec.ori[:, i].reshape(-1, 9))
        for k, c in _VEC.items():
            if getattr(rec, k) is not None:
                header += [f"{s}_{c}{a}" for a in "xyz"]
                blocks.append(getattr(rec, k)[:, i])
    table = np.concatenate(blocks, axis=1)
    with open(path, "w", encoding="utf-8") as f:
        f.write(f"# fps={rec.fps:g}, calibrated={str(rec.calibrated).lower()}, acc_frame={rec.acc_frame}\n")
        f.write(",".join(header) + "\n")
        np.savetxt(f, table, delimiter=",", fmt="%.9g")
