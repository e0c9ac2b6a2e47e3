"""Bottom layer: errors, configs and small host-side file helpers. Imports nothing else of imupose."""
