"""imupose: 3D human pose with calibrated uncertainty from six IMUs (BiRAE in JAX/Flax).

The entry points a notebook needs, re-exported from the layer that defines them (docs/architecture.md):

    import imupose
    motion = imupose.generate_motion(seed=1, kind="walk", seconds=3.0, fps=60.0)
    imu = imupose.synthesize(motion.rot, motion.fps)
    pred = imupose.predict_recording(imupose.load_model("paper6"), imu.ori, motion.fps, mc_samples=4)

The re-exports are lazy (PEP 562 module `__getattr__`): `import imupose` imports no JAX, because the `imupose`
command (imupose/__main__.py) re-executes itself for huge pages before JAX may be imported. The first access to
a name imports its module. Code inside the package never imports from here (a contract in pyproject.toml).
"""

from __future__ import annotations

import importlib

from imupose.core.version import __version__

# public name -> (module, attribute in that module)
_EXPORTS = {
    # models and inference
    "load_model": ("imupose.inference.loading", "load_model"),
    "read_recording": ("imupose.io.formats", "read_recording"),
    "predict_recording": ("imupose.apps.predict", "predict_recording"),
    "predict_offline": ("imupose.inference.mc_dropout", "predict_offline"),
    "predict_online": ("imupose.inference.mc_dropout", "predict_online"),
    "StreamingPredictor": ("imupose.inference.stream", "StreamingPredictor"),
    # data, training, evaluation
    "get_config": ("imupose.core.configs", "get_config"),
    "prepare_bank": ("imupose.data.bank", "prepare"),
    "open_bank": ("imupose.data.pipeline", "open_bank"),
    "run_training": ("imupose.training.train", "run_training"),
    "run_evaluate": ("imupose.evaluation.evaluate", "run_evaluate"),
    "evaluate_model": ("imupose.evaluation.evaluate", "evaluate_model"),
    # geometry and simulated sensors
    "encode": ("imupose.geometry.encodings", "encode"),
    "decode": ("imupose.geometry.encodings", "decode"),
    "forward_kinematics": ("imupose.geometry.skeleton", "forward_kinematics"),
    "model_inputs": ("imupose.geometry.features", "model_inputs"),
    "generate_motion": ("imupose.simulation.synth", "generate"),
    "synthesize": ("imupose.simulation.sensors", "synthesize"),
}
_SUBPACKAGES = ("core", "geometry", "io", "simulation", "data", "network", "training", "inference", "evaluation",
                "apps")

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name in _EXPORTS:
        module, attr = _EXPORTS[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value  # later accesses skip __getattr__
        return value
    if name in _SUBPACKAGES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({n for n in globals() if not n.startswith("_")} | set(__all__) | set(_SUBPACKAGES))
