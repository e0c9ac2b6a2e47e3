"""Tests for imupose.geometry.encodings: layouts, decoders (paper6 degenerate cases), eq. 1, rates, heading invariance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from imupose.geometry import encodings as enc
from imupose.geometry import rotations as rot
from helpers.rotations import all_finite as _finite, assert_rotation, rand_rot

SHAPES = [(), (1,), (3, 1, 2)]
KINDS = ["paper6", "zhou6", "pitchroll3", "rotmat9"]


def degenerate(sign, gamma):
    """Rotation with column 1 = (0, 0, sign) exactly and column 2 = (cos g, sin g, 0)."""
    c1 = np.array([0.0, 0.0, sign])
    c2 = np.array([np.cos(gamma), np.sin(gamma), 0.0])
    return np.stack([c1, c2, np.cross(c1, c2)], axis=-1)


def mirror_r22(R):
    """The rotation the r22 >= 0 rule selects in the degenerate case."""
    M = np.array(R, copy=True)
    M[..., 1, 1] = np.abs(M[..., 1, 1])
    M[..., :, 2] = np.cross(M[..., :, 0], M[..., :, 1])
    return M


# ----------------------------------------------------------------------------- layouts


def test_layouts_are_literal():
    M = np.arange(1.0, 10.0).reshape(3, 3)  # r_ij = 3 (i - 1) + j
    np.testing.assert_array_equal(
        enc.encode(M, "paper6"), [1, 4, 7, 8, 9, 2]
    )  # r11 r21 r31 r32 r33 r12
    np.testing.assert_array_equal(
        enc.encode(M, "zhou6"), [1, 4, 7, 2, 5, 8]
    )  # columns 1, 2
    np.testing.assert_array_equal(enc.encode(M, "pitchroll3"), [7, 8, 9])  # row 3
    np.testing.assert_array_equal(
        enc.encode(M, "rotmat9"), np.arange(1.0, 10.0)
    )  # row-major
    assert enc.ENCODING_DIMS == {"paper6": 6, "zhou6": 6, "pitchroll3": 3, "rotmat9": 9}


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("kind", KINDS)
def test_encode_decode_shapes_dtypes(kind, shape):
    R = rand_rot(shape, seed=1).astype(np.float32)
    x = enc.encode(R, kind)
    assert x.shape == shape + (enc.ENCODING_DIMS[kind],) and x.dtype == jnp.float32
    D = enc.decode(x, kind)
    assert D.shape == shape + (3, 3) and D.dtype == jnp.float32
    assert_rotation(D, atol=2e-6)


def test_errors():
    with pytest.raises(ValueError, match="paper6.*pitchroll3.*rotmat9.*zhou6"):
        enc.encode(np.eye(3), "quat4")
    with pytest.raises(ValueError, match="zhou6"):
        enc.decode(np.zeros(6), "rot6")
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        enc.decode(np.zeros((2, 5)), "paper6")
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        enc.encode(np.zeros((2, 3)), "zhou6")
    with pytest.raises(ValueError, match="six"):
        enc.root_relative(np.zeros((5, 3, 3)))


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("kind", ["paper6", "zhou6", "rotmat9"])
def test_roundtrip_exact_kinds(x64, kind, shape):
    R = rand_rot(shape, seed=2)
    D = enc.decode(enc.encode(R, kind), kind)
    np.testing.assert_allclose(D, R, atol=1e-13)
    assert_rotation(D)


@pytest.mark.parametrize("shape", SHAPES)
def test_pitchroll3_decode_is_yaw_free(x64, shape):
    R = rand_rot(shape, seed=3)
    x = enc.encode(R, "pitchroll3")
    D = np.asarray(enc.decode(x, "pitchroll3"))
    assert_rotation(D)
    np.testing.assert_allclose(D[..., 2, :], x, atol=1e-14)  # same vertical axis
    ypr = np.asarray(rot.matrix_to_yaw_pitch_roll(D))
    np.testing.assert_allclose(ypr[..., 0], 0.0, atol=1e-14)
    np.testing.assert_allclose(
        ypr[..., 1:], np.asarray(rot.matrix_to_yaw_pitch_roll(R))[..., 1:], atol=1e-12
    )
    # A rotation with zero yaw round-trips exactly.
    R0 = rot.yaw_pitch_roll_to_matrix(ypr * np.array([0.0, 1.0, 1.0]))
    np.testing.assert_allclose(
        enc.decode(enc.encode(R0, "pitchroll3"), "pitchroll3"), R0, atol=1e-14
    )


def test_pitchroll3_gimbal(x64):
    for x in [
        np.array([1.0, 0.0, 0.0]),
        np.array([-1.0, 0.0, 0.0]),
        np.array([0.0, 0.0, 1.0]),
    ]:
        D = enc.decode(x, "pitchroll3")
        assert_rotation(D)
        np.testing.assert_allclose(np.asarray(D)[2], x, atol=1e-15)
        assert np.all(np.isfinite(jax.jacrev(lambda v: enc.decode(v, "pitchroll3"))(x)))


def test_paper6_1000_random(x64):
    R = rand_rot((1000,), seed=4)
    D = enc.decode(enc.encode(R, "paper6"), "paper6")
    assert float(np.max(np.abs(np.asarray(D) - R))) < 1e-9
    assert_rotation(D, atol=1e-13)


def test_paper6_edge_rotations(x64):
    axes = np.array(
        [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0.3, -0.5, 0.8]], float
    )
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    R = np.concatenate([np.eye(3)[None], np.asarray(rot.so3_exp(np.pi * axes))])
    for kind in ["paper6", "zhou6", "rotmat9"]:
        np.testing.assert_allclose(enc.decode(enc.encode(R, kind), kind), R, atol=1e-13)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_paper6_degenerate_exact(x64, sign):
    gammas = np.linspace(-np.pi, np.pi, 25)
    R = np.stack([degenerate(sign, g) for g in gammas])
    x = enc.encode(R, "paper6")
    np.testing.assert_array_equal(np.asarray(x)[:, 3:5], 0.0)  # r32 = r33 = 0
    D = np.asarray(enc.decode(x, "paper6"))
    assert_rotation(D, atol=1e-14)
    # The paper's named case [0, 0, 1, 0, 0] (+ r12) and its mirror: rule r22 >= 0.
    np.testing.assert_allclose(D, mirror_r22(R), atol=1e-14)
    np.testing.assert_allclose(
        D[np.sin(gammas) >= 0], R[np.sin(gammas) >= 0], atol=1e-14
    )


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_paper6_degenerate_up_to_rounding(x64, sign):
    # scipy leaves ~1e-17 in r32, r33: below rounding noise, so the rule decides.
    g = np.random.default_rng(5).uniform(-np.pi, np.pi, (50, 1))
    R = (
        Rotation.from_euler("y", [[-sign * np.pi / 2]]) * Rotation.from_euler("x", g)
    ).as_matrix()
    assert np.allclose(R[:, :, 0], [0, 0, sign], atol=1e-15)
    D = np.asarray(enc.decode(enc.encode(R, "paper6"), "paper6"))
    assert_rotation(D, atol=1e-14)
    np.testing.assert_allclose(D, mirror_r22(R), atol=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("eps", [1e-7, 1e-9])
def test_paper6_near_degenerate(x64, sign, eps):
    rng = np.random.default_rng(6)
    base = Rotation.from_euler("y", [[-sign * np.pi / 2]])
    g = rng.uniform(-np.pi, np.pi, (200, 1))
    R = (
        Rotation.from_rotvec(eps * rng.normal(size=(200, 3)))
        * base
        * Rotation.from_euler("x", g)
    ).as_matrix()
    D = np.asarray(enc.decode(enc.encode(R, "paper6"), "paper6"))
    assert_rotation(D, atol=1e-13)
    np.testing.assert_allclose(D, R, atol=1e-9)
    # Worst corner: also c2 ~ e_x (r12 ~ 1 pins r22 only to ~sqrt(rounding)): still a
    # rotation and close to the input.
    R = (Rotation.from_rotvec(eps * rng.normal(size=(200, 3))) * base).as_matrix()
    D = np.asarray(enc.decode(enc.encode(R, "paper6"), "paper6"))
    assert_rotation(D, atol=1e-13)
    np.testing.assert_allclose(D, R, atol=1e-6)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("kind", KINDS)
def test_decode_arbitrary_input_is_rotation(kind, dtype):
    with jax.enable_x64(dtype == np.float64):
        d = enc.ENCODING_DIMS[kind]
        x = np.random.default_rng(7).normal(size=(200, d)).astype(dtype)
        special = np.zeros((4, d), dtype)
        special[1, 0] = 1.0
        special[2, :3] = [0.0, 0.0, -1.0]
        special[3, -1] = 1.0
        D = enc.decode(np.concatenate([x, special]), kind)
        assert D.dtype == dtype
        assert_rotation(D, atol=1e-5 if dtype == np.float32 else 1e-12)


# ----------------------------------------------------------------------------- gradients, transforms


@pytest.mark.slow
def test_decode_gradients_finite(x64):
    near = (
        Rotation.from_rotvec([1e-7, -2e-7, 0.5e-7])
        * Rotation.from_euler("y", -np.pi / 2)
    ).as_matrix()
    cases = {
        "paper6": [
            degenerate(1.0, 0.3),
            degenerate(-1.0, 0.0),
            degenerate(1.0, np.pi / 2),
            near,
            np.eye(3),
        ],
        "zhou6": [np.eye(3), degenerate(1.0, 0.3)],
        "pitchroll3": [np.eye(3), degenerate(1.0, 0.3), rot.rot_y(np.pi / 2)],
        "rotmat9": [rand_rot((), seed=8)],
    }
    for kind, mats in cases.items():
        for R in mats:
            x = enc.encode(R, kind)
            f = lambda v, kind=kind: enc.decode(v, kind)
            assert _finite(jax.jacrev(f)(x)), (kind, R)
            assert _finite(jax.jacfwd(f)(x)), (kind, R)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["paper6", "zhou6", "pitchroll3"])
def test_decode_gradients_numerical(x64, kind):
    x = enc.encode(rand_rot((), seed=9), kind) + 0.01
    check_grads(
        lambda v: enc.decode(v, kind), (x,), order=1, modes=("fwd", "rev"), eps=1e-6
    )


@pytest.mark.slow
def test_jit_vmap_match_eager(x64):
    R = rand_rot((4, 5), seed=10)
    for kind in KINDS:
        x = enc.encode(R, kind)
        dec = lambda v, kind=kind: enc.decode(v, kind)
        np.testing.assert_allclose(jax.jit(dec)(x), dec(x), atol=1e-13)
        np.testing.assert_allclose(jax.vmap(dec)(x), dec(x), atol=1e-13)
        np.testing.assert_allclose(
            jax.jit(lambda m, kind=kind: enc.encode(m, kind))(R), x
        )
    S = rand_rot((7, 6), seed=11)
    np.testing.assert_allclose(
        jax.jit(enc.root_relative)(S), enc.root_relative(S), atol=1e-14
    )
    np.testing.assert_allclose(
        jax.jit(lambda r: enc.angular_rate(r, 60.0))(S),
        enc.angular_rate(S, 60.0),
        atol=1e-12,
    )


# ----------------------------------------------------------------------------- frames, eq. 1, rates


def test_to_z_up(x64):
    C = enc.Z_UP_FROM_Y_UP
    assert_rotation(C)
    np.testing.assert_allclose(C @ np.array([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0])
    a = np.linspace(-3.0, 3.0, 7)
    np.testing.assert_allclose(
        enc.to_z_up(rot.rot_y(a)), rot.rot_z(a), atol=1e-15
    )  # heading -> yaw
    R = rand_rot((3, 2), seed=12)
    np.testing.assert_allclose(enc.to_z_up(R), C @ R @ C.T, atol=1e-15)
    # Row 3 of the Z-up matrix is the world vertical (Y-up e_y) seen in the body frame (relabelled).
    np.testing.assert_allclose(
        np.asarray(enc.to_z_up(R))[..., 2, :], (R[..., 1, :] @ C.T), atol=1e-15
    )


def test_root_relative(x64):
    S = rand_rot((2, 3, 6), seed=13)
    rel = np.asarray(enc.root_relative(S))
    assert rel.shape == (2, 3, 5, 3, 3)
    np.testing.assert_allclose(
        rel, np.swapaxes(S[..., 5:, :, :], -1, -2) @ S[..., :5, :, :], atol=1e-15
    )
    G = rand_rot((), seed=14)
    np.testing.assert_allclose(
        enc.root_relative(G @ S), rel, atol=1e-14
    )  # eq. 1: invariant to global rotation


def test_angular_rate(x64):
    fps = 50.0
    omega = np.array(
        [[0.4, -1.2, 2.0], [-3.0, 0.1, 0.5]]
    )  # rad/s, constant, per sensor
    T = 9
    t = np.arange(T) / fps
    R0 = rand_rot((2,), seed=15)
    R = (
        np.asarray(rot.so3_exp(t[:, None, None] * omega[None])) @ R0[None]
    )  # R_t = exp(t w) R0
    rate = np.asarray(enc.angular_rate(R, fps))
    assert rate.shape == (T, 2, 3)
    np.testing.assert_allclose(rate, np.broadcast_to(omega, rate.shape), atol=1e-10)
    np.testing.assert_allclose(rate[-1], rate[-2])
    np.testing.assert_array_equal(enc.angular_rate(R[:1], fps), np.zeros((1, 2, 3)))
    # Body-frame increments R_t = R0 exp(t w) give the rate rotated into the outer frame: R_t w.
    Rb = R0[None] @ np.asarray(rot.so3_exp(t[:, None, None] * omega[None]))
    np.testing.assert_allclose(
        enc.angular_rate(Rb, fps)[:-1],
        np.einsum("tsij,sj->tsi", Rb[:-1], omega),
        atol=1e-9,
    )


# ----------------------------------------------------------------------------- heading invariance


def _inputs(R_w_s, kind):
    return np.asarray(enc.encode(enc.to_z_up(enc.root_relative(R_w_s)), kind))


def test_heading_invariance(x64):
    """Which heading changes leave the root-relative, Z-up encodings unchanged.

    Whole body rotated about world Y (Y-up): every root-relative matrix is unchanged
    (eq. 1), so all encodings are. One sensor rotated about world Y with an upright root
    (a pure rotation about world Y): row 3 of the Z-up root-relative matrix is e_y^T
    R_root^T R_w_s = e_y^T R_w_s (the root fixes e_y), i.e. the world vertical in the
    sensor frame, which a rotation about the vertical does not change: pitchroll3 is
    unchanged, paper6 (column 1, r12) changes. With a tilted root this no longer holds.
    """
    sensors = rand_rot((6,), seed=17)
    sensors[5] = np.asarray(rot.rot_y(0.7))  # upright pelvis
    spin = np.asarray(rot.rot_y(1.1))  # rotation about the world vertical

    whole = np.einsum("ij,sjk->sik", spin, sensors)
    for kind in KINDS:
        np.testing.assert_allclose(
            _inputs(whole, kind), _inputs(sensors, kind), atol=1e-14
        )

    for i in range(5):
        one = sensors.copy()
        one[i] = spin @ sensors[i]
        before, after = _inputs(sensors, "pitchroll3"), _inputs(one, "pitchroll3")
        np.testing.assert_allclose(after, before, atol=1e-14)
        p_before, p_after = _inputs(sensors, "paper6"), _inputs(one, "paper6")
        assert np.max(np.abs(p_after[i] - p_before[i])) > 1e-2
        np.testing.assert_allclose(
            np.delete(p_after, i, 0), np.delete(p_before, i, 0), atol=1e-14
        )

    tilted = sensors.copy()
    tilted[5] = np.asarray(rot.rot_x(0.4)) @ tilted[5]  # pelvis pitched forward
    one = tilted.copy()
    one[0] = spin @ tilted[0]
    assert (
        np.max(np.abs(_inputs(one, "pitchroll3")[0] - _inputs(tilted, "pitchroll3")[0]))
        > 1e-2
    )
