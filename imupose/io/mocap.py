"""One mocap file (BVH, ASF/AMC or AMASS npz) -> an SMPL-24 `Motion`: parse, retarget, self-check, resample."""

from __future__ import annotations

import os

import numpy as np

from imupose.core import errors, fileio, limits
from imupose.geometry import rotations_np
from imupose.io import amass, asf_amc, bvh, retarget, retarget_check, skeleton_detect
from imupose.io.motion import Motion


def parse_skeletal(name: str, data: bytes, companion: tuple[str, bytes] | None = None) -> bvh.BVHData:
    """A BVH member, or an AMC member with its ASF (`companion` = (name, bytes); looked up beside the file on disk
    when None), as `BVHData`."""
    if name.lower().endswith(".amc"):
        if companion is None:
            asf = asf_amc.asf_for(name)
            companion = (asf, fileio.read_bytes(asf))
        return asf_amc.parse_asf_amc(companion[1], data, name=name, asf_name=companion[0])
    return bvh.parse_bvh(data, name=name)


def convert_checked(name: str, data: bytes, skeleton, fps: float | None, companion=None):
    """One member -> (quat (T, 24, 4) float64, trans (T, 3), source fps, skeleton name, self-check or None).

    The self-check (`retarget_check.check`, on the source frames) runs for skeletal files; AMASS files have none.
    """
    check = None
    if name.lower().endswith(".npz"):
        m = amass.read_amass(data, name=name)
        rot, trans, src_fps, skel = m.rot, m.trans, m.fps, "amass"
    else:
        d = parse_skeletal(name, data, companion)
        jm = skeleton_detect.resolve(skeleton, d)
        rot, trans = retarget.retarget(d, jm)
        src_fps, skel = d.fps, jm.name
        if np.all(np.isfinite(rot)):
            check = retarget_check.check(d, jm, rot)
    if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(trans))):
        raise errors.InputError(f"{name}: NaN values after retargeting")
    q = rotations_np.matrix_to_quat(rot)
    trans = np.asarray(trans, np.float64)
    if fps is not None and abs(fps - src_fps) > 1e-6 * fps:
        limits.check_resample(q.shape[0], src_fps, fps, q[0].nbytes + 24, name)
        q = rotations_np.resample_quats(q, src_fps, fps)
        trans = rotations_np.resample_linear(trans, src_fps, fps)
    return q, trans, float(src_fps), skel, check


def convert(name: str, data: bytes, skeleton, fps: float | None, companion=None):
    """One member -> (quat (T, 24, 4) float64, trans (T, 3), source fps, skeleton name)."""
    return convert_checked(name, data, skeleton, fps, companion)[:4]


def _named(name: str, e: Exception) -> errors.InputError:
    msg = str(e)
    return errors.InputError(msg if msg.startswith(name) else f"{name}: {msg}")


def load_motion(name: str, data: bytes, skeleton="auto", fps: float | None = None, companion=None) -> Motion:
    """Reads one BVH/AMC/npz file's bytes into a `Motion`, resampled to `fps` when given.

    Raises:
      InputError: any problem with the file (the message starts with `name`).
    """
    try:
        q, trans, src_fps, _ = convert(name, data, skeleton, fps, companion)
    except errors.InputError as e:
        raise _named(name, e) from None
    return Motion(rot=rotations_np.quat_to_matrix(q).astype(np.float32), fps=float(fps or src_fps),
                  name=name, trans=trans.astype(np.float32), source_fps=src_fps)


def read_motion(path, skeleton="auto", fps: float | None = None) -> Motion:
    """Reads a .bvh or .amc (retargeted, see `imupose.io.retarget`; an AMC's ASF is found beside it, see
    `imupose.io.asf_amc`) or AMASS .npz file as an SMPL-24 `Motion`, resampled to `fps` by slerp when given.

    Raises:
      InputError: unreadable/malformed file, unknown skeleton (the message starts with the path).
    """
    path = os.fspath(path)
    return load_motion(path, fileio.read_bytes(path), skeleton, fps)


def check_skeleton(skeleton):
    """`skeleton` validated for `convert` in worker processes: auto/None, a built-in name, a `JointMap` (a
    joint map JSON file is parsed here, once)."""
    if isinstance(skeleton, retarget.JointMap) or skeleton in (None, "auto"):
        return skeleton
    if skeleton in retarget.BUILTIN:
        return skeleton
    if isinstance(skeleton, (str, os.PathLike)) and os.path.isfile(skeleton):
        return retarget.load_joint_map(skeleton)  # validate once, ship the parsed map to workers
    raise errors.InputError(
        f"--skeleton {skeleton!r}: expected auto, {', '.join(retarget.BUILTIN)} or a joint map JSON file"
    )
