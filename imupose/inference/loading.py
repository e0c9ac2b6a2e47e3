"""Loading a trained model for inference: its weights (`checkpoint.load_weights`) and stored calibration."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from imupose.core.errors import InputError
from imupose.inference import novelty
from imupose.network import model as model_lib
from imupose.training import checkpoint
from imupose.training.checkpoint import LoadedModel


PRECISIONS = tuple(model_lib.MATMUL_DTYPES)  # the matmul dtypes a model config accepts


def load_model(path_or_name, *, precision: str | None = None) -> LoadedModel:
    """Loads a trained model for inference.

    Args:
      path_or_name: a training workdir (its best checkpoint is loaded), its ckpt/ directory, one step
        directory inside it, a shipped-weights directory (from `checkpoint.export_weights`), or the name of
        a shipped model under imupose/weights/.
      precision: the matmul precision of inference (`model.matmul_dtype`): "float32", or "bfloat16" (bf16
        matmul inputs, float32 accumulation and everything else float32; faster on CPUs with bf16 matrix
        units, e.g. AMX); None = the model's own (its training config's).

    Returns:
      LoadedModel(config, params (float32), meta) with meta["sigma_scale"] from calibration.json (1.0 if
      absent) and meta["novelty"] (a `novelty.InputNovelty`, or None when not calibrated).

    Raises:
      InputError: unknown name (the message lists shipped models), missing config, no readable checkpoint,
        NaN/inf weights, an unreadable or invalid calibration.
    """
    if precision is not None and precision not in PRECISIONS:
        raise InputError(f"--precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    loaded = checkpoint.load_weights(path_or_name)
    if precision is not None:
        cfg = loaded.config
        loaded = loaded._replace(config=dataclasses.replace(
            cfg, model=dataclasses.replace(cfg.model, matmul_dtype=precision)))
    f = loaded.meta["calibration_file"]
    data = checkpoint.read_calibration(None if f is None else pathlib.Path(f))
    try:
        nov = novelty.InputNovelty.from_dict(data["novelty"]) if data.get("novelty") else None
    except (KeyError, TypeError, ValueError, OverflowError) as e:  # OverflowError: an integer too large for a float
        raise InputError(f"{f}: unreadable novelty calibration ({type(e).__name__}: {str(e)[:100]})") from None
    if nov is not None:
        arrays = (nov.mean, nov.precision, nov.median, nov.alpha)
        if not all(np.all(np.isfinite(np.asarray(a, np.float64))) for a in arrays) or not (
                float(nov.median) > 0 and 0 <= float(nov.alpha) <= 10):
            raise InputError(f"{loaded.meta.get('path')}: calibration novelty term is invalid (NaN/inf values, "
                             f"median <= 0 or alpha outside [0, 10])")
    return loaded._replace(meta={**loaded.meta, "novelty": nov})
