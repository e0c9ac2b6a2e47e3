"""Statistics of a motion bank's joint angles: the spread a model's sigma must reach where it sees nothing.

A joint whose sensors are all missing (see `imupose.geometry.skeleton.observed_joints`) is predicted from the
other sensors and the motion prior alone; its error is then about as large as the joint's own variation over the
training motion, whatever the model's sigma head says. `joint_angle_std` measures that variation so that
`imupose predict` can floor sigma there (stored as "joint_angle_std" in a model's calibration.json).
"""

from __future__ import annotations

import numpy as np

from imupose.geometry import skeleton


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz unit quaternions -> (..., 3) axis-angle (radians, angle in [0, pi])."""
    q = np.asarray(q, np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)  # small angles: 2 v
    return v * scale


def joint_angle_std(bank, split: str = "train", max_frames: int = 2_000_000, seed: int = 0) -> np.ndarray:
    """(15, 3) per-component standard deviation (radians) of the exp-map targets (local axis-angle of
    `skeleton.PREDICTED_JOINTS`) over the frames of `split` of a `imupose.data.bank.Bank`.

    At most `max_frames` frames are used (an evenly spread subset, `seed` unused beyond ties), so memory stays
    bounded on large banks.
    """
    idx = bank.split(split)
    if not len(idx):
        raise ValueError(f"the bank's {split} split is empty")
    chunks = []
    for i in idx:
        a, b = bank.index[i, 0], bank.index[i, 0] + bank.index[i, 1]
        chunks.append(np.asarray(bank.quat[a:b][:, list(skeleton.PREDICTED_JOINTS)], np.float64))
    q = np.concatenate(chunks)
    if q.shape[0] > max_frames:
        q = q[np.linspace(0, q.shape[0] - 1, max_frames).astype(np.int64)]
    return quat_to_axis_angle(q).std(axis=0).astype(np.float64)
