"""Synthetic motions for the tests."""

import numpy as np

from imupose.geometry import rotations_np
from imupose.io.motion import Motion


def random_motion(T=20, seed=0, fps=30.0, name="synthetic"):
    """A Motion of T frames: random SMPL-24 local rotations (axis-angle ~ N(0, 0.5) rad) and root positions
    (~ N(0, 0.3) m), float32; not a plausible pose, just every joint and axis exercised."""
    rng = np.random.default_rng(seed)
    rot = rotations_np.axis_angle_to_matrix(rng.normal(0.0, 0.5, (T, 24, 3))).astype(np.float32)
    trans = rng.normal(0, 0.3, (T, 3)).astype(np.float32)
    return Motion(rot=rot, fps=fps, name=name, trans=trans, source_fps=fps)
