"""imupose: 3D human pose with calibrated uncertainty from six IMUs (BiRAE in JAX/Flax)."""

from imupose.core.version import __version__
