"""AMASS .npz reader: SMPL(-H/-X) axis-angle poses, Z up -> the Y-up SMPL-24 `Motion`."""

from __future__ import annotations

import io
import os

import numpy as np

from imupose.core import errors, npz, smpl
from imupose.geometry import rotations_np
from imupose.io.motion import Motion

# AMASS stores motion in a Z-up world; R_yup_zup maps Z-up coordinates to Y-up ones.
R_YUP_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def read_amass(source, name: str | None = None) -> Motion:
    """Reads an AMASS npz (path or bytes) into a Motion at its own frame rate.

    Keys: `poses` (T, 156 | 72 | 165 ...) axis-angle, first 66 values are the root and 21 body
    joints (SMPL-H / SMPL-X hands are ignored; SMPL's two hand joints are identity unless a 72-wide
    SMPL pose gives them), `trans` (T, 3) metres, `mocap_framerate` or `mocap_frame_rate`;
    `betas` is not used (SMPL-24 offsets are the neutral template). The root orientation and the
    translation are rotated from AMASS's Z-up world into the Y-up world.

    Raises:
      InputError: not an npz, missing/wrong keys or shapes, zero frames, NaN values.
    """
    if name is None:
        name = os.fspath(source) if isinstance(source, (str, os.PathLike)) else "<npz>"
    src = io.BytesIO(source) if isinstance(source, (bytes, bytearray, memoryview)) else source
    try:
        z = npz.load_npz(src, name)
    except errors.InputError as e:
        raise errors.InputError(f"{name}: cannot read npz ({str(e).removeprefix(name + ': ')})") from None
    keys = set(z)
    if "poses" not in keys:
        raise errors.InputError(f"{name}: not an AMASS motion (no 'poses' key; keys: "
                                f"{', '.join(sorted(keys)) or 'none'})")
    try:
        poses = np.asarray(z["poses"], np.float64)
        trans = np.asarray(z["trans"], np.float64) if "trans" in keys else None
        fps = None
        for k in ("mocap_framerate", "mocap_frame_rate"):
            if k in keys:
                fps = float(np.asarray(z[k]).reshape(-1)[0])
    except (ValueError, TypeError, IndexError) as e:
        raise errors.InputError(f"{name}: cannot read npz (bad array: {type(e).__name__}: {e})") from None
    if fps is None:
        raise errors.InputError(f"{name}: no 'mocap_framerate' or 'mocap_frame_rate' key")
    return motion_from_arrays(poses, trans, fps, name)


def motion_from_arrays(poses, trans, fps: float, name: str = "<amass>") -> Motion:
    """AMASS-layout arrays -> a Y-up SMPL-24 `Motion` (the body of `read_amass`).

    Args:
      poses: (T, 72 | 156 | ...) axis-angle radians, root orientation first, in AMASS's Z-up world.
      trans: (T, 3) metres, Z up, or None (an error: AMASS motion has a translation).
      fps: frame rate (Hz).
    """
    poses = np.asarray(poses, np.float64)
    trans = None if trans is None else np.asarray(trans, np.float64)
    if not fps > 0 or not np.isfinite(fps):
        raise errors.InputError(f"{name}: bad frame rate {fps}")
    if poses.ndim != 2 or poses.shape[1] < 66 or poses.shape[1] % 3:
        raise errors.InputError(f"{name}: 'poses' must be (T, 72|156|...) got {poses.shape}")
    T = poses.shape[0]
    if T == 0:
        raise errors.InputError(f"{name}: zero-length motion (0 frames)")
    if trans is None:
        raise errors.InputError(f"{name}: no 'trans' key")
    if trans.shape != (T, 3):
        raise errors.InputError(f"{name}: 'trans' must be ({T}, 3), got {trans.shape}")
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(trans))):
        raise errors.InputError(f"{name}: NaN or infinite values in poses/trans")
    aa = np.zeros((T, 24, 3))
    aa[:, :22] = poses[:, :66].reshape(T, 22, 3)
    if poses.shape[1] == 72:
        aa[:, 22:] = poses[:, 66:72].reshape(T, 2, 3)
    R = rotations_np.axis_angle_to_matrix(aa)
    R[:, 0] = R_YUP_ZUP @ R[:, 0]
    # SMPL puts the pelvis at J0 + trans (J0: rest pelvis position). Rotating the whole Z-up
    # world gives pelvis_yup = C (J0 + trans), so trans_yup = C (J0 + trans) - J0 (neutral J0).
    j0 = np.asarray(smpl.OFFSETS[0], np.float64)
    tr = (j0 + trans) @ R_YUP_ZUP.T - j0
    return Motion(rot=R.astype(np.float32), fps=fps, name=name, trans=tr.astype(np.float32),
                  source_fps=fps)


def arrays_from_motion(rot, trans, fps: float) -> dict:
    """The AMASS/SMPL layout of Y-up SMPL-24 motion (the inverse of `motion_from_arrays`).

    Args:
      rot: (T, 24, 3, 3) local rotations, joint 0 the global root orientation (Y-up world).
      trans: (T, 3) SMPL translation in metres (Y up; pelvis at J0 + trans).
      fps: frame rate (Hz).

    Returns:
      {"poses": (T, 72) float32 axis-angle radians, root first, Z-up world; "trans": (T, 3) float32 metres,
      Z up; "betas": (10,) zeros; "gender": "neutral"; "mocap_framerate": fps}.
    """
    from imupose.geometry import rotations, skeleton

    rot = np.array(rot, np.float64)
    T = rot.shape[0]
    rot[:, 0] = R_YUP_ZUP.T @ rot[:, 0]
    poses = np.asarray(rotations.so3_log(rot.astype(np.float32)), np.float32).reshape(T, 72)
    j0 = np.asarray(skeleton.OFFSETS[0], np.float64)
    tr = (j0 + np.asarray(trans, np.float64)) @ R_YUP_ZUP - j0  # inverse of motion_from_arrays' mapping
    return {"poses": poses, "trans": tr.astype(np.float32), "betas": np.zeros(10, np.float32),
            "gender": np.array("neutral"), "mocap_framerate": np.float64(fps)}
