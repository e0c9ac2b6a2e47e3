"""The in-memory motion type every reader returns: SMPL-24 local rotations at a frame rate."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Motion:
    """One motion sequence on the SMPL-24 skeleton (Y up, body facing +Z, left = +X).

    Attributes:
      rot: (T, 24, 3, 3) float32 local joint rotations R_parent_joint; joint 0 (pelvis) is the
        global root orientation R_world_pelvis.
      trans: (T, 3) float32 root translation in metres, or None.
      fps: frame rate of `rot` (Hz).
      name: a readable identifier (file name, archive member).
      source_fps: the frame rate the data was captured at (differs from fps after resampling).
    """

    rot: np.ndarray
    fps: float
    name: str = ""
    trans: np.ndarray | None = None
    source_fps: float | None = None

    def __post_init__(self):
        if self.rot.ndim != 4 or self.rot.shape[1:] != (24, 3, 3):
            raise ValueError(f"Motion {self.name!r}: rot must be (T, 24, 3, 3), got {self.rot.shape}")
        if self.trans is not None and self.trans.shape != (self.rot.shape[0], 3):
            raise ValueError(
                f"Motion {self.name!r}: trans must be ({self.rot.shape[0]}, 3), got {self.trans.shape}"
            )
        if not self.fps > 0:
            raise ValueError(f"Motion {self.name!r}: fps must be positive, got {self.fps}")

    @property
    def num_frames(self) -> int:
        return int(self.rot.shape[0])
