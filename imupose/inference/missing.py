"""Missing sensors: the sigma floor of the joints no present sensor constrains, for files and streams alike."""

from __future__ import annotations

import numpy as np

from imupose.geometry import skeleton

# Sigma floor (radians, per exp-map component) of joints without a sensor when the model stores no
# "joint_angle_std" in its calibration.json: about the largest per-component angle std of any joint over the
# Bandai ds2 training split (39 deg, the shoulders), so a missing sensor never looks confident.
MISSING_SENSOR_SIGMA = float(np.radians(40.0))


def missing_sensor_floor(loaded) -> np.ndarray:
    """(15, d) sigma floor (radians) for unobserved joints: the model's stored joint-angle std (d = 3), else
    `MISSING_SENSOR_SIGMA` everywhere."""
    std = (getattr(loaded, "meta", None) or {}).get("joint_angle_std")
    if std is None:
        return np.full((skeleton.NUM_PREDICTED, 3), MISSING_SENSOR_SIGMA, np.float32)
    return np.asarray(std, np.float32).reshape(skeleton.NUM_PREDICTED, -1)


def floor_unobserved(sigma: np.ndarray, present, floor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Raises the sigma of joints no present sensor constrains to at least `floor`.

    Args:
      sigma: (..., 15, d) calibrated sigma (radians) of the predicted joints.
      present: (6,) bool in `skeleton.SENSOR_NAMES` order.
      floor: (15, 3) from `missing_sensor_floor`; for other output encodings (d != 3) its largest component
        per joint is used for every component.

    Returns:
      (sigma with the floor applied (a copy when anything changed), observed (15,) bool from
      `skeleton.observed_joints`).
    """
    observed = skeleton.observed_joints(present)
    if observed.all():
        return sigma, observed
    floor = np.asarray(floor, np.float32)
    if floor.shape[-1] != sigma.shape[-1]:
        floor = np.broadcast_to(floor.max(axis=-1, keepdims=True), sigma.shape[-2:])
    sigma = np.array(sigma, copy=True)
    sigma[..., ~observed, :] = np.maximum(sigma[..., ~observed, :], floor[~observed])
    return sigma, observed
