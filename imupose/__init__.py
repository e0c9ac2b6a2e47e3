"""imupose: 3D human pose with calibrated uncertainty from six IMUs (BiRAE in JAX/Flax)."""

__version__ = "0.1.0"
