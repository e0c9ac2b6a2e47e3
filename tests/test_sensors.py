"""Tests for virtual IMU synthesis."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imupose.simulation import sensors
from imupose.geometry import skeleton


def _random_local(rng, shape, scale=0.6):
    n = int(np.prod(shape))
    rv = rng.normal(scale=scale, size=(n, 3))
    return Rotation.from_rotvec(rv).as_matrix().reshape(shape + (3, 3)).astype(np.float32)


def test_orientations_are_segment_globals():
    rng = np.random.default_rng(0)
    local = jnp.asarray(_random_local(rng, (5, 24)))
    grot, _ = skeleton.forward_kinematics(local)
    ori = sensors.sensor_orientations(grot)
    assert ori.shape == (5, 6, 3, 3)
    for s, j in enumerate(skeleton.SENSOR_JOINTS):
        np.testing.assert_allclose(ori[:, s], grot[:, j])


def test_positions_ride_on_their_segments():
    rng = np.random.default_rng(1)
    local = jnp.asarray(_random_local(rng, (7, 24)))
    grot, gpos = skeleton.forward_kinematics(local)
    pos = np.asarray(sensors.sensor_positions(gpos, grot))
    assert pos.shape == (7, 6, 3)
    # In the segment frame, each sensor has a fixed position relative to its joint.
    for s, j in enumerate(skeleton.SENSOR_JOINTS):
        local_p = np.einsum("tji,tj->ti", np.asarray(grot[:, j]), pos[:, s] - np.asarray(gpos[:, j]))
        np.testing.assert_allclose(local_p, np.broadcast_to(local_p[0], local_p.shape), atol=1e-5)
    # Rest placement: forearm sensors between elbow and wrist, shin between knee and ankle.
    rest = skeleton.rest_positions()
    eye = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (24, 3, 3))
    rest_pos = np.asarray(sensors.sensor_positions(jnp.asarray(rest), eye))
    np.testing.assert_allclose(rest_pos[2], 0.5 * (rest[4] + rest[7]), atol=1e-6)
    assert rest[18, 0] < rest_pos[0, 0] < rest[20, 0]
    assert rest_pos[4, 1] > rest[15, 1]  # head sensor above the head joint


def test_static_sensor_reads_gravity_up():
    rot = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (10, 24, 3, 3))
    data = sensors.synthesize(rot, fps=60.0)
    assert data.ori.shape == (10, 6, 3, 3) and data.acc.shape == (10, 6, 3)
    expected = np.broadcast_to(np.array([0.0, 9.81, 0.0], np.float32), (10, 6, 3))
    np.testing.assert_allclose(data.acc, expected, atol=1e-4)


def test_translation_acceleration_and_edges():
    fps, num = 50.0, 12
    t = np.arange(num) / fps
    a = np.array([1.0, -2.0, 0.5])
    trans = 0.5 * t[:, None] ** 2 * a + np.array([0.3, 0.0, 0.1]) * t[:, None]
    rot = np.broadcast_to(np.eye(3), (num, 24, 3, 3))
    with jax.enable_x64(True):
        data = sensors.synthesize(jnp.asarray(rot), fps, trans=jnp.asarray(trans))
        acc = np.asarray(data.acc)
    expected = a + np.array([0.0, 9.81, 0.0])
    np.testing.assert_allclose(acc, np.broadcast_to(expected, acc.shape), atol=1e-8)


def test_finite_difference_on_sine_and_time_axis():
    fps, num = 100.0, 200
    t = np.arange(num) / fps
    pos = np.zeros((num, 6, 3))
    pos[..., 0] = np.sin(2 * np.pi * t)[:, None]
    with jax.enable_x64(True):
        acc = np.asarray(sensors.sensor_accelerations(jnp.asarray(pos), fps))
        # Time on another axis gives the same numbers.
        acc2 = np.asarray(sensors.sensor_accelerations(jnp.asarray(pos.transpose(1, 0, 2)), fps, axis=1))
    true = -((2 * np.pi) ** 2) * np.sin(2 * np.pi * t)
    np.testing.assert_allclose(acc[1:-1, :, 0], np.broadcast_to(true[1:-1, None], (num - 2, 6)), atol=0.05)
    np.testing.assert_allclose(acc[0], acc[1])
    np.testing.assert_allclose(acc[-1], acc[-2])
    np.testing.assert_allclose(acc2.transpose(1, 0, 2), acc)


def test_short_sequence_is_gravity_only():
    pos = jnp.ones((2, 6, 3), jnp.float32)
    acc = sensors.sensor_accelerations(pos, 60.0)
    np.testing.assert_allclose(acc[..., 1], 9.81)


@pytest.mark.parametrize("batch", [(2,), (1, 2)])
def test_batched_matches_unbatched(batch):
    rng = np.random.default_rng(3)
    local = _random_local(rng, batch + (6, 24))
    trans = rng.normal(size=batch + (6, 3)).astype(np.float32)
    data = jax.jit(sensors.synthesize, static_argnums=1)(jnp.asarray(local), 60.0, jnp.asarray(trans))
    assert data.ori.shape == batch + (6, 6, 3, 3) and data.acc.shape == batch + (6, 6, 3)
    flat_l = local.reshape((-1, 6, 24, 3, 3))
    flat_t = trans.reshape((-1, 6, 3))
    for i in range(flat_l.shape[0]):
        one = sensors.synthesize(flat_l[i], 60.0, flat_t[i])
        np.testing.assert_allclose(np.asarray(data.acc).reshape((-1, 6, 6, 3))[i], one.acc, atol=1e-2)
        np.testing.assert_allclose(np.asarray(data.ori).reshape((-1, 6, 6, 3, 3))[i], one.ori, atol=1e-6)


def test_bad_trans_shape():
    with pytest.raises(ValueError, match="trans"):
        sensors.synthesize(jnp.zeros((4, 24, 3, 3)), 60.0, trans=jnp.zeros((3, 3)))
