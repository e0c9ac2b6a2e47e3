"""Model directories for the tests that need a model but not a trained one."""

import pathlib

import jax
import numpy as np

from imupose.core import configs
from imupose.network import model
from imupose.inference import loading
from imupose.training import checkpoint


def write_untrained_model(out, cfg: configs.Config, seed: int = 0) -> pathlib.Path:
    """Writes a shipped-weights style directory (params.npz + config.json) of cfg's model with freshly
    initialised weights (`model.init(jax.random.key(seed), ...)`), checks that it loads, returns `out`."""
    out = pathlib.Path(out)
    params = model.init(jax.random.key(seed), cfg.model)
    flat = checkpoint._flatten(jax.device_get(params))
    np.savez(out / "params.npz", **{k: np.asarray(v) for k, v in flat.items()})
    (out / "config.json").write_text(configs.to_json(cfg))
    loading.load_model(out)
    return out
