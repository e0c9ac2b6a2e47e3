"""Serving a model at any input rate: sensors to the model's rate, predictions back to one per input frame."""

from __future__ import annotations

import numpy as np

from imupose.core import limits, shapes
from imupose.geometry import features, rate
from imupose.inference.mc_dropout import Prediction


def model_fps(model) -> float:
    """The frame rate (Hz) a model was trained at: `config.data.fps` of a LoadedModel, (Config, params) pair or
    Config (60 for every checkpoint and shipped model written before rates were recorded: their configs say 60)."""
    cfg = getattr(model, "config", None)
    if cfg is None and isinstance(model, tuple):
        cfg = model[0]
    cfg = cfg if cfg is not None else model
    data = getattr(cfg, "data", None)
    return float(getattr(data, "fps", rate.DEFAULT_MODEL_FPS))


def sensors_to_model_rate(ori, acc, fps: float, to_fps: float):
    """(ori (T', 6, 3, 3), acc (T', 6, 3) or None) at `to_fps` from sensors at `fps`: slerp for the
    orientations, linear for the accelerations; T' = `rate.num_frames_at(T, fps, to_fps)`. Unchanged when the
    rates are equal."""
    if rate.same_rate(fps, to_fps):
        return np.asarray(ori, np.float32), acc
    limits.check_resample(int(np.shape(ori)[0]), fps, to_fps, 6 * 9 * 8, "the recording")
    ori_m = np.asarray(rate.to_rate(np.asarray(ori, np.float32), fps, to_fps), np.float32)
    acc_m = None if acc is None else rate.linear_to_rate(np.asarray(acc, np.float32), fps, to_fps)
    return ori_m, acc_m


def prediction_to_frames(p: Prediction, output_kind: str, from_fps: float, num_frames: int,
                         fps: float) -> Prediction:
    """A one-sequence prediction ((T', O) arrays at `from_fps`, the model's rate) at the input's frames.

    The mean pose is converted to rotations and slerped (then back to `output_kind` targets); the sigmas and
    the input distance are interpolated linearly. The result has exactly `num_frames` frames at `fps`
    (frames after the model's last one hold it). Unchanged when the rates are equal and the lengths match.
    """
    if rate.same_rate(from_fps, fps) and np.shape(p.mean)[0] == num_frames:
        return p
    # framewise: padded to a few lengths, so clips of every length share the compiled conversions
    R = shapes.framewise(features.targets_to_rotations, np.asarray(p.mean, np.float32), output_kind=output_kind)
    mean = shapes.framewise(features.rotations_to_targets, rate.rotations_to_frames(R, from_fps, num_frames, fps),
                            output_kind=output_kind)

    def lin(a):
        return None if a is None else rate.linear_to_frames(np.asarray(a, np.float32), from_fps, num_frames, fps)

    return Prediction(np.asarray(mean, np.float32), lin(p.sigma), lin(p.sigma_epistemic), lin(p.sigma_aleatoric),
                      lin(p.sigma_unscaled), p.sigma_scale, lin(p.input_distance))
