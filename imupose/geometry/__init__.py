"""Rotations (JAX and NumPy), the SMPL-24 skeleton and forward kinematics, input/output encodings."""
