"""TransPose-format recordings: `ori.pt`/`acc.pt` torch zip files or an npz with the same arrays.

Layout (Yi et al. 2021, github.com/Xinyu-Yi/TransPose `data/example`): ori (T, 6, 3, 3) segment orientations and
acc (T, 6, 3) free accelerations (m/s^2, gravity removed), both already calibrated into the SMPL-style global frame
(Y up), sensor order left forearm, right forearm, left lower leg, right lower leg, head, pelvis -- the same as
`skeleton.SENSOR_NAMES`. The files carry no frame rate; TransPose records at 60 Hz, the default here.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np

from imupose.core.errors import InputError
from imupose.io import recording, safe_pickle

DEFAULT_FPS = 60.0


def _load_pt(path) -> np.ndarray:
    obj = safe_pickle.load_torch_zip(path)
    if isinstance(obj, (list, tuple)) and len(obj) == 1:
        obj = obj[0]
    if not isinstance(obj, np.ndarray):
        raise InputError(f"{path}: expected one tensor, found {type(obj).__name__}")
    return obj


def read_transpose(path, fps: float | None = None) -> recording.Recording:
    """Reads a TransPose recording.

    Args:
      path: `ori.pt` (its sibling `acc.pt` is read when present), `acc.pt` (needs the sibling `ori.pt`), the
        folder holding both, or an `.npz` with `ori` (and optionally `acc`, `fps`).
      fps: frame rate; default the npz's `fps` or 60 Hz.

    Returns:
      A calibrated `Recording` (acc_frame "world").

    Raises:
      InputError: missing ori, wrong shapes, unsafe or corrupt files, invalid rotations.
    """
    p = pathlib.Path(path)
    if p.suffix.lower() == ".npz":
        keys = recording.load_npz_arrays(p)
        has_rate = "fps" in keys or "timestamps" in keys
        rec = recording.read_npz(p, fps=fps if fps is not None or has_rate else DEFAULT_FPS)
        if not rec.calibrated:
            raise InputError(f"{p}: TransPose recordings are calibrated; this npz says calibrated=False")
        return rec
    folder = p if p.is_dir() else p.parent
    ori_path = folder / "ori.pt" if p.is_dir() or p.name == "acc.pt" else p
    acc_path = folder / "acc.pt" if (p.is_dir() or p.name in ("ori.pt", "acc.pt")) else None
    if not ori_path.is_file():
        raise InputError(f"{ori_path}: file not found (TransPose recordings need ori.pt)")
    ori = _load_pt(ori_path)
    if ori.ndim == 3 and ori.shape[1:] == (6, 9):
        ori = ori.reshape(-1, 6, 3, 3)
    acc = _load_pt(acc_path) if acc_path is not None and acc_path.is_file() else None
    if acc is not None and acc.shape[:1] != ori.shape[:1]:
        raise InputError(f"{acc_path}: {acc.shape[0]} frames but ori.pt has {ori.shape[0]}")
    return recording.Recording(ori=ori, acc=acc, fps=fps or DEFAULT_FPS, calibrated=True,
                               name=os.path.basename(str(ori_path)), acc_frame="world")
