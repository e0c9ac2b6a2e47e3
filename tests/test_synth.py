"""Tests for the procedural motion generator."""

import jax.numpy as jnp
import numpy as np
import pytest

from imupose.core import errors
from imupose.geometry import rotations, skeleton
from imupose.simulation import synth

SECONDS, FPS = 3.0, 30.0


@pytest.fixture(scope="module")
def motions():
    return {kind: synth.generate(5, kind, SECONDS, FPS) for kind in synth.KINDS}


def _fk(m):
    grot, pos = skeleton.forward_kinematics(jnp.asarray(m.rot), root_pos=jnp.asarray(m.trans))
    return np.asarray(grot), np.asarray(pos)


def test_shapes_and_types(motions):
    for kind, m in motions.items():
        assert m.rot.shape == (90, 24, 3, 3) and m.rot.dtype == np.float32
        assert m.trans.shape == (90, 3) and m.trans.dtype == np.float32
        assert m.fps == FPS == m.source_fps
        assert kind in m.name


def test_orthonormal(motions):
    for m in motions.values():
        err = np.asarray(rotations.orthonormality_error(jnp.asarray(m.rot)))
        assert err.max() < 1e-5


def test_deterministic_per_seed():
    a = synth.generate(11, "mixed", 2.0, FPS)
    b = synth.generate(11, "mixed", 2.0, FPS)
    c = synth.generate(12, "mixed", 2.0, FPS)
    np.testing.assert_array_equal(a.rot, b.rot)
    np.testing.assert_array_equal(a.trans, b.trans)
    assert np.abs(a.rot - c.rot).max() > 1e-2


def test_joint_angles_within_150_deg(motions):
    for m in motions.values():
        ang = np.linalg.norm(np.asarray(rotations.so3_log(jnp.asarray(m.rot[:, 1:]))), axis=-1)
        assert np.degrees(ang).max() < 150.0


def test_body_upright_and_feet_on_floor(motions):
    for m in motions.values():
        _, pos = _fk(m)
        feet = pos[:, list(synth._FEET), 1]
        assert abs(feet.min()) < 1e-4  # lowest foot touches y = 0
        assert np.all(pos[:, 7, 1] < pos[:, 0, 1] - 0.5)  # ankles well below the pelvis
        assert np.all(pos[:, 8, 1] < pos[:, 0, 1] - 0.5)
        assert np.all(pos[:, 15, 1] > pos[:, 0, 1] + 0.4)  # head above the pelvis


def test_knees_bend_forwards(motions):
    """In the thigh's frame the ankle never moves forwards of the knee (shin swings back)."""
    for m in motions.values():
        grot, pos = _fk(m)
        for hip, knee, ankle in ((1, 4, 7), (2, 5, 8)):
            shin = np.einsum("tji,tj->ti", grot[:, hip], pos[:, ankle] - pos[:, knee])
            assert shin[:, 2].max() < 0.01
            # Knee flexion is a positive rotation about the knee's x axis.
            w = np.asarray(rotations.so3_log(jnp.asarray(m.rot[:, knee])))
            assert w[:, 0].min() > -1e-3


def test_walking_feet_alternate(motions):
    m = motions["walk"]
    grot, pos = _fk(m)
    # Foot positions along the pelvis's heading direction.
    fwd = grot[:, 0, :, 2] * np.array([1.0, 0.0, 1.0])
    fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
    diff = np.einsum("ti,ti->t", pos[:, 7] - pos[:, 8], fwd)
    assert diff.max() > 0.2 and diff.min() < -0.2
    crossings = np.sum(np.diff(np.sign(diff)) != 0)
    assert crossings >= 4  # at least 0.8 cycles/s for 3 s: each foot leads at least twice
    # The body travels forwards at a walking speed.
    speed = np.linalg.norm(m.trans[-1, [0, 2]] - m.trans[0, [0, 2]]) / SECONDS
    assert 0.5 < speed < 2.5


def test_wave_raises_a_hand(motions):
    _, pos = _fk(motions["wave"])
    above = np.maximum(pos[:, 20, 1] - pos[:, 18, 1], pos[:, 21, 1] - pos[:, 19, 1])
    assert np.all(above > 0.05)


def test_generate_set_varied():
    ms = synth.generate_set(3, 5, 1.0, FPS)
    assert len(ms) == 5
    kinds = {m.name.split("-")[1] for m in ms}
    assert kinds == set(synth.KINDS)
    again = synth.generate_set(3, 5, 1.0, FPS)
    assert [m.name for m in ms] == [m.name for m in again]
    assert synth.generate_set(3, 0, 1.0, FPS) == []


def test_bad_arguments():
    with pytest.raises(errors.InputError, match="kind"):
        synth.generate(0, "dance", 1.0)
    with pytest.raises(errors.InputError):
        synth.generate(0, "walk", 0.0)


def test_single_frame():
    m = synth.generate(0, "mixed", 0.01, FPS)
    assert m.rot.shape == (1, 24, 3, 3)
