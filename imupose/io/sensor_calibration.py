"""Sensor-to-segment and inertial-frame calibration from a static pose (paper eq. 2a-d).

Frames (R_a_b maps coordinates in b to a): S_i sensor, B_i its segment, I_i the inertial frame of sensor i's
fusion output R_Ii_Si, G a gravity-aligned global frame (Y up), T the SMPL body frame of the calibration pose
(Y up, the subject faces +Z, left = +X). Eq. 2: R_G_Si = R_G_Ii R_Ii_Si; R_G_Bi = R_G_Si R_Bi_Si^-1;
R_T_Bi = R_T_G R_G_Bi, with R_T_G from the root (pelvis) sensor.

What one static pose can and cannot identify. In the calibration pose every segment orientation R_T_Bi is known
(`reference_pose`). Per sensor that gives 3 equations, R_T_Ii R_Ii_Si(0) R_Bi_Si^-1 = R_ref_i, for 6 unknowns (3 in
R_T_Ii, 3 in R_Bi_Si). Gravity pins the vertical of each inertial frame; what stays unknown is one heading per
sensor, and a heading offset of I_i cannot be told apart from a mounting yaw of S_i on B_i. Both give identical
data in the pose but different segment orientations once the segment moves. So this module assumes one of:

  * "shared" (default): all sensors report in one common inertial frame I (9-axis fusion with a common magnetic
    north, or one system's global frame such as Xsens MVN). R_G_I is the rotation taking I's up axis (estimated
    from the accelerometers, or given) to +Y; it is the same for every sensor.
  * "alignment": per-sensor inertial frames (6-axis fusion, sensors switched on separately). Then the sensors must
    first be held together in one known orientation R_G_box (e.g. stacked in a box, axes aligned; default
    identity) and `alignment=` given those samples: R_G_Ii = R_G_box R_Ii_Si(alignment)^-1 (DIP/TransPose's
    first calibration step).

The heading R_T_G of the subject (the direction they face in G) cannot come from a static pose either: it is taken
from the root sensor, assuming the root sensor's axis `root_forward` (default +z, the sensor mounted with its
z axis pointing forward, tilt free) points forward: R_T_G is the yaw that turns that axis, projected on the
horizontal plane, onto +Z. With `heading="none"`, R_T_G = I (the subject faced G's +Z, e.g. the alignment box's
forward). Then R_T_Ii = R_T_G R_G_Ii and R_Bi_Si = R_ref_i^-1 R_T_Ii mean(R_Ii_Si over the static window).

Residuals: `residual_deg` is each sensor's RMS deviation, in the calibration window, of the calibrated segment
from the reference pose (0 for a truly static pose; large = the subject moved); `gravity_deg` is the angle between
the measured gravity of that sensor (accelerometer, mapped through the calibration) and +Y (large = its inertial
frame is not gravity-aligned like the others', or it was accelerating). Either above its threshold warns.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings

import numpy as np

from imupose.geometry import rotations
from imupose.core import fileio
from imupose.core.smpl import GRAVITY, SENSOR_NAMES
from imupose.core.errors import InputError
from imupose.io import formats
from imupose.io import recording as _recording

ROOT = SENSOR_NAMES.index("pelvis")
POSES = ("ipose", "tpose")
RESIDUAL_WARN_DEG = 3.0
GRAVITY_WARN_DEG = 5.0
FORMAT_VERSION = 1

_AXES = {"x": 0, "y": 1, "z": 2}


def reference_pose(pose: str = "ipose") -> np.ndarray:
    """(6, 3, 3) float64 segment orientations R_T_B of the six sensor segments in a calibration pose.

    tpose: the SMPL rest pose, all identity. ipose: standing, arms hanging at the sides, palms facing the thighs:
    left forearm Rz(-90 deg), right forearm Rz(+90 deg) (the arm swung down about the forward axis), others
    identity -- the same rotation about z that `synth` uses for hanging arms.
    """
    if pose not in POSES:
        raise InputError(f"--pose: must be one of {POSES}, got {pose!r}")
    ref = np.tile(np.eye(3), (6, 1, 1))
    if pose == "ipose":
        ref[SENSOR_NAMES.index("left_forearm")] = np.asarray(rotations.rot_z(np.float32(-math.pi / 2)))
        ref[SENSOR_NAMES.index("right_forearm")] = np.asarray(rotations.rot_z(np.float32(math.pi / 2)))
    return _round_axes(ref)


def _round_axes(R: np.ndarray) -> np.ndarray:
    # rot_z(+-pi/2) in float32 has 1e-8 residues; the reference poses are exact axis permutations.
    return np.round(R.astype(np.float64), 6)


def _axis(spec, where: str) -> np.ndarray:
    """'+z' / '-x' / 'y' or a 3-vector -> unit vector."""
    if isinstance(spec, str):
        s = spec.strip().lower()
        sign = -1.0 if s.startswith("-") else 1.0
        s = s.lstrip("+-")
        if s not in _AXES:
            raise InputError(f"{where}: axis must be one of x, y, z with an optional sign, got {spec!r}")
        v = np.zeros(3)
        v[_AXES[s]] = sign
        return v
    v = np.asarray(spec, np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-6:
        raise InputError(f"{where}: expected a non-zero 3-vector, got {spec!r}")
    return v / np.linalg.norm(v)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation R with R a = b (unit vectors), via so3_exp of the axis-angle."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    c = np.cross(a, b)
    s, cos = np.linalg.norm(c), float(np.dot(a, b))
    if s < 1e-9:
        if cos > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        c, s = perp / np.linalg.norm(perp), 1.0
        return np.asarray(rotations.so3_exp(np.float32(math.pi) * c.astype(np.float32)), np.float64)
    w = (c / s) * math.atan2(s, cos)
    return np.asarray(rotations.so3_exp(w.astype(np.float32)), np.float64)


def _mean_rotation(R: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of (N, ..., 3, 3) rotations over axis 0."""
    return np.asarray(rotations.project_to_so3(np.mean(R, axis=0).astype(np.float32)), np.float64)


def _angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    return np.degrees(np.asarray(rotations.geodesic_angle(R_a.astype(np.float32), R_b.astype(np.float32)),
                                 np.float64))


def _mm(a, b):
    return np.einsum("...ij,...jk->...ik", a, b)


def _mT(a):
    return np.swapaxes(a, -1, -2)


@dataclasses.dataclass(frozen=True)
class SensorCalibration:
    """Per-sensor calibration, applied by `apply`.

    Attributes:
      R_T_I: (6, 3, 3) inertial frame of each sensor -> SMPL body frame of the calibration pose (R_T_G R_G_Ii).
      R_B_S: (6, 3, 3) sensor -> segment (mounting).
      pose: "ipose" | "tpose".
      present: (6,) bool, the positions that were calibrated.
      residual_deg: (6,) RMS deviation from the reference pose in the calibration window (NaN where absent).
      gravity_deg: (6,) tilt of each sensor's measured gravity from +Y after calibration (NaN if unknown).
      frames: "shared" | "alignment" (the inertial-frame assumption, see the module docstring).
      heading: "root" | "none".
      root_forward: the root sensor axis assumed to point forward (heading="root").
      up: the inertial up axis used with frames="shared" (3 floats).
      fps, seconds: of the calibration window; source_ids: device labels.
    """

    R_T_I: np.ndarray
    R_B_S: np.ndarray
    pose: str = "ipose"
    present: np.ndarray = dataclasses.field(default_factory=lambda: np.ones(6, bool))
    residual_deg: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))
    gravity_deg: np.ndarray = dataclasses.field(default_factory=lambda: np.full(6, np.nan))
    frames: str = "shared"
    heading: str = "root"
    root_forward: str = "+z"
    up: tuple = (0.0, 0.0, 1.0)
    fps: float = 0.0
    seconds: float = 0.0
    source_ids: tuple = ()

    def to_dict(self) -> dict:
        def nan_none(v):  # JSON has no NaN
            return [None if not np.isfinite(x) else round(float(x), 4) for x in v]

        return {
            "format": "imupose-calibration", "version": FORMAT_VERSION, "sensor_names": list(SENSOR_NAMES),
            "pose": self.pose, "frames": self.frames, "heading": self.heading, "root_forward": self.root_forward,
            "up": [float(x) for x in self.up], "fps": float(self.fps), "seconds": float(self.seconds),
            "present": [bool(p) for p in self.present], "source_ids": list(self.source_ids),
            "R_T_I": np.round(self.R_T_I, 8).tolist(), "R_B_S": np.round(self.R_B_S, 8).tolist(),
            "residual_deg": nan_none(self.residual_deg), "gravity_deg": nan_none(self.gravity_deg),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "calibration") -> SensorCalibration:
        if not isinstance(d, dict) or d.get("format") != "imupose-calibration":
            raise InputError(f"{where}: not an imupose calibration file")
        if d.get("version") != FORMAT_VERSION:
            raise InputError(f"{where}: calibration format version {d.get('version')!r} is not supported "
                             f"(expected {FORMAT_VERSION})")
        if d.get("sensor_names") != list(SENSOR_NAMES):
            raise InputError(f"{where}: sensor_names must be {list(SENSOR_NAMES)}")
        try:
            mats = {k: np.asarray(d[k], np.float64) for k in ("R_T_I", "R_B_S")}
            nums = {k: np.array([np.nan if x is None else x for x in d[k]], np.float64)
                    for k in ("residual_deg", "gravity_deg")}
            present = np.asarray(d["present"], bool)
            kw = {"pose": str(d["pose"]), "frames": str(d["frames"]), "heading": str(d["heading"]),
                  "root_forward": str(d["root_forward"]), "up": tuple(float(x) for x in d["up"]),
                  "fps": float(d["fps"]), "seconds": float(d["seconds"]),
                  "source_ids": tuple(str(s) for s in d.get("source_ids", ()))}
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{where}: malformed calibration ({type(e).__name__}: {e})") from None
        for k, m in mats.items():
            if m.shape != (6, 3, 3):
                raise InputError(f"{where}: {k} must be 6 rotation matrices, got shape {m.shape}")
            mats[k] = _recording.validate_rotations(m, f"{where} {k}")
        if present.shape != (6,) or any(v.shape != (6,) for v in nums.values()):
            raise InputError(f"{where}: present/residual_deg/gravity_deg must have 6 entries")
        return cls(**mats, present=present, **nums, **kw)

    def save(self, path) -> None:
        """Writes the JSON atomically (a temporary file renamed into place)."""
        fileio.write_text_atomic(path, json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path) -> SensorCalibration:
        where = os.fspath(path)
        return cls.from_dict(fileio.read_json(where, "a calibration JSON file"), where)


def load(path) -> SensorCalibration:
    """Reads a calibration JSON written by `save` / `imupose calibrate`."""
    return SensorCalibration.load(path)


def save(calib: SensorCalibration, path) -> None:
    """Writes `calib` as JSON (atomically)."""
    calib.save(path)


def _window(rec: _recording.Recording, seconds: float, where: str) -> int:
    if not (np.isfinite(seconds) and seconds > 0):
        raise InputError(f"--seconds: must be positive, got {seconds}")
    n = round(seconds * rec.fps)
    if n < 1:
        raise InputError(f"--seconds: {seconds} s is less than one frame at {rec.fps:g} Hz")
    if n > rec.num_frames:
        raise InputError(f"{where}: the calibration window ({seconds} s = {n} frames) is longer than the "
                         f"recording ({rec.num_frames} frames)")
    return n


def _alignment_mean(alignment, present) -> np.ndarray:
    if isinstance(alignment, _recording.Recording):
        if not np.all(alignment.present[present]):
            raise InputError("alignment recording lacks sensors that are being calibrated")
        A = alignment.ori
    else:
        A = np.asarray(alignment, np.float64)
    if A.shape == (6, 3, 3):
        A = A[None]
    if A.ndim != 4 or A.shape[1:] != (6, 3, 3):
        raise InputError(f"alignment: expected (6, 3, 3) or (T, 6, 3, 3) sensor orientations, got {A.shape}")
    A = _recording.validate_rotations(A, "alignment")
    return _mean_rotation(A)


def calibrate(rec: _recording.Recording, pose: str = "ipose", seconds: float = 1.0, *, up=None,
              root_forward="+z", heading: str = "root", alignment=None, alignment_pose=None) -> SensorCalibration:
    """Calibrates from a static pose at the start of `rec` (see the module docstring for the assumptions).

    Args:
      rec: raw recording (ori = R_Ii_Si); its first `seconds` are the static calibration pose.
      pose: "ipose" (default) or "tpose".
      seconds: length of the static window.
      up: the inertial frames' up axis ('z', '-y', or a 3-vector) when frames are shared; default: from the
        accelerometers when rec.acc is in sensor axes, else 'z' (VQF, Xsens MVN and MT all report Z up).
      root_forward: the root sensor axis that points forward (heading="root").
      heading: "root" (R_T_G from the root sensor) or "none" (R_T_G = identity).
      alignment: None (shared inertial frame), or per-sensor orientations R_Ii_Si ((6,3,3), (T,6,3,3) or a
        Recording) recorded while all sensors were held in the common orientation `alignment_pose`.
      alignment_pose: (3, 3) R_G_box of that common orientation; default identity.

    Returns:
      The `SensorCalibration`; warns when a residual is implausible.

    Raises:
      InputError: an already calibrated recording, bad arguments, window longer than the recording, root sensor
        missing with heading="root", root forward axis near vertical.
    """
    where = rec.name or "recording"
    ref = reference_pose(pose)
    if heading not in ("root", "none"):
        raise InputError(f"heading: must be 'root' or 'none', got {heading!r}")
    if rec.calibrated:
        raise InputError(f"{where}: the recording already holds calibrated segment orientations, nothing to "
                         f"calibrate (for raw sensor data in npz/CSV set calibrated=false)")
    n = _window(rec, seconds, where)
    present = rec.present.copy()
    R = rec.ori[:n].astype(np.float64)  # (n, 6, 3, 3) R_Ii_Si
    R_mean = _mean_rotation(R)  # (6, 3, 3)

    acc_mean = None
    if rec.acc is not None and rec.acc_frame == "sensor":
        # median: robust to the odd spike (a bump, a finite-difference edge) in an otherwise static window
        acc_mean = np.median(rec.acc[:n].astype(np.float64), axis=0)  # (6, 3) specific force ~ +g up
        bad = np.linalg.norm(acc_mean, axis=-1) < 1.0
        if np.any(bad & present):
            warnings.warn(f"{where}: accelerometer reads < 1 m/s^2 while static for "
                          f"{[SENSOR_NAMES[i] for i in np.nonzero(bad & present)[0]]}; ignoring it", stacklevel=2)
            acc_mean = None

    if alignment is not None:
        frames = "alignment"
        R_box = np.eye(3) if alignment_pose is None else _recording.validate_rotations(
            np.asarray(alignment_pose, np.float64).reshape(3, 3), "alignment_pose")
        R_G_I = _mm(R_box[None], _mT(_alignment_mean(alignment, present)))  # (6, 3, 3)
        up_vec = np.array([0.0, 1.0, 0.0])
    else:
        frames = "shared"
        if up is not None:
            up_vec = _axis(up, "up")
        elif acc_mean is not None:
            g_I = np.einsum("sij,sj->si", R_mean, acc_mean)[present]
            g_I /= np.linalg.norm(g_I, axis=-1, keepdims=True)
            up_vec = g_I.mean(axis=0)
            up_vec /= np.linalg.norm(up_vec)
        else:
            up_vec = np.array([0.0, 0.0, 1.0])
        R_G_I = np.tile(_rotation_between(up_vec, np.array([0.0, 1.0, 0.0])), (6, 1, 1))

    R_G_S = _mm(R_G_I, R_mean)  # (6, 3, 3) sensor orientations in G at the pose
    if heading == "root":
        if not present[ROOT]:
            raise InputError(f"{where}: no pelvis (root) sensor to take the heading from; map one with "
                             f"--sensor-map or use heading='none'")
        f = R_G_S[ROOT] @ _axis(root_forward, "root_forward")
        f_h = np.array([f[0], 0.0, f[2]])
        if np.linalg.norm(f_h) < 0.3:
            raise InputError(f"{where}: the root sensor's forward axis {root_forward!r} is nearly vertical in "
                             f"the calibration pose; pass the axis that points forward")
        psi = math.atan2(f_h[0], f_h[2])
        R_T_G = np.asarray(rotations.rot_y(np.float32(-psi)), np.float64)
    else:
        R_T_G = np.eye(3)
    R_T_I = _mm(R_T_G[None], R_G_I)
    R_B_S = _mm(_mT(ref), _mm(R_T_I, R_mean))
    eye = np.eye(3)
    R_T_I = np.where(present[:, None, None], R_T_I, eye)
    R_B_S = np.where(present[:, None, None], R_B_S, eye)
    R_B_S = np.asarray(rotations.project_to_so3(R_B_S.astype(np.float32)), np.float64)

    seg = _mm(_mm(R_T_I[None], R), _mT(R_B_S)[None])  # (n, 6, 3, 3) calibrated window
    dev = _angle_deg(seg, np.broadcast_to(ref, seg.shape))
    residual = np.where(present, np.sqrt(np.mean(dev ** 2, axis=0)), np.nan)
    gravity = np.full(6, np.nan)
    if acc_mean is not None:
        g_T = np.einsum("sij,sj->si", _mm(R_T_I, R_mean), acc_mean)
        cos = g_T[:, 1] / np.maximum(np.linalg.norm(g_T, axis=-1), 1e-9)
        gravity = np.where(present, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), np.nan)
    calib = SensorCalibration(R_T_I=R_T_I, R_B_S=R_B_S, pose=pose, present=present, residual_deg=residual,
                        gravity_deg=gravity, frames=frames, heading=heading,
                        root_forward=str(root_forward) if isinstance(root_forward, str) else
                        ",".join(f"{x:g}" for x in _axis(root_forward, "root_forward")),
                        up=tuple(float(x) for x in up_vec), fps=rec.fps, seconds=float(seconds),
                        source_ids=tuple(rec.source_ids))
    _warn_implausible(calib, where)
    return calib


def _warn_implausible(calib: SensorCalibration, where: str) -> None:
    for i, name in enumerate(SENSOR_NAMES):
        if not calib.present[i]:
            continue
        r, g = calib.residual_deg[i], calib.gravity_deg[i]
        if np.isfinite(r) and r > RESIDUAL_WARN_DEG:
            warnings.warn(f"{where}: {name}: moved by {r:.1f} deg RMS during the calibration window (> "
                          f"{RESIDUAL_WARN_DEG} deg); stand still in the {calib.pose} for the first "
                          f"{calib.seconds:g} s", stacklevel=3)
        if np.isfinite(g) and g > GRAVITY_WARN_DEG:
            warnings.warn(f"{where}: {name}: measured gravity is {g:.1f} deg off vertical after calibration (> "
                          f"{GRAVITY_WARN_DEG} deg): its inertial frame is not aligned with the others' or it "
                          f"was accelerating", stacklevel=3)


def apply(calib: SensorCalibration, rec: _recording.Recording) -> _recording.Recording:
    """Calibrated segment orientations R_T_Bi(t) = R_T_Ii R_Ii_Si(t) R_Bi_Si^-1 (eq. 2) in the SMPL frame.

    Accelerations become free accelerations in T (acc_frame "world"): sensor-axis specific force f is mapped
    as R_T_Si f - 9.81 * y; inertial-frame free acceleration a as R_T_Ii a. gyro and mag stay in sensor axes.
    Positions absent from the recording get the calibrated pelvis orientation (present=False).

    Raises:
      InputError: the recording is already calibrated, or has sensors the calibration lacks.
    """
    where = rec.name or "recording"
    if rec.calibrated:
        raise InputError(f"{where}: the recording is already calibrated (segment orientations); do not apply a "
                         f"calibration to it")
    extra = rec.present & ~calib.present
    if extra.any():
        raise InputError(f"{where}: the calibration has no data for {[SENSOR_NAMES[i] for i in np.nonzero(extra)[0]]}")
    R_T_S = _mm(calib.R_T_I[None], rec.ori.astype(np.float64))
    ori = _mm(R_T_S, _mT(calib.R_B_S)[None])
    acc = None
    if rec.acc is not None:
        a = rec.acc.astype(np.float64)
        if rec.acc_frame == "sensor":
            acc = np.einsum("tsij,tsj->tsi", R_T_S, a) - np.array([0.0, GRAVITY, 0.0])
        elif rec.acc_frame == "inertial":
            acc = np.einsum("sij,tsj->tsi", calib.R_T_I, a)
        else:
            acc = a
        acc = np.where(rec.present[None, :, None], acc, 0.0)
    ori = _recording.fill_missing(ori, rec.present)
    return dataclasses.replace(rec, ori=_recording.validate_rotations(ori, where), acc=acc, calibrated=True,
                               acc_frame="world")


def format_report(calib: SensorCalibration) -> str:
    """A small table of residuals, one line per sensor."""
    lines = [f"calibration ({calib.pose}, {calib.seconds:g} s, frames={calib.frames}, heading={calib.heading}):"]
    for i, name in enumerate(SENSOR_NAMES):
        if not calib.present[i]:
            lines.append(f"  {name:16s} absent")
            continue
        g = calib.gravity_deg[i]
        flag = " !" if calib.residual_deg[i] > RESIDUAL_WARN_DEG or (np.isfinite(g) and g > GRAVITY_WARN_DEG) \
            else ""
        gtxt = f"{g:5.2f} deg" if np.isfinite(g) else "   n/a"
        lines.append(f"  {name:16s} residual {calib.residual_deg[i]:5.2f} deg  gravity {gtxt}{flag}")
    return "\n".join(lines)


def run_calibrate(input, format="auto", out=None, pose="ipose", seconds=1.0, sensor_map=None) -> SensorCalibration:
    """CLI back-end of `imupose calibrate`: read, calibrate, print the residuals, write the JSON.

    MVNX files are calibrated from their raw sensor orientations (source="sensors").

    Raises:
      InputError: unreadable input, bad arguments, an output path in a missing folder.
    """
    if out is None:
        raise InputError("--out: required")
    folder = os.path.dirname(os.path.abspath(os.fspath(out)))
    if not os.path.isdir(folder):
        raise InputError(f"--out: folder {folder} does not exist")
    fileio.check_output(out, inputs=(input, sensor_map), what="--out")  # a regular file or new path, not an input
    fmt = (format or "auto").lower()
    if fmt == "auto" and os.path.exists(str(input)):
        fmt = formats.detect_format(input)
    rec = formats.read_recording(input, fmt, sensor_map=sensor_map, source="sensors")
    calib = calibrate(rec, pose=pose, seconds=seconds)
    calib.save(out)
    print(format_report(calib))
    print(f"wrote {out}")
    return calib
