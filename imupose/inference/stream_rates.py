"""Streaming at any sensor rate: frames slerped to the model's rate on the way in, poses back to input frames."""

from __future__ import annotations

import jax
import numpy as np

from imupose.core import limits
from imupose.core.errors import InputError
from imupose.geometry import rate, rotations
from imupose.inference import rates, stream
from imupose.inference.confidence import confidence


def _slerp_frames(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """(..., 3, 3) rotations a -> b at fraction t (float32)."""
    return np.asarray(rotations.slerp_matrix(a, b, np.full(a.shape[:-2], t, np.float32)), np.float32)


class ResampledStream:
    """A `stream.StreamingPredictor` for sensors at `fps` when the model runs at another rate.

    Each pushed frame (at `fps`) is slerped to the model-rate frames that fall between it and the previous one
    (accelerations linearly) and pushed into the inner predictor; its poses (model rate) are slerped back to the
    input frames (sigma linearly), so the caller gets one `stream.StreamResult` per input frame, in order, with
    `frame_index` counting input frames. An input frame is emitted once the model frame after it is available
    (at the end of the stream, `flush` holds the last model pose), so latency grows by at most one model frame.
    `StreamResult.window` is in model-rate frames. Memory stays bounded (two model poses are kept).

    Args:
      model: as for `StreamingPredictor`.
      fps: the sensors' frame rate (Hz).
      past, future, stride, mc_samples, key: as for `StreamingPredictor` (frames at the model's rate).
    """

    def __init__(self, model, *, fps: float, past=None, future=None, stride=None, mc_samples: int = 4,
                 key: jax.Array | None = None):
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        # Each input frame becomes model_fps / fps model frames (each a push, a window every `stride`): bounded
        # like any upsampling (IMUPOSE_MAX_UPSAMPLE), so a tiny rate cannot turn one line into hours of compute.
        ratio, cap = rates.model_fps(model) / float(fps), limits.limit("IMUPOSE_MAX_UPSAMPLE")
        if ratio > cap:
            raise InputError(f"--fps {fps:g}: the model runs at {rates.model_fps(model):g} Hz, so each input line "
                             f"would become {ratio:.3g} model frames, over the limit of {cap:g} (raise it with "
                             f"IMUPOSE_MAX_UPSAMPLE)")
        self.inner = stream.StreamingPredictor(model, past=past, future=future, stride=stride,
                                               mc_samples=mc_samples, key=key)
        self.fps, self.model_fps = float(fps), rates.model_fps(model)
        self.use_acc, self.stride = self.inner.use_acc, self.inner.stride
        self._received = 0  # input frames pushed
        self._model_pushed = 0  # model-rate frames pushed into `inner`
        self._prev = None  # the last input frame (ori, acc)
        self._poses: list[stream.StreamResult] = []  # model poses not yet needed by any input frame, in order
        self._next = 0  # first input frame not yet emitted

    @property
    def frames_received(self) -> int:
        return self._received

    @property
    def windows_run(self) -> int:
        return self.inner.windows_run

    @property
    def compute_s_total(self) -> float:
        return self.inner.compute_s_total

    @property
    def compute_s_max(self) -> float:
        return self.inner.compute_s_max

    def push(self, ori, acc=None) -> list[stream.StreamResult]:
        """Adds one frame at `fps` (as `StreamingPredictor.push`); returns the input frames that became available."""
        ori = np.asarray(ori, np.float32)
        acc = None if acc is None or not self.use_acc else np.asarray(acc, np.float32)
        t_now = self._received / self.fps
        while self._model_pushed / self.model_fps <= t_now + 1e-9:
            tk = self._model_pushed / self.model_fps
            if self._prev is None:
                o, a = ori, acc
            else:
                u = float(np.clip((tk - (self._received - 1) / self.fps) * self.fps, 0.0, 1.0))
                o = _slerp_frames(self._prev[0], ori, u) if ori.shape == (6, 3, 3) else ori
                a = None if acc is None else (1 - u) * self._prev[1] + u * acc
            self._poses += self.inner.push(o, a)  # validates the frame
            self._model_pushed += 1
        self._prev = (ori, acc)
        self._received += 1
        return self._emit(final=False)

    def flush(self) -> list[stream.StreamResult]:
        """Emits every input frame not yet emitted and closes the stream."""
        self._poses += self.inner.flush()
        return self._emit(final=True)

    def _emit(self, final: bool) -> list[stream.StreamResult]:
        out = []
        while self._next < self._received and self._poses:
            s = self._next * self.model_fps / self.fps  # position in model frames
            first = self._poses[0].frame_index
            while len(self._poses) > 1 and self._poses[1].frame_index <= s:
                self._poses.pop(0)
                first = self._poses[0].frame_index
            if len(self._poses) == 1 and s > first + 1e-9 and not final:
                break  # the model pose after this input frame is not there yet
            a = self._poses[0]
            b = self._poses[1] if len(self._poses) > 1 else a
            u = float(np.clip(s - first, 0.0, 1.0)) if b is not a else 0.0
            pose = a.pose if u == 0.0 else np.asarray(rotations.so3_log(_slerp_frames(
                np.asarray(rotations.so3_exp(a.pose)), np.asarray(rotations.so3_exp(b.pose)), u)), np.float32)
            sigma = ((1 - u) * a.sigma + u * b.sigma).astype(np.float32)
            conf = float(confidence(sigma[None])[0])
            out.append(stream.StreamResult(self._next, pose, sigma, conf, self._received - 1 - self._next,
                                           a.window))
            self._next += 1
        return out


def make_stream(model, *, fps: float | None = None, **kwargs):
    """A `StreamingPredictor` when `fps` is None or the model's rate, else a `ResampledStream`."""
    if fps is None or rate.same_rate(fps, rates.model_fps(model)):
        return stream.StreamingPredictor(model, **kwargs)
    return ResampledStream(model, fps=fps, **kwargs)
