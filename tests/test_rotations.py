"""Tests for imupose.geometry.rotations: round trips, scipy agreement, edge cases, gradients, jit/vmap."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation, Slerp

from imupose.geometry import rotations as rot
from imupose.geometry import rotations_np
from helpers.rotations import all_finite as _finite, assert_rotation, rand_rot

SHAPES = [(), (1,), (3, 1, 2)]


def rand_rotvec(shape, seed=0, scale=1.0):
    n = int(np.prod(shape)) if shape else 1
    return (Rotation.random(n, random_state=seed).as_rotvec() * scale).reshape(
        tuple(shape) + (3,)
    )


def to_wxyz(q_xyzw):
    q = np.concatenate([q_xyzw[..., 3:], q_xyzw[..., :3]], axis=-1)
    return np.where(q[..., :1] < 0, -q, q)


def half_turns():
    axes = np.array(
        [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3], [-1, -1, -1]], float
    )
    rng = np.random.default_rng(3)
    axes = np.concatenate([axes, rng.normal(size=(10, 3))])
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    return axes * np.pi


# ----------------------------------------------------------------------------- exp / log


@pytest.mark.parametrize("shape", SHAPES)
def test_exp_log_roundtrip_and_scipy(x64, shape):
    w = rand_rotvec(shape, seed=1)
    R = rot.so3_exp(w)
    assert R.shape == shape + (3, 3) and R.dtype == jnp.float64
    ref = Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(R.shape)
    np.testing.assert_allclose(R, ref, atol=1e-14)
    np.testing.assert_allclose(rot.so3_log(R), w, atol=1e-12)
    np.testing.assert_allclose(
        rot.matrix_to_axis_angle(rot.axis_angle_to_matrix(w)), w, atol=1e-12
    )


@pytest.mark.parametrize("shape", SHAPES)
def test_log_exp_roundtrip_uniform(x64, shape):
    R = rand_rot(shape, seed=2)
    w = rot.so3_log(R)
    assert w.shape == shape + (3,)
    assert np.all(np.linalg.norm(w, axis=-1) <= np.pi + 1e-12)
    np.testing.assert_allclose(rot.so3_exp(w), R, atol=1e-13)


@pytest.mark.parametrize("scale", [0.0, 1e-12, 1e-7, 1e-4])
def test_exp_log_near_identity(x64, scale):
    w = rand_rotvec((50,), seed=4) * scale
    R = rot.so3_exp(w)
    ref = Rotation.from_rotvec(w).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-15)
    np.testing.assert_allclose(rot.so3_log(R), w, atol=1e-15, rtol=1e-8)


def test_log_half_turns(x64):
    w = half_turns()
    R = rot.so3_exp(w)
    w_back = np.asarray(rot.so3_log(R))
    np.testing.assert_allclose(np.linalg.norm(w_back, axis=-1), np.pi, atol=1e-12)
    # The axis sign is arbitrary at pi, but the rotation is not.
    np.testing.assert_allclose(rot.so3_exp(w_back), R, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(w_back * w, -1)), np.pi**2, atol=1e-10)


@pytest.mark.parametrize("delta", [1e-3, 1e-6, 1e-9])
def test_log_near_pi(x64, delta):
    axes = half_turns() / np.pi
    w = axes * (np.pi - delta)
    np.testing.assert_allclose(rot.so3_log(rot.so3_exp(w)), w, atol=1e-10)


def test_float32_roundtrip():
    R = rand_rot((100,), seed=5).astype(np.float32)
    w = rot.so3_log(R)
    assert w.dtype == jnp.float32
    np.testing.assert_allclose(rot.so3_exp(w), R, atol=2e-6)
    np.testing.assert_allclose(
        rot.so3_exp(np.zeros((2, 3), np.float32)), np.broadcast_to(np.eye(3), (2, 3, 3))
    )


def test_accepts_int_and_lists():
    assert rot.so3_exp([0, 0, 0]).dtype == jnp.float32
    np.testing.assert_allclose(rot.rot_z(0), np.eye(3))


# ----------------------------------------------------------------------------- quaternions


@pytest.mark.parametrize("shape", SHAPES)
def test_quat_matches_scipy(x64, shape):
    R = rand_rot(shape, seed=6)
    q = rot.matrix_to_quat(R)
    ref = to_wxyz(Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()).reshape(
        shape + (4,)
    )
    np.testing.assert_allclose(q, ref, atol=1e-14)
    assert np.all(np.asarray(q)[..., 0] >= 0)
    np.testing.assert_allclose(rot.quat_to_matrix(q), R, atol=1e-14)
    np.testing.assert_allclose(rot.quat_to_matrix(-q), R, atol=1e-14)


def test_quat_edge_cases(x64):
    R = np.concatenate([np.eye(3)[None], np.asarray(rot.so3_exp(half_turns()))])
    q = rot.matrix_to_quat(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(rot.quat_to_matrix(q), R, atol=1e-14)
    np.testing.assert_allclose(q[0], [1, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(q)[1:, 0], 0.0, atol=1e-15)


def test_quat_mul_inv_normalize(x64):
    q1 = to_wxyz(Rotation.random(20, random_state=7).as_quat())
    q2 = to_wxyz(Rotation.random(20, random_state=8).as_quat())
    R12 = rot.quat_to_matrix(rot.quat_mul(q1, q2))
    np.testing.assert_allclose(
        R12, rot.quat_to_matrix(q1) @ rot.quat_to_matrix(q2), atol=1e-14
    )
    ident = rot.quat_mul(q1, rot.quat_inv(q1))
    np.testing.assert_allclose(
        ident, np.broadcast_to([1.0, 0, 0, 0], ident.shape), atol=1e-15
    )
    np.testing.assert_allclose(
        rot.quat_inv(3.0 * q1), rot.quat_inv(q1) / 3.0, atol=1e-15
    )
    np.testing.assert_allclose(rot.quat_normalize(2.5 * q1), q1, atol=1e-15)
    np.testing.assert_allclose(
        rot.quat_to_matrix(2.5 * q1), rot.quat_to_matrix(q1), atol=1e-14
    )
    assert np.all(np.isfinite(rot.quat_normalize(np.zeros(4))))


def test_quat_slerp_matches_scipy_and_takes_short_path(x64):
    rs = Rotation.random(2, random_state=9)
    q0, q1 = to_wxyz(rs.as_quat())
    ts = np.linspace(0.0, 1.0, 7)
    ref = Slerp([0.0, 1.0], rs)(ts).as_matrix()
    got = rot.quat_to_matrix(rot.quat_slerp(q0[None], q1[None], ts))
    np.testing.assert_allclose(got, ref, atol=1e-13)
    got_flipped = rot.quat_to_matrix(rot.quat_slerp(q0[None], -q1[None], ts))
    np.testing.assert_allclose(got_flipped, ref, atol=1e-13)
    np.testing.assert_allclose(rot.quat_slerp(q0, q0, 0.3), q0, atol=1e-15)


# ----------------------------------------------------------------------------- axis rotations, Euler


@pytest.mark.parametrize("shape", SHAPES)
def test_axis_rotations_match_scipy(x64, shape):
    a = np.random.default_rng(10).uniform(-np.pi, np.pi, shape)
    for fn, ax in [(rot.rot_x, "x"), (rot.rot_y, "y"), (rot.rot_z, "z")]:
        ref = (
            Rotation.from_euler(ax, a.reshape(-1, 1))
            .as_matrix()
            .reshape(shape + (3, 3))
        )
        np.testing.assert_allclose(fn(a), ref, atol=1e-15)


@pytest.mark.parametrize("shape", SHAPES)
def test_yaw_pitch_roll_is_scipy_intrinsic_zyx(x64, shape):
    R = rand_rot(shape, seed=11)
    ypr = rot.matrix_to_yaw_pitch_roll(R)
    ref = (
        Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("ZYX").reshape(shape + (3,))
    )
    np.testing.assert_allclose(ypr, ref, atol=1e-12)
    np.testing.assert_allclose(rot.yaw_pitch_roll_to_matrix(ypr), R, atol=1e-13)
    # Intrinsic Z-Y-X [yaw, pitch, roll] is also extrinsic x-y-z [roll, pitch, yaw].
    flat = np.asarray(ypr).reshape(-1, 3)
    ext = Rotation.from_euler("xyz", flat[:, ::-1]).as_matrix().reshape(R.shape)
    np.testing.assert_allclose(ext, R, atol=1e-13)


def test_yaw_pitch_roll_formulas_literally(x64):
    R = rand_rot((30,), seed=12)
    r = lambda i, j: R[:, i - 1, j - 1]
    ypr = np.asarray(rot.matrix_to_yaw_pitch_roll(R))
    np.testing.assert_allclose(ypr[:, 0], np.arctan2(r(2, 1), r(1, 1)), atol=1e-14)
    np.testing.assert_allclose(
        ypr[:, 1], np.arctan2(-r(3, 1), np.hypot(r(3, 2), r(3, 3))), atol=1e-14
    )
    np.testing.assert_allclose(ypr[:, 2], np.arctan2(r(3, 2), r(3, 3)), atol=1e-14)
    ypr_in = np.random.default_rng(13).uniform([-3, -1.5, -3], [3, 1.5, 3], (30, 3))
    np.testing.assert_allclose(
        rot.matrix_to_yaw_pitch_roll(rot.yaw_pitch_roll_to_matrix(ypr_in)),
        ypr_in,
        atol=1e-12,
    )
    np.testing.assert_allclose(
        rot.yaw_pitch_roll_to_matrix(ypr_in),
        rot.rot_z(ypr_in[:, 0]) @ rot.rot_y(ypr_in[:, 1]) @ rot.rot_x(ypr_in[:, 2]),
        atol=1e-15,
    )


@pytest.mark.parametrize(
    "pitch", [np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-9, -np.pi / 2 + 1e-12]
)
def test_yaw_pitch_roll_gimbal_lock(x64, pitch):
    rng = np.random.default_rng(14)
    ypr = np.stack(
        [rng.uniform(-3, 3, 20), np.full(20, pitch), rng.uniform(-3, 3, 20)], -1
    )
    R = rot.yaw_pitch_roll_to_matrix(ypr)
    back = rot.matrix_to_yaw_pitch_roll(R)
    assert np.all(np.isfinite(back))
    np.testing.assert_allclose(np.asarray(back)[:, 1], pitch, atol=1e-8)
    np.testing.assert_allclose(rot.yaw_pitch_roll_to_matrix(back), R, atol=1e-7)
    g = jax.grad(lambda m: jnp.sum(rot.matrix_to_yaw_pitch_roll(m)))(R)
    assert np.all(np.isfinite(g))


# ----------------------------------------------------------------------------- geodesic, slerp, resampling


@pytest.mark.parametrize("shape", SHAPES)
def test_geodesic_angle_matches_scipy(x64, shape):
    Ra, Rb = rand_rot(shape, seed=15), rand_rot(shape, seed=16)
    ang = rot.geodesic_angle(Ra, Rb)
    assert ang.shape == shape
    ref = (
        Rotation.from_matrix(Ra.reshape(-1, 3, 3)).inv()
        * Rotation.from_matrix(Rb.reshape(-1, 3, 3))
    ).magnitude()
    np.testing.assert_allclose(ang, ref.reshape(shape), atol=1e-13)


def test_geodesic_angle_small_and_half_turn(x64):
    R = rand_rot((16,), seed=17)
    for scale in [1e-12, 1e-7, 1e-3]:
        w = rand_rotvec((16,), seed=18) * scale
        np.testing.assert_allclose(
            rot.geodesic_angle(R, R @ rot.so3_exp(w)),
            np.linalg.norm(w, axis=-1),
            rtol=1e-6,
            atol=1e-16,
        )
    np.testing.assert_allclose(rot.geodesic_angle(R, R), 0.0, atol=1e-15)
    w = half_turns()
    np.testing.assert_allclose(
        rot.geodesic_angle(np.eye(3), rot.so3_exp(w)), np.pi, atol=1e-14
    )
    w = half_turns() / np.pi * (np.pi - 1e-7)
    np.testing.assert_allclose(
        rot.geodesic_angle(np.eye(3), rot.so3_exp(w)), np.pi - 1e-7, atol=1e-13
    )


def test_slerp_matrix(x64):
    rs = Rotation.random(2, random_state=19)
    R0, R1 = rs.as_matrix()
    ts = np.linspace(0.0, 1.0, 5)
    got = rot.slerp_matrix(R0[None], R1[None], ts)
    np.testing.assert_allclose(got, Slerp([0.0, 1.0], rs)(ts).as_matrix(), atol=1e-13)
    np.testing.assert_allclose(rot.slerp_matrix(R0, R1, 0.0), R0, atol=1e-14)
    np.testing.assert_allclose(rot.slerp_matrix(R0, R1, 1.0), R1, atol=1e-13)
    np.testing.assert_allclose(
        rot.geodesic_angle(R0, rot.slerp_matrix(R0, R1, 0.5)),
        0.5 * rot.geodesic_angle(R0, R1),
        atol=1e-13,
    )


@pytest.mark.parametrize(
    "T,src,dst",
    [(10, 30, 60), (10, 60, 30), (7, 60, 60), (31, 120, 60), (5, 25, 60), (1, 30, 60)],
)
def test_resample_shapes_and_constant_rate(x64, T, src, dst):
    omega = np.array([0.3, -1.1, 0.7])  # rad/s, constant: slerp is exact for it
    times = np.arange(T) / src
    R0 = rand_rot((4,), seed=20)
    R = np.asarray(rot.so3_exp(times[:, None] * omega[None, :]))[:, None] @ R0[None]
    out = rot.resample_rotations(R, src, dst)
    n = math.floor((T - 1) * dst / src + rotations_np.RESAMPLE_TOL) + 1
    assert out.shape == (n, 4, 3, 3)
    t_out = np.arange(n) / dst
    ref = np.asarray(rot.so3_exp(t_out[:, None] * omega[None, :]))[:, None] @ R0[None]
    np.testing.assert_allclose(out, ref, atol=1e-12)


def test_resample_identity_rate(x64):
    R = rand_rot((6, 2), seed=21)
    np.testing.assert_allclose(rot.resample_rotations(R, 60, 60), R, atol=1e-13)
    with pytest.raises(ValueError):
        rot.resample_rotations(R, 0, 60)


# ----------------------------------------------------------------------------- projection, error


@pytest.mark.parametrize("shape", SHAPES)
def test_project_to_so3(x64, shape):
    R = rand_rot(shape, seed=22)
    np.testing.assert_allclose(rot.project_to_so3(R), R, atol=1e-13)
    noisy = R + 1e-3 * np.random.default_rng(23).normal(size=R.shape)
    P = rot.project_to_so3(noisy)
    assert_rotation(P)
    assert np.all(np.asarray(rot.geodesic_angle(P, R)) < 1e-2)
    assert_rotation(rot.project_to_so3(-R))  # reflections map to rotations


def test_orthonormality_error(x64):
    R = rand_rot((5,), seed=24)
    assert np.all(np.asarray(rot.orthonormality_error(R)) < 1e-14)
    assert np.all(np.asarray(rot.orthonormality_error(-R)) >= rot.REFLECTION_PENALTY)
    np.testing.assert_allclose(
        rot.orthonormality_error(2.0 * R), 3.0 * np.sqrt(3.0), atol=1e-12
    )


# ----------------------------------------------------------------------------- gradients, transforms


@pytest.mark.slow
@pytest.mark.parametrize("scale", [0.0, 1e-7, 1.0, np.pi])
def test_gradients_finite(x64, scale):
    axis = np.array([0.48, -0.6, 0.64])
    w = axis * scale
    R = rot.so3_exp(w)
    target = rot.so3_exp(np.array([0.1, 0.2, -0.3]))
    assert _finite(jax.jacfwd(rot.so3_exp)(w)) and _finite(jax.jacrev(rot.so3_exp)(w))
    assert _finite(jax.jacrev(rot.so3_log)(R)) and _finite(jax.jacfwd(rot.so3_log)(R))
    assert _finite(jax.grad(lambda m: rot.geodesic_angle(m, np.eye(3)))(R))
    assert _finite(jax.grad(lambda m: rot.geodesic_angle(m, target))(R))
    assert _finite(jax.grad(lambda v: rot.geodesic_angle(rot.so3_exp(v), np.eye(3)))(w))
    assert _finite(jax.grad(lambda m: jnp.sum(rot.matrix_to_quat(m)))(R))
    if scale < 1.0:
        # d exp / dw at 0 is the skew generator: d R[2, 1] / dw_x = 1.
        np.testing.assert_allclose(
            jax.jacfwd(rot.so3_exp)(np.zeros(3))[2, 1], [1.0, 0.0, 0.0], atol=1e-12
        )


@pytest.mark.slow
@pytest.mark.parametrize("scale", [1e-7, 0.5, 2.0])
def test_gradients_numerical(x64, scale):
    w = np.array([0.48, -0.6, 0.64]) * scale
    check_grads(rot.so3_exp, (w,), order=1, modes=("fwd", "rev"), eps=1e-6)
    check_grads(
        lambda v: rot.so3_log(rot.so3_exp(v)),
        (w,),
        order=1,
        modes=("fwd", "rev"),
        eps=1e-6,
    )
    target = rot.so3_exp(np.array([0.1, 0.2, -0.3]))
    check_grads(
        lambda v: rot.geodesic_angle(rot.so3_exp(v), target),
        (w,),
        order=1,
        modes=("fwd", "rev"),
        eps=1e-6,
    )
    check_grads(
        lambda v: rot.matrix_to_quat(rot.so3_exp(v)),
        (w,),
        order=1,
        modes=("fwd", "rev"),
        eps=1e-6,
    )


@pytest.mark.slow
def test_jit_and_vmap_match_eager(x64):
    R = rand_rot((4, 3), seed=25)
    R2 = rand_rot((4, 3), seed=27)
    w = rand_rotvec((4, 3), seed=26)
    t = np.linspace(0.0, 1.0, 12).reshape(4, 3)
    q = np.asarray(rot.matrix_to_quat(R))
    for fn, args in [
        (rot.so3_exp, (w,)),
        (rot.so3_log, (R,)),
        (rot.matrix_to_quat, (R,)),
        (rot.quat_to_matrix, (q,)),
        (rot.matrix_to_yaw_pitch_roll, (R,)),
        (rot.project_to_so3, (R,)),
        (rot.geodesic_angle, (R, R2)),
        (rot.slerp_matrix, (R, R2, t)),
        (rot.quat_slerp, (q, q[::-1], t)),
    ]:
        eager = fn(*args)
        np.testing.assert_allclose(jax.jit(fn)(*args), eager, atol=1e-13)
        np.testing.assert_allclose(jax.vmap(fn)(*args), eager, atol=1e-13)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        rot.so3_log(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="4"):
        rot.quat_to_matrix(np.zeros((2, 3)))
    with pytest.raises(ValueError):
        rot.so3_exp(np.zeros((2, 4)))


# ----------------------------------------------------------------------------- host-side NumPy twin


def _np_inputs(seed=40):
    """Rotation vectors (N, 3): uniform random, near identity (1e-9 .. 1e-4 rad), near and at a half turn."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(14, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.array([1e-9, 1e-7, 1e-4, 0.3, 1.5, 3.0, np.pi - 1e-6, np.pi, np.pi - 1e-3, 2.0, 0.0, 1e-5, 2.9, 1.0])
    return np.concatenate([rand_rotvec((12,), seed=seed), axes * angles[:, None]])


def _same_quat(a, b):
    """Distance between quaternions up to the sign (q ~ -q), (...)."""
    return np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))


def _case(name):
    w = _np_inputs()
    R = np.asarray(rot.so3_exp(w))
    q = np.asarray(rot.matrix_to_quat(R))
    if name == "axis_angle_to_matrix":
        return rotations_np.axis_angle_to_matrix(w), rot.axis_angle_to_matrix(w)
    if name == "matrix_to_quat":
        return _same_quat(rotations_np.matrix_to_quat(R), rot.matrix_to_quat(R)), 0.0
    if name == "quat_to_matrix":  # not unit norm: both normalise
        s = np.linspace(0.5, 2.0, len(q))[:, None]
        return rotations_np.quat_to_matrix(s * q), rot.quat_to_matrix(s * q)
    if name == "quat_slerp":  # relative angles up to pi - 1e-3 (at exactly pi the short path is ambiguous)
        rel = np.asarray(rot.matrix_to_quat(rot.so3_exp(_np_inputs(seed=41) * (1 - 1e-3 / np.pi))))
        q1 = np.asarray(rot.quat_mul(q, rel))
        t = np.linspace(0.0, 1.0, len(q))
        return _same_quat(rotations_np.quat_slerp(q, q1, t), rot.quat_slerp(q, q1, t)), 0.0
    if name == "project_to_so3":
        M = R + 0.05 * np.random.default_rng(42).normal(size=R.shape)
        return rotations_np.project_to_so3(M), rot.project_to_so3(M)
    if name == "axis_rotation":
        a = w[:, 0] * 3.0
        return (np.stack([rotations_np.axis_rotation(a, k) for k in range(3)]),
                np.stack([rot.rot_x(a), rot.rot_y(a), rot.rot_z(a)]))
    if name == "euler_to_matrix":  # BVH's intrinsic "ZYX" is yaw-pitch-roll
        return rotations_np.euler_to_matrix(w, "ZYX"), rot.yaw_pitch_roll_to_matrix(w)
    if name == "matrix_to_euler":
        return rotations_np.matrix_to_euler(R[:12], "ZYX"), rot.matrix_to_yaw_pitch_roll(R[:12])
    if name == "resample":  # quaternion slerp on the host == matrix slerp in JAX, same frames
        Rt = np.asarray(rot.so3_exp(np.cumsum(0.4 * w.reshape(-1, 2, 3), axis=0)))  # (13, 2, 3, 3)
        out = []
        for src, dst in ((30.0, 60.0), (120.0, 60.0), (100.0, 60.0), (59.94, 60.0), (60.0, 60.0)):
            host = rotations_np.quat_to_matrix(rotations_np.resample_quats(rotations_np.matrix_to_quat(Rt), src, dst))
            out.append((host, np.asarray(rot.resample_rotations(Rt, src, dst))))
        assert [a.shape[0] for a, _ in out] == [25, 7, 8, 13, 13]
        return np.concatenate([a for a, _ in out]), np.concatenate([b for _, b in out])
    raise KeyError(name)


@pytest.mark.parametrize("name", ["axis_angle_to_matrix", "matrix_to_quat", "quat_to_matrix", "quat_slerp",
                                  "project_to_so3", "axis_rotation", "euler_to_matrix", "matrix_to_euler",
                                  "resample"])
def test_rotations_np_matches_jax(x64, name):
    """`rotations_np` (host, NumPy) and `rotations` (JAX) agree in float64 on random, near-identity, near-pi input."""
    ours, ref = _case(name)
    assert np.asarray(ours).dtype == np.float64
    np.testing.assert_allclose(ours, np.broadcast_to(ref, np.shape(ours)), atol=1e-9)
