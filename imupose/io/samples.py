"""The real-motion sample shipped in the package (`imupose/samples/`): held-out Bandai ds2 clips on SMPL-24.

`bandai_ds2_test.npz` (made by `experiments/make_samples.py` from the test split of the default
`imupose prepare` bank of Bandai Namco Research Motiondataset-2; CC BY-NC 4.0, see imupose/samples/README.md):
  names (S,) clip names; fps () Hz; lengths (S,) frames per clip;
  quat (N, 24, 4) float16 unit quaternions (w, x, y, z) of the SMPL-24 local rotations, joint 0 global,
  clips one after another; trans (N, 3) float32 root translation in metres (Y up).
"""

from __future__ import annotations

import pathlib

import numpy as np

from imupose.core.errors import InputError
from imupose.geometry import rotations
from imupose.io.motion import Motion

SAMPLES_DIR = pathlib.Path(__file__).resolve().parents[1] / "samples"
BANDAI_SAMPLE = SAMPLES_DIR / "bandai_ds2_test.npz"


def load_sample_motions(path=BANDAI_SAMPLE) -> list[Motion]:
    """The shipped clips as `Motion`s (rotations re-normalised from float16), in file order."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise InputError(f"{p}: the real-motion sample is missing from this installation")
    with np.load(p, allow_pickle=False) as z:
        names, fps, lengths = [str(n) for n in z["names"]], float(z["fps"]), np.asarray(z["lengths"], np.int64)
        quat, trans = np.asarray(z["quat"], np.float32), np.asarray(z["trans"], np.float32)
    rot = np.asarray(rotations.quat_to_matrix(rotations.quat_normalize(quat)), np.float32)
    out, start = [], 0
    for name, n in zip(names, lengths):
        out.append(Motion(rot=rot[start:start + n], fps=fps, name=name, trans=trans[start:start + n]))
        start += int(n)
    return out
