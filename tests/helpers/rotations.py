"""Independent rotation references and checks for the tests (SciPy and NumPy, never imupose's own code)."""

import jax
import numpy as np


def rand_rot(shape, seed=0):
    """Uniform random rotations (*shape, 3, 3) float64 from SciPy, the independent reference."""
    from scipy.spatial.transform import Rotation

    n = int(np.prod(shape)) if shape else 1
    return Rotation.random(n, random_state=seed).as_matrix().reshape(tuple(shape) + (3, 3))


def assert_rotation(R, atol=1e-12):
    """Asserts that R (..., 3, 3) is finite, orthonormal and has determinant +1."""
    R = np.asarray(R)
    assert np.all(np.isfinite(R))
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=atol)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=atol)


def angle_deg(A, B):
    """Geodesic angle between rotations A and B (..., 3, 3), in degrees."""
    c = (np.trace(np.swapaxes(A, -1, -2) @ B, axis1=-2, axis2=-1) - 1) / 2
    return np.rad2deg(np.arccos(np.clip(c, -1, 1)))


def all_finite(tree) -> bool:
    """True when every leaf of a pytree (e.g. a gradient) is finite."""
    return all(bool(np.all(np.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))
