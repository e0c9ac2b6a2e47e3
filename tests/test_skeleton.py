"""Tests for the SMPL-24 skeleton and forward kinematics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imupose.geometry import skeleton


def _random_rots(rng, shape):
    n = int(np.prod(shape))
    return Rotation.random(n, random_state=rng).as_matrix().reshape(shape + (3, 3))


def _numpy_fk(local_rot, offsets, parents, root_pos):
    """Plain float64 NumPy oracle."""
    batch = local_rot.shape[:-3]
    grot = np.zeros(local_rot.shape, np.float64)
    gpos = np.zeros(batch + (len(parents), 3), np.float64)
    for idx in np.ndindex(*batch):
        for j, p in enumerate(parents):
            if p < 0:
                grot[idx + (j,)] = local_rot[idx + (j,)]
                gpos[idx + (j,)] = offsets[j] + root_pos[idx]
            else:
                grot[idx + (j,)] = grot[idx + (p,)] @ local_rot[idx + (j,)]
                gpos[idx + (j,)] = gpos[idx + (p,)] + grot[idx + (p,)] @ offsets[j]
    return grot, gpos


def test_static_metadata():
    assert len(skeleton.JOINT_NAMES) == 24 == len(skeleton.PARENTS) == skeleton.OFFSETS.shape[0]
    assert skeleton.OFFSETS.dtype == np.float32
    assert all(p < j for j, p in enumerate(skeleton.PARENTS))
    assert skeleton.PARENTS[0] == -1
    assert len(skeleton.PREDICTED_JOINTS) == 15
    groups = skeleton.JOINT_GROUPS
    assert sorted(groups["distal"] + groups["tracking"] + groups["other"]) == sorted(
        skeleton.PREDICTED_JOINTS
    )
    pos = skeleton.group_positions()
    for name, joints in groups.items():
        assert tuple(skeleton.PREDICTED_JOINTS[i] for i in pos[name]) == joints
    assert [skeleton.JOINT_NAMES[j] for j in skeleton.SENSOR_JOINTS] == [
        "left_elbow", "right_elbow", "left_knee", "right_knee", "head", "pelvis"
    ]  # fmt: skip
    # Body's left is +X: left joints have larger x than their right counterparts.
    rest = skeleton.rest_positions()
    for a, b in ((1, 2), (4, 5), (7, 8), (16, 17), (18, 19), (20, 21)):
        assert rest[a, 0] > 0.05 > -0.05 > rest[b, 0]
    # Head above pelvis above feet; feet in front (+Z) of the ankles.
    assert rest[15, 1] > rest[0, 1] > rest[7, 1] > rest[10, 1]
    assert rest[10, 2] > rest[7, 2]


def test_mirror_perm_swaps_names():
    for j, k in enumerate(skeleton.MIRROR_PERM):
        a, b = skeleton.JOINT_NAMES[j], skeleton.JOINT_NAMES[k]
        assert a.replace("left", "X").replace("right", "X") == b.replace("left", "X").replace(
            "right", "X"
        )
        assert skeleton.MIRROR_PERM[k] == j


def test_identity_gives_rest_skeleton():
    rot = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (2, 24, 3, 3))
    grot, gpos = skeleton.forward_kinematics(rot)
    assert grot.shape == (2, 24, 3, 3) and gpos.shape == (2, 24, 3)
    np.testing.assert_allclose(gpos[1], skeleton.rest_positions(), atol=1e-6)
    np.testing.assert_allclose(grot, rot, atol=0)


@pytest.mark.parametrize("batch", [(), (3,), (2, 1, 2)])
def test_oracle_and_bone_lengths(batch):
    rng = np.random.default_rng(0)
    local = _random_rots(rng, batch + (24,))
    root = rng.normal(size=batch + (3,))
    off = skeleton.OFFSETS.astype(np.float64)
    ref_rot, ref_pos = _numpy_fk(local, off, skeleton.PARENTS, root)
    with jax.enable_x64(True):
        grot, gpos = skeleton.forward_kinematics(jnp.asarray(local), root_pos=jnp.asarray(root))
        assert gpos.dtype == jnp.float64
        np.testing.assert_allclose(grot, ref_rot, atol=1e-12)
        np.testing.assert_allclose(gpos, ref_pos, atol=1e-12)
    parents = np.array(skeleton.PARENTS[1:])
    lengths = np.linalg.norm(np.asarray(gpos)[..., 1:, :] - np.asarray(gpos)[..., parents, :], axis=-1)
    np.testing.assert_allclose(
        lengths, np.broadcast_to(np.linalg.norm(off[1:], axis=-1), lengths.shape), atol=1e-10
    )


def test_left_knee_by_hand():
    """Left knee flexed 90 deg about +x: the shin points backwards (-Z)."""
    rot = np.tile(np.eye(3), (24, 1, 1))
    rot[4] = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    with jax.enable_x64(True):
        _, pos = skeleton.forward_kinematics(jnp.asarray(rot))
    pos = np.asarray(pos)
    rest = skeleton.rest_positions().astype(np.float64)
    ox, oy, oz = skeleton.OFFSETS[7].astype(np.float64)
    # Rx(90) maps (x, y, z) -> (x, -z, y).
    expected = rest[4] + np.array([ox, -oz, oy])
    np.testing.assert_allclose(pos[7], expected, atol=1e-6)
    assert pos[7, 2] < pos[4, 2] - 0.3  # ankle behind the knee
    np.testing.assert_allclose(pos[:7], rest[:7], atol=1e-6)  # nothing above moved


def test_jit_matches_eager():
    rng = np.random.default_rng(1)
    local = jnp.asarray(_random_rots(rng, (4, 24)), dtype=jnp.float32)
    root = jnp.asarray(rng.normal(size=(4, 3)), dtype=jnp.float32)
    eager = skeleton.forward_kinematics(local, root_pos=root)
    jitted = jax.jit(lambda r, t: skeleton.forward_kinematics(r, root_pos=t))(local, root)
    for a, b in zip(eager, jitted):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_mirror_twice_is_identity_and_mirrors_positions():
    rng = np.random.default_rng(2)
    # Moderate poses so the nearly-symmetric template keeps mirrored positions close.
    local = Rotation.from_rotvec(rng.normal(scale=0.5, size=(3 * 24, 3))).as_matrix()
    local = jnp.asarray(local.reshape(3, 24, 3, 3), dtype=jnp.float32)
    mirrored = skeleton.mirror_local_rotations(local)
    np.testing.assert_allclose(skeleton.mirror_local_rotations(mirrored), local, atol=0)
    det = np.linalg.det(np.asarray(mirrored))
    np.testing.assert_allclose(det, 1.0, atol=1e-5)
    _, pos = skeleton.forward_kinematics(local)
    _, mpos = skeleton.forward_kinematics(mirrored)
    flipped = np.asarray(pos)[:, list(skeleton.MIRROR_PERM)] * np.array([-1.0, 1.0, 1.0])
    # Template asymmetry is ~1 cm per bone; errors accumulate down the chains.
    assert np.max(np.abs(np.asarray(mpos) - flipped)) < 0.08
    np.testing.assert_allclose(
        skeleton.mirror_translation(jnp.array([1.0, 2.0, 3.0])), [-1.0, 2.0, 3.0]
    )


def test_bad_shape_raises():
    with pytest.raises(ValueError, match="24, 3, 3"):
        skeleton.forward_kinematics(jnp.zeros((5, 23, 3, 3)))
