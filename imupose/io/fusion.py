"""Orientation from raw accelerometer/gyroscope(/magnetometer) samples with VQF (optional `vqf` package).

VQF (Laidig & Seel 2023) is used through its offline variant (`vqf.offlineVQF`, acausal, C++), which estimates
gyroscope bias, detects rest and rejects magnetic disturbances. Output orientations are R_earth_sensor with the
earth frame Z up: 9-axis ("9d", with magnetometer) is ENU (x east, y north, z up); 6-axis ("6d") has an arbitrary
but fixed heading that drifts slowly with gyroscope bias -- use the heading-free `pitchroll3` model then
(`recommended_model`). Every sensor fused in 9-axis mode shares the same earth frame, which is what
`calibration.calibrate` assumes by default.

References:
  D. Laidig and T. Seel, "VQF: Highly Accurate IMU Orientation Estimation with Bias Estimation and Magnetic
  Disturbance Rejection", Information Fusion 91 (2023) 187-204, doi:10.1016/j.inffus.2022.10.014.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from imupose.core.errors import InputError
from imupose.io import recording as _recording

MODES = ("auto", "9d", "6d")


def _vqf():
    try:
        import vqf  # optional dependency, imported on use
    except ImportError:
        raise InputError("sensor fusion from raw acc/gyro/mag needs the 'vqf' package: "
                         "pip install 'imupose[fusion]' (or pip install vqf)") from None
    return vqf


def recommended_model(mode: str) -> str:
    """The shipped model that suits orientations from this fusion mode ('pitchroll3' without magnetometer)."""
    return "pitchroll3" if mode == "6d" else "paper6"


def _check(name: str, x, t: int | None, where: str) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or (t is not None and x.shape[0] != t):
        want = f"({t if t is not None else 'T'}, 3)"
        raise InputError(f"{where}: {name} must be {want}, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise InputError(f"{where}: {name} contains NaN or inf")
    return x


def fuse(acc, gyr, mag=None, *, fps: float, mode: str = "auto", params: dict | None = None,
         where: str = "fusion") -> np.ndarray:
    """Orientation of one IMU from raw samples.

    Args:
      acc: (T, 3) accelerometer, m/s^2 (specific force, +9.81 up at rest), sensor axes.
      gyr: (T, 3) gyroscope, rad/s, sensor axes.
      mag: (T, 3) magnetometer (any unit) or None.
      fps: sample rate (Hz).
      mode: "9d" (needs mag), "6d" (ignores mag), or "auto" (9d when mag is given).
      params: VQF parameters (see VQFParams), e.g. {"tauAcc": 3.0}.

    Returns:
      (T, 3, 3) float64 R_earth_sensor (earth frame Z up; ENU in 9d mode).

    Raises:
      InputError: `vqf` missing, bad shapes, NaN, 9d without mag, bad fps.
    """
    if mode not in MODES:
        raise InputError(f"{where}: fusion mode must be one of {MODES}, got {mode!r}")
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(f"{where}: fps must be positive, got {fps}")
    acc = _check("acc", acc, None, where)
    gyr = _check("gyro", gyr, acc.shape[0], where)
    if mode == "9d" and mag is None:
        raise InputError(f"{where}: 9-axis fusion needs magnetometer data; use mode='6d'")
    use_mag = mag is not None and mode != "6d"
    mag = _check("mag", mag, acc.shape[0], where) if use_mag else None
    vqf = _vqf()
    out = vqf.offlineVQF(gyr, acc, mag, 1.0 / float(fps), params)
    q = out["quat9D"] if use_mag else out["quat6D"]
    return _recording.quats_to_matrices(q, where)


def fuse_recording(rec: _recording.Recording, mode: str = "auto", params: dict | None = None
                   ) -> _recording.Recording:
    """Replaces `rec.ori` by fused orientations R_earth_sensor of the present sensors (calibrated=False).

    Needs rec.acc in sensor axes (acc_frame "sensor") and rec.gyro; rec.mag for 9d.
    """
    where = rec.name or "recording"
    if rec.acc is None or rec.gyro is None:
        raise InputError(f"{where}: sensor fusion needs raw accelerometer and gyroscope data")
    if rec.acc_frame != "sensor":
        raise InputError(f"{where}: sensor fusion needs accelerometer data in sensor axes, got {rec.acc_frame!r}")
    if mode == "auto":
        mode = "9d" if rec.mag is not None else "6d"
    if mode == "6d":
        warnings.warn(f"{where}: 6-axis fusion (no magnetometer): headings drift; use the "
                      f"'{recommended_model('6d')}' model (imupose predict --checkpoint pitchroll3)", stacklevel=2)
    ori = np.array(rec.ori, np.float64)
    for i in np.nonzero(rec.present)[0]:
        ori[:, i] = fuse(rec.acc[:, i], rec.gyro[:, i], None if rec.mag is None else rec.mag[:, i],
                         fps=rec.fps, mode=mode, params=params, where=f"{where} ({rec.sensor_names[i]})")
    ori = _recording.fill_missing(ori, rec.present)
    return dataclasses.replace(rec, ori=ori, calibrated=False)
