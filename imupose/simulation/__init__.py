"""Virtual IMUs from motion, procedural motion, sensor-noise augmentation, body and placement perturbation."""
