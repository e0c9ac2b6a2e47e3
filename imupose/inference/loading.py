"""Loading a trained model for inference: its weights (`checkpoint.load_weights`) and stored calibration."""

from __future__ import annotations

import pathlib

import numpy as np

from imupose.core.errors import InputError
from imupose.inference import novelty
from imupose.training import checkpoint
from imupose.training.checkpoint import LoadedModel


def load_model(path_or_name) -> LoadedModel:
    """Loads a trained model for inference.

    Args:
      path_or_name: a training workdir (its best checkpoint is loaded), its ckpt/ directory, one step
        directory inside it, a shipped-weights directory (from `checkpoint.export_weights`), or the name of
        a shipped model under imupose/weights/.

    Returns:
      LoadedModel(config, params (float32), meta) with meta["sigma_scale"] from calibration.json (1.0 if
      absent) and meta["novelty"] (a `novelty.InputNovelty`, or None when not calibrated).

    Raises:
      InputError: unknown name (the message lists shipped models), missing config, no readable checkpoint,
        NaN/inf weights, an unreadable or invalid calibration.
    """
    loaded = checkpoint.load_weights(path_or_name)
    f = loaded.meta["calibration_file"]
    data = checkpoint.read_calibration(None if f is None else pathlib.Path(f))
    try:
        nov = novelty.InputNovelty.from_dict(data["novelty"]) if data.get("novelty") else None
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"{f}: unreadable novelty calibration ({type(e).__name__}: {e})") from None
    if nov is not None:
        arrays = (nov.mean, nov.precision, nov.median, nov.alpha)
        if not all(np.all(np.isfinite(np.asarray(a, np.float64))) for a in arrays) or not (
                float(nov.median) > 0 and 0 <= float(nov.alpha) <= 10):
            raise InputError(f"{loaded.meta.get('path')}: calibration novelty term is invalid (NaN/inf values, "
                             f"median <= 0 or alpha outside [0, 10])")
    return loaded._replace(meta={**loaded.meta, "novelty": nov})
