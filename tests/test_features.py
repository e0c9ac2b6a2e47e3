"""Tests for model inputs and pose targets."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imupose.simulation import augment, sensors, synth
from imupose.core import configs
from imupose.geometry import encodings, features, rotations, skeleton

FPS = 30.0


@pytest.fixture(scope="module")
def motion():
    m = synth.generate(4, "mixed", 1.0, FPS)
    rot = jnp.asarray(np.stack([m.rot, synth.generate(5, "walk", 1.0, FPS).rot]))  # (2, 30, 24, 3, 3)
    trans = jnp.asarray(np.stack([m.trans, synth.generate(5, "walk", 1.0, FPS).trans]))
    return rot, trans


@pytest.mark.parametrize("name", configs.CONFIG_NAMES)
def test_input_dim_matches_config(motion, name):
    cfg = configs.get_config(name)
    rot, trans = motion
    sd = sensors.synthesize(rot, FPS, trans)
    x = features.model_inputs(sd.ori, cfg.data, FPS, acc=sd.acc)
    assert x.shape == (2, 30, configs.input_dim(cfg.data)) == (2, 30, cfg.model.input_dim)
    assert x.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(x)))
    y = features.targets(rot, cfg.data.output_kind)
    assert y.shape == (2, 30, cfg.model.output_dim)
    aux = features.aux_targets(x, cfg.data)
    assert aux.shape == (2, 30, cfg.model.aux_dim)


def test_rate_and_acc_slices():
    cfg = configs.get_config("pitchroll3_rate").data
    assert features.rate_slice(cfg) == slice(15, 30)
    assert features.acc_slice(cfg) == slice(30, 30)
    dip = configs.get_config("dip9acc").data
    assert features.rate_slice(dip) == slice(45, 45) and features.acc_slice(dip) == slice(45, 63)


def test_encoding_part_matches_encodings(motion):
    rot, _ = motion
    ori = sensors.synthesize(rot, FPS).ori
    cfg = configs.get_config("paper6").data
    x = features.model_inputs(ori, cfg, FPS)
    rel = encodings.to_z_up(encodings.root_relative(ori))
    np.testing.assert_allclose(x[0, 3, 6:12], encodings.encode(rel[0, 3, 1], "paper6"), atol=1e-6)


def test_rates_match_rotation_speed():
    """A forearm spinning at 2 rad/s about the pelvis's vertical reads 2 * RATE_SCALE."""
    num = 20
    t = jnp.arange(num, dtype=jnp.float32) / FPS
    ori = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (num, 6, 3, 3))
    ori = ori.at[:, 0].set(rotations.rot_y(2.0 * t))
    cfg = configs.get_config("pitchroll3_rate").data
    rate = features.aux_targets(features.model_inputs(ori, cfg, FPS), cfg).reshape(num, 5, 3)
    # World Y is the Z-up frame's third axis.
    np.testing.assert_allclose(rate[:, 0], jnp.broadcast_to(jnp.array([0.0, 0.0, 0.2]), (num, 3)), atol=1e-4)
    np.testing.assert_allclose(rate[:, 1:], 0.0, atol=1e-6)


def test_static_acc_reads_gravity_in_root():
    rot = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (5, 24, 3, 3))
    sd = sensors.synthesize(rot, FPS)
    cfg = configs.get_config("dip9acc").data
    x = features.model_inputs(sd.ori, cfg, FPS, acc=sd.acc)
    a = x[..., features.acc_slice(cfg)].reshape(5, 6, 3)
    np.testing.assert_allclose(a[:, :5], 0.0, atol=1e-6)
    np.testing.assert_allclose(a[:, 5], jnp.broadcast_to(jnp.array([0, 0, 9.81 / 30.0]), (5, 3)), atol=1e-6)
    with pytest.raises(ValueError, match="acc"):
        features.model_inputs(sd.ori, cfg, FPS)


@pytest.mark.parametrize("name", ["paper6", "pitchroll3", "pitchroll3_rate", "zhou6", "dip9acc"])
def test_heading_invariance(motion, name):
    """A whole-body rotation about world Y changes no input (eq. 1 removes the root)."""
    rot, trans = motion
    cfg = configs.get_config(name).data
    sd = sensors.synthesize(rot, FPS, trans)
    turned, turned_trans = augment.random_heading(jax.random.key(3), rot, trans)
    sd2 = sensors.synthesize(turned, FPS, turned_trans)
    assert float(jnp.max(jnp.abs(sd2.ori - sd.ori))) > 0.1
    x = features.model_inputs(sd.ori, cfg, FPS, acc=sd.acc)
    x2 = features.model_inputs(sd2.ori, cfg, FPS, acc=sd2.acc)
    np.testing.assert_allclose(x2, x, atol=2e-3)


@pytest.mark.slow
def test_single_sensor_yaw_pitchroll_vs_paper6():
    """Yawing one sensor of an upright body about world Y: pitchroll3 unchanged, paper6 changes."""
    m = synth.generate(2, "wave", 0.5, FPS)
    rot = jnp.asarray(m.rot).at[:, 0].set(rotations.rot_y(jnp.full((m.rot.shape[0],), 0.7)))
    ori = sensors.synthesize(rot, FPS).ori
    yawed = ori.at[:, 0].set(jnp.einsum("ij,tjk->tik", rotations.rot_y(jnp.float32(0.5)), ori[:, 0]))
    pr = configs.get_config("pitchroll3").data
    p6 = configs.get_config("paper6").data
    np.testing.assert_allclose(features.model_inputs(yawed, pr, FPS), features.model_inputs(ori, pr, FPS), atol=1e-5)
    assert float(jnp.max(jnp.abs(features.model_inputs(yawed, p6, FPS) - features.model_inputs(ori, p6, FPS)))) > 0.1


@pytest.mark.parametrize("kind", features.OUTPUT_KINDS)
def test_targets_round_trip(motion, kind):
    rot, _ = motion
    y = features.targets(rot, kind)
    r15 = features.targets_to_rotations(y, kind)
    assert r15.shape == (2, 30, 15, 3, 3)
    np.testing.assert_allclose(r15, rot[:, :, list(skeleton.PREDICTED_JOINTS)], atol=1e-5)
    full = features.full_pose(r15)
    assert full.shape == (2, 30, 24, 3, 3)
    other = [j for j in range(24) if j not in skeleton.PREDICTED_JOINTS]
    np.testing.assert_array_equal(full[:, :, other], jnp.broadcast_to(jnp.eye(3), (2, 30, 9, 3, 3)))
    np.testing.assert_allclose(full[:, :, list(skeleton.PREDICTED_JOINTS)], r15)
    with_root = features.full_pose(r15, root=rot[:, :, 0])
    np.testing.assert_array_equal(with_root[:, :, 0], rot[:, :, 0])


def test_targets_layout_joint_major(motion):
    rot, _ = motion
    y = features.targets(rot, "expmap")
    np.testing.assert_allclose(y[0, 0, 9:12], rotations.so3_log(rot[0, 0, 4]), atol=1e-6)  # left knee
    with pytest.raises(ValueError):
        features.targets_to_rotations(y[..., :44], "expmap")
    with pytest.raises(ValueError):
        features.targets(rot, "quat")


def test_jit(motion):
    rot, _ = motion
    ori = sensors.synthesize(rot, FPS).ori
    cfg = configs.get_config("pitchroll3_rate").data
    f = jax.jit(features.model_inputs, static_argnums=(1, 2))
    np.testing.assert_allclose(f(ori, cfg, FPS), features.model_inputs(ori, cfg, FPS), atol=1e-6)
