"""DIP-IMU and TotalCapture (DIP's pkl layout) recordings, read with the restricted unpickler.

DIP-IMU (Huang et al. 2018), one pkl per take, 60 Hz, calibrated into the SMPL frame:
  imu_ori (T, 17, 3, 3), imu_acc (T, 17, 3), gt (T, 72) SMPL axis-angle. The six sensors used here are indices
  `DIP_SENSORS` = [7, 8, 11, 12, 0, 2] = left forearm, right forearm, left lower leg, right lower leg, head, pelvis.
  Raw DIP-IMU contains NaN where a sensor dropped out; gaps are filled from the nearest valid frame (as TransPose's
  preprocessing does) with a warning.
TotalCapture as distributed by the DIP authors, 60 Hz: {'ori': (N, 6, 3, 3), 'acc': (N, 6, 3), 'gt': (M, 72)}.
  Its sensor order is left lower leg, right lower leg, left forearm, right forearm, head, pelvis
  (`TOTALCAPTURE_ORDER`); `TOTALCAPTURE_TO_OURS` = [2, 3, 0, 1, 4, 5] reorders it to ours. Source: TransPose's
  preprocess.py, process_totalcapture (github.com/Xinyu-Yi/TransPose), which applies exactly this index to
  data['ori'] and data['acc'] to reach its (= our) order. N and M can differ by a few frames: both are trimmed
  to the shorter, with a warning.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from imupose.core.errors import InputError
from imupose.io import recording, safe_pickle

DIP_FPS = 60.0
DIP_SENSORS = (7, 8, 11, 12, 0, 2)
TOTALCAPTURE_ORDER = ("left_lower_leg", "right_lower_leg", "left_forearm", "right_forearm", "head", "pelvis")
TOTALCAPTURE_TO_OURS = (2, 3, 0, 1, 4, 5)


def _load_dict(path) -> dict:
    obj = safe_pickle.load_path(path, encoding="latin1")
    if not isinstance(obj, dict):
        raise InputError(f"{path}: expected a dict of arrays, found {type(obj).__name__}")
    return {k.decode("latin1") if isinstance(k, bytes) else str(k): v for k, v in obj.items()}


def _array(d: dict, key: str, where: str, shape_tail: tuple, ndim: int) -> np.ndarray:
    if key not in d:
        raise InputError(f"{where}: missing key {key!r} (has {sorted(d)})")
    try:
        a = np.asarray(d[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {key!r} is not a numeric array") from None
    if a.ndim != ndim or (shape_tail and a.shape[1:] != shape_tail):
        want = "(T, " + ", ".join(str(s) if s else "?" for s in shape_tail) + ")"
        raise InputError(f"{where}: {key!r} must be {want}, got {a.shape}")
    return a


def _fill_nan_nearest(x: np.ndarray, where: str, what: str) -> np.ndarray:
    """Fills NaN frames per sensor from the nearest valid frame (x: (T, S, ...))."""
    bad = ~np.isfinite(x).reshape(x.shape[0], x.shape[1], -1).all(-1)  # (T, S)
    if not bad.any():
        return x
    x = x.copy()
    t = np.arange(x.shape[0])
    for s in range(x.shape[1]):
        if not bad[:, s].any():
            continue
        good = np.nonzero(~bad[:, s])[0]
        if good.size == 0:
            raise InputError(f"{where}: {what} of sensor {s} has no valid frame (all NaN)")
        nearest = good[np.clip(np.searchsorted(good, t), 0, good.size - 1)]
        prev = good[np.clip(np.searchsorted(good, t) - 1, 0, good.size - 1)]
        nearest = np.where(np.abs(prev - t) <= np.abs(nearest - t), prev, nearest)
        x[bad[:, s], s] = x[nearest[bad[:, s]], s]
    warnings.warn(f"{where}: {int(bad.sum())} sensor-frames of {what} were NaN; filled from the nearest valid "
                  f"frame", stacklevel=3)
    return x


def _trim(where: str, **arrays):
    n = min(a.shape[0] for a in arrays.values())
    if any(a.shape[0] != n for a in arrays.values()):
        sizes = ", ".join(f"{k} {a.shape[0]}" for k, a in arrays.items())
        warnings.warn(f"{where}: frame counts differ ({sizes}); trimmed to the shorter ({n})", stacklevel=3)
    return {k: a[:n] for k, a in arrays.items()}


def read_dip(path, fps: float | None = None) -> recording.Recording:
    """Reads a DIP-IMU take (keys imu_ori, imu_acc, gt) into a calibrated `Recording` with `gt`."""
    where = str(path)
    return _dip_from_dict(_load_dict(path), where, fps)


def _dip_from_dict(d: dict, where: str, fps) -> recording.Recording:
    ori = _array(d, "imu_ori", where, (), 4)
    acc = _array(d, "imu_acc", where, (), 3)
    if ori.shape[1:] not in ((17, 3, 3),) or acc.shape[1:] != (17, 3):
        raise InputError(f"{where}: DIP-IMU needs imu_ori (T, 17, 3, 3) and imu_acc (T, 17, 3), got "
                         f"{ori.shape} and {acc.shape}")
    idx = list(DIP_SENSORS)
    arrays = {"ori": ori[:, idx], "acc": acc[:, idx]}
    if "gt" in d:
        arrays["gt"] = _array(d, "gt", where, (72,), 2)
    arrays = _trim(where, **arrays)
    ori = _fill_nan_nearest(arrays["ori"], where, "imu_ori")
    acc = _fill_nan_nearest(arrays["acc"], where, "imu_acc")
    return recording.Recording(ori=ori, acc=acc, gt=arrays.get("gt"), fps=fps or DIP_FPS, calibrated=True,
                               name=os.path.basename(where), acc_frame="world",
                               source_ids=tuple(f"imu{i}" for i in idx))


def read_totalcapture(path, fps: float | None = None) -> recording.Recording:
    """Reads a TotalCapture take in DIP's layout (keys ori, acc, gt), reordered to `SENSOR_NAMES`."""
    where = str(path)
    return _tc_from_dict(_load_dict(path), where, fps)


def _tc_from_dict(d: dict, where: str, fps) -> recording.Recording:
    ori = _array(d, "ori", where, (6, 3, 3), 4)
    acc = _array(d, "acc", where, (6, 3), 3)
    idx = list(TOTALCAPTURE_TO_OURS)
    arrays = {"ori": ori[:, idx], "acc": acc[:, idx]}
    if "gt" in d:
        arrays["gt"] = _array(d, "gt", where, (72,), 2)
    arrays = _trim(where, **arrays)
    return recording.Recording(ori=arrays["ori"], acc=arrays["acc"], gt=arrays.get("gt"), fps=fps or DIP_FPS,
                               calibrated=True, name=os.path.basename(where), acc_frame="world",
                               source_ids=tuple(TOTALCAPTURE_ORDER[i] for i in idx))


def read_pkl(path, fps: float | None = None) -> recording.Recording:
    """Reads a DIP-IMU or TotalCapture pkl, telling them apart by their keys."""
    where = str(path)
    d = _load_dict(path)
    if "imu_ori" in d:
        return _dip_from_dict(d, where, fps)
    if "ori" in d:
        return _tc_from_dict(d, where, fps)
    raise InputError(f"{where}: neither DIP-IMU (imu_ori, imu_acc) nor TotalCapture (ori, acc) keys; has "
                     f"{sorted(d)}")
