"""Tests for the seeded augmentations."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imupose.simulation import augment, sensors, synth
from imupose.core import configs
from imupose.geometry import rotations, skeleton

FPS = 30.0


@pytest.fixture(scope="module")
def ori():
    """(2, 40, 6, 3, 3) sensor orientations of two synthetic motions."""
    ms = [synth.generate(s, "mixed", 40 / FPS, FPS) for s in (1, 2)]
    rot = jnp.asarray(np.stack([m.rot for m in ms]))
    return sensors.synthesize(rot, FPS).ori


def _angles(a, b):
    return np.degrees(np.asarray(rotations.geodesic_angle(a, b)))


def _assert_rotations(r):
    assert float(jnp.max(rotations.orthonormality_error(r))) < 1e-4


KEY = jax.random.key(0)

SENSOR_FNS = {
    "noise": lambda k, o, p: augment.orientation_noise(k, o, p),
    "impulse": lambda k, o, p: augment.impulse_noise(k, o, 0.2 if p else 0.0, p),
    "drift": lambda k, o, p: augment.yaw_drift(k, o, FPS, p),
    "mounting": lambda k, o, p: augment.mounting_offsets(k, o, p),
    "magnetic": lambda k, o, p: augment.magnetic_interference(k, o, FPS, max_deg=6 * p),
}


@pytest.mark.parametrize("name", sorted(SENSOR_FNS))
def test_zero_is_identity_and_seeded(ori, name):
    fn = SENSOR_FNS[name]
    np.testing.assert_array_equal(fn(KEY, ori, 0.0), ori)
    a = fn(KEY, ori, 10.0)
    b = fn(KEY, ori, 10.0)
    c = fn(jax.random.key(1), ori, 10.0)
    assert a.shape == ori.shape and a.dtype == ori.dtype
    _assert_rotations(a)
    np.testing.assert_array_equal(a, b)
    assert float(jnp.max(jnp.abs(a - c))) > 1e-3
    assert float(jnp.max(jnp.abs(a - ori))) > 1e-3


def test_noise_magnitude(ori):
    out = augment.orientation_noise(KEY, ori, 3.0)
    rms = np.sqrt(np.mean(_angles(ori, out) ** 2))
    assert abs(rms - 3.0 * np.sqrt(3.0)) < 0.3


def test_mounting_is_constant_over_time(ori):
    out = augment.mounting_offsets(KEY, ori, 5.0)
    rel = np.einsum("...ji,...jk->...ik", np.asarray(ori), np.asarray(out))  # R^T R' = R_off
    np.testing.assert_allclose(rel, np.broadcast_to(rel[:, :1], rel.shape), atol=1e-5)
    assert not np.allclose(rel[0, 0], rel[1, 0], atol=1e-3)  # one offset per sequence
    ang = _angles(ori, out)
    assert 2.0 < np.sqrt(np.mean(ang**2)) < 16.0


def test_impulses_are_sparse_and_short(ori):
    out = augment.impulse_noise(KEY, ori, 0.02, 20.0)
    hit = _angles(ori, out) > 1e-2
    frac = hit.mean()
    assert 0.005 < frac < 0.15  # about prob * mean length (2)
    assert _angles(ori, out).max() > 10.0


def test_drift_and_magnetic_are_yaw_only(ori):
    drift = augment.yaw_drift(KEY, ori, FPS, 5.0)
    mag = augment.magnetic_interference(KEY, ori, FPS, sensors=(0, 4), max_deg=60.0)
    for out in (drift, mag):
        # Ry(theta) R keeps row 2 (world vertical in the sensor frame): pitch and roll unchanged.
        np.testing.assert_allclose(out[..., 1, :], ori[..., 1, :], atol=1e-5)
    np.testing.assert_allclose(drift[:, 0], ori[:, 0], atol=1e-5)  # zero error at frame 0
    changed = _angles(ori, mag).max(axis=(0, 1))
    assert changed[0] > 5.0 and changed[4] > 5.0
    np.testing.assert_array_equal(mag[:, :, [1, 2, 3, 5]], ori[:, :, [1, 2, 3, 5]])
    assert _angles(ori, mag).max() <= 60.0 + 1e-3


def test_drift_grows_with_time():
    ori = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (64, 600, 6, 3, 3))
    out = augment.yaw_drift(KEY, ori, 60.0, 1.0)
    ang = _angles(ori, out)  # (64, 600, 6)
    rms_end = np.sqrt(np.mean(ang[:, -1] ** 2))
    assert 6.0 < rms_end < 14.0  # ~ 1 deg/s * 10 s
    assert np.sqrt(np.mean(ang[:, 300] ** 2)) < rms_end


@pytest.mark.slow
def test_vmappable(ori):
    cfg = configs.AugmentConfig(noise_deg=1.0, impulse_prob=0.05, impulse_deg=5.0,
                                drift_deg_per_s=0.5, mounting_deg=2.0)  # fmt: skip
    keys = jax.random.split(KEY, ori.shape[0])
    out = jax.jit(jax.vmap(lambda k, o: augment.apply_sensor_noise(k, o, FPS, cfg)))(keys, ori)
    assert out.shape == ori.shape
    _assert_rotations(out)
    one = augment.apply_sensor_noise(keys[1], ori[1], FPS, cfg)
    np.testing.assert_allclose(out[1], one, atol=1e-5)
    np.testing.assert_array_equal(augment.apply_sensor_noise(KEY, ori, FPS, configs.AugmentConfig()), ori)
    assert augment.apply is augment.apply_sensor_noise


@pytest.mark.slow
def test_random_heading_rotates_root_only():
    m = synth.generate(0, "walk", 1.0, FPS)
    rot = jnp.asarray(np.stack([m.rot, m.rot]))
    trans = jnp.asarray(np.stack([m.trans, m.trans]))
    out, new_trans = augment.random_heading(KEY, rot, trans)
    np.testing.assert_array_equal(out[:, :, 1:], rot[:, :, 1:])
    _assert_rotations(out)
    # Positions rotate rigidly about world Y: heights are unchanged, horizontal distances kept.
    _, p = skeleton.forward_kinematics(rot, root_pos=trans)
    _, q = skeleton.forward_kinematics(out, root_pos=new_trans)
    np.testing.assert_allclose(q[..., 1], p[..., 1], atol=1e-4)
    np.testing.assert_allclose(
        jnp.linalg.norm(q[..., [0, 2]], axis=-1), jnp.linalg.norm(p[..., [0, 2]], axis=-1), atol=1e-4
    )
    # Different sequences in the batch get different headings; same key is deterministic.
    h = np.asarray(rotations.so3_log(jnp.einsum("...ij,...kj->...ik", out[:, 0, 0], rot[:, 0, 0])))
    assert abs(h[0, 1] - h[1, 1]) > 1e-3 and np.allclose(h[:, [0, 2]], 0, atol=1e-4)
    np.testing.assert_array_equal(augment.random_heading(KEY, rot), out)
    # vmap, as data.py uses it.
    vm = jax.vmap(augment.random_heading)(jax.random.split(KEY, 2), rot)
    assert vm.shape == rot.shape


@pytest.mark.slow
def test_time_warp():
    m = synth.generate(0, "walk", 2.0, FPS)
    rot = jnp.asarray(m.rot)
    same, mask = augment.time_warp(1.0, rot, FPS)
    np.testing.assert_allclose(same, rot, atol=1e-5)
    np.testing.assert_array_equal(mask, 1.0)
    fast, fmask = augment.time_warp(2.0, rot, FPS)
    np.testing.assert_allclose(fast[: len(rot) // 2], rot[::2][: len(rot) // 2], atol=1e-4)
    assert float(fmask.sum()) == pytest.approx(len(rot) / 2, abs=1)
    slow, smask = augment.time_warp(0.5, rot, FPS)
    np.testing.assert_allclose(slow[::2], rot[: (len(rot) + 1) // 2], atol=1e-4)
    np.testing.assert_array_equal(smask, 1.0)
    _assert_rotations(slow)
    # Random warps: seeded, vmapped over a batch, mask respects the input mask.
    batch = jnp.stack([rot, rot])
    in_mask = jnp.ones((2, len(rot)), jnp.float32).at[1, 40:].set(0.0)
    a, am = augment.time_warp(KEY, batch, FPS, 0.2, in_mask)
    b, _ = augment.time_warp(KEY, batch, FPS, 0.2, in_mask)
    np.testing.assert_array_equal(a, b)
    assert a.shape == batch.shape and am.shape == (2, len(rot))
    assert float(am[1].sum()) <= 40 / 0.8 + 1
    assert float(jnp.max(jnp.abs(a[0] - rot))) > 1e-3


def test_posture_offsets_are_constant_per_joint_and_seen_by_the_sensors():
    m = synth.generate(3, "walk", 1.0, FPS)
    rot = jnp.asarray(m.rot)  # (T, 24, 3, 3)
    np.testing.assert_allclose(augment.posture_offsets(KEY, rot, 0.0), rot, atol=1e-6)
    out = augment.posture_offsets(KEY, rot, 8.0)
    _assert_rotations(out)
    np.testing.assert_array_equal(out[:, 0], rot[:, 0])  # the root (heading) is untouched
    # The offset out R^T of every joint is one constant rotation over time, of about the asked size.
    d = np.asarray(jnp.einsum("tjab,tjcb->tjac", out[:, 1:], rot[:, 1:]))
    np.testing.assert_allclose(d, np.broadcast_to(d[:1], d.shape), atol=1e-5)
    ang = _angles(out[0, 1:], rot[0, 1:])
    assert 3.0 < float(np.median(ang)) < 25.0 and float(ang.max()) < 60.0
    np.testing.assert_array_equal(augment.posture_offsets(KEY, rot, 8.0), out)  # seeded
    # Applied before synthesis, the virtual sensors below a moved joint see it.
    moved = np.asarray(sensors.synthesize(out[None], FPS).ori)[0]
    base = np.asarray(sensors.synthesize(rot[None], FPS).ori)[0]
    assert float(_angles(moved, base).mean()) > 1.0
    with pytest.raises(ValueError, match="posture_offsets"):
        augment.posture_offsets(KEY, rot[0], 8.0)


def test_posture_augmentation_in_the_batch_pipeline():
    """data.augment.posture_deg is a motion augmentation: it changes targets and inputs of training batches only,
    and its range is checked."""
    from imupose.data import pipeline

    cfg = configs.get_config("tiny", ["data.augment.posture_deg=10"])
    m = synth.generate(4, "walk", 1.0, cfg.data.fps)
    rot = jnp.asarray(m.rot)[None]
    mask = jnp.ones(rot.shape[:2])
    kw = dict(data_cfg=cfg.data, fps=cfg.data.fps, augment_sensors=False)
    plain = pipeline.batch_from_motion(KEY, rot, mask, augment_motion=False, **kw)
    aug = pipeline.batch_from_motion(KEY, rot, mask, augment_motion=True, **kw)
    assert float(jnp.abs(aug.y - plain.y).max()) > 1e-2 and float(jnp.abs(aug.x - plain.x).max()) > 1e-2
    with pytest.raises(ValueError, match="posture_deg"):
        configs.get_config("tiny", ["data.augment.posture_deg=90"])
