"""Sensor-orientation input encodings (paper6, zhou6, pitchroll3, rotmat9), eq. 1 and angular rates."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from imupose.core.configs import ENCODING_DIMS
from imupose.core.smpl import ROOT_SENSOR  # sensor order: forearms, lower legs, head, pelvis (root, last)
from imupose.geometry import rotations
from imupose.geometry.rotations import (
    _as_float,
    _check_trailing,
    _matmul,
    _safe_atan2,
    _safe_norm,
    _safe_normalize,
)

Array = jax.Array

__all__ = [
    "ENCODING_DIMS",
    "ROOT_SENSOR",
    "Z_UP_FROM_Y_UP",
    "angular_rate",
    "decode",
    "encode",
    "root_relative",
    "to_z_up",
]

# Change of basis from SMPL's Y-up frame to a Z-up frame: (x, y, z) -> (x, -z, y), a rotation
# of +90 deg about x. The paper's index formulas (eq. 3, pitchroll3 = row 3, the paper6
# degenerate case) assume z vertical; see docs/interpretation.md.
Z_UP_FROM_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])



def _check_kind(kind: str) -> None:
    if kind not in ENCODING_DIMS:
        raise ValueError(
            f"unknown encoding kind {kind!r}; expected one of {sorted(ENCODING_DIMS)}"
        )


def _cross(a: Array, b: Array) -> Array:
    return jnp.cross(a, b, axis=-1)


def _dot(a: Array, b: Array) -> Array:
    return jnp.sum(a * b, axis=-1)


def _columns(c1: Array, c2: Array, c3: Array) -> Array:
    return jnp.stack([c1, c2, c3], axis=-1)


def _unit_or(v: Array, default: Array) -> Array:
    """Normalise v; where v == 0 use `default` (a unit vector of the same shape)."""
    n = _safe_norm(v)
    return jnp.where((n > 0)[..., None], _safe_normalize(v), default)


def _basis_vec(i: int, like: Array) -> Array:
    return jnp.broadcast_to(jnp.eye(3, dtype=like.dtype)[i], like.shape)


@jax.jit
def to_z_up(R) -> Array:
    """Express rotations in the Z-up frame: C R C^T with C = `Z_UP_FROM_Y_UP`.

    Both the target and the source frame of R are relabelled (x, y, z) -> (x, -z, y),
    so the world's vertical (Y in SMPL) becomes the third axis and row 3 of the result
    is the vertical axis seen in the body frame.

    Args:
      R: (..., 3, 3) rotations in the Y-up convention.

    Returns:
      (..., 3, 3) the same rotations in the Z-up convention.
    """
    R = _as_float(R)
    _check_trailing(R, (3, 3), "to_z_up", "matrices")
    C = jnp.broadcast_to(jnp.asarray(Z_UP_FROM_Y_UP, dtype=R.dtype), R.shape)
    return jnp.einsum("...ij,...jk,...lk->...il", C, R, C)


@functools.partial(jax.jit, static_argnames="kind")
def encode(R, kind: str) -> Array:
    """Encode rotation matrices as network inputs/outputs.

    Kinds (entries r_ij are 1-based row i, column j; z is vertical, so apply
    `to_z_up` first for Y-up data):

    - ``paper6``: [r11, r21, r31, r32, r33, r12] (column 1, then row 3 without
      r31, then r12). Butt et al. 2021, sec. "Input".
    - ``zhou6``: the first two COLUMNS, column-major: [r11, r21, r31, r12, r22, r32]
      (Zhou et al. 2019).
    - ``pitchroll3``: row 3 [r31, r32, r33]: the vertical axis seen in the body
      frame (pitch and roll only, no yaw).
    - ``rotmat9``: all nine entries, row-major.

    Args:
      R: (..., 3, 3) rotation matrices.
      kind: one of `ENCODING_DIMS`.

    Returns:
      (..., d) with d = ENCODING_DIMS[kind].
    """
    _check_kind(kind)
    R = _as_float(R)
    _check_trailing(R, (3, 3), f"encode({kind!r})", "matrices")
    if kind == "paper6":
        return jnp.stack(
            [
                R[..., 0, 0],
                R[..., 1, 0],
                R[..., 2, 0],
                R[..., 2, 1],
                R[..., 2, 2],
                R[..., 0, 1],
            ],
            axis=-1,
        )
    if kind == "zhou6":
        return jnp.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)
    if kind == "pitchroll3":
        return R[..., 2, :]
    return R.reshape(R.shape[:-2] + (9,))


@functools.partial(jax.jit, static_argnames="kind")
def decode(x, kind: str) -> Array:
    """Decode encodings back to rotation matrices (always exactly orthonormal, det +1).

    - ``paper6``: see `_decode_paper6` (singularity-free, plane orthogonal to column 1).
    - ``zhou6``: Gram-Schmidt on the two columns, column 3 = c1 x c2.
    - ``pitchroll3``: the yaw = 0 rotation Ry(pitch) Rx(roll) whose row 3 is the
      (normalised) input, pitch and roll from eq. 3.
    - ``rotmat9``: `rotations.project_to_so3` of the row-major 3x3.

    Args:
      x: (..., d) encodings, d = ENCODING_DIMS[kind] (need not be exact).
      kind: one of `ENCODING_DIMS`.

    Returns:
      (..., 3, 3) rotation matrices.

    References:
      Butt et al. 2021 (paper6, eq. 9, pitchroll3, eq. 3); Zhou et al. 2019 (zhou6).
    """
    _check_kind(kind)
    x = _as_float(x)
    _check_trailing(x, (ENCODING_DIMS[kind],), f"decode({kind!r})", "encodings")
    if kind == "paper6":
        return _decode_paper6(x)
    if kind == "zhou6":
        return _decode_zhou6(x)
    if kind == "pitchroll3":
        return _decode_pitchroll3(x)
    return rotations.project_to_so3(x.reshape(x.shape[:-1] + (3, 3)))


def _decode_zhou6(x: Array) -> Array:
    a1, a2 = x[..., :3], x[..., 3:]
    c1 = _unit_or(a1, _basis_vec(0, a1))
    c2 = _unit_or(a2 - _dot(c1, a2)[..., None] * c1, _any_perpendicular(c1))
    return _columns(c1, c2, _cross(c1, c2))


def _any_perpendicular(c: Array) -> Array:
    """A unit vector perpendicular to unit c (used only as a fallback)."""
    ex, ey = _basis_vec(0, c), _basis_vec(1, c)
    use_y = jnp.abs(c[..., 0:1]) > 0.9
    return _unit_or(_cross(c, jnp.where(use_y, ey, ex)), _basis_vec(2, c))


def _decode_pitchroll3(x: Array) -> Array:
    g = _unit_or(x, _basis_vec(2, x))
    pitch = _safe_atan2(-g[..., 0], _safe_norm(g[..., 1:]))
    roll = _safe_atan2(g[..., 1], g[..., 2])
    ypr = jnp.stack([jnp.zeros_like(pitch), pitch, roll], axis=-1)
    return rotations.yaw_pitch_roll_to_matrix(ypr)


# Scale of the r12-based estimate q in the paper6 blend (see `_decode_paper6`).
_FALLBACK_WEIGHT = 1e-3


def _decode_paper6(x: Array) -> Array:
    """paper6 [r11, r21, r31, r32, r33, r12] -> rotation, without dividing by r11 or r21.

    Column 1 is c1 = normalize(r11, r21, r31). Columns 2 and 3 lie in the plane
    orthogonal to c1, which has the orthonormal basis u = (e_z - r31 c1) / h,
    v = c1 x u = (c1 x e_z) / h, h = sqrt(1 - r31^2). Writing
    c2 = cos(a) u + sin(a) v and c3 = c1 x c2 = cos(a) v - sin(a) u gives
    c2_z = h cos(a) = r32 and c3_z = -h sin(a) = r33, so (up to the positive
    factor h^2) the in-plane direction is

        p = r32 (e_z - r31 c1) - r33 (c1 x e_z),    c2 = p / |p|,

    with 1 - r31^2 evaluated as r11^2 + r21^2 (no cancellation near c1 = +-e_z).
    |p| = h sqrt(r32^2 + r33^2) vanishes only in the degenerate case c1 = (0, 0, +-1),
    where r32 = r33 = 0 and the in-plane angle is free. There r12 resolves it: in the
    basis u' = normalize(e_x - r11 c1), v' = c1 x u' of the same plane,
    c2 = cos(b) u' + sin(b) v' with cos(b) = r12 / |e_x - r11 c1|. The sign of sin(b)
    is taken from p . v' where that exceeds its rounding noise (8 eps h, h = |c1 x e_z|);
    otherwise (the degenerate case up to rounding) the rule is **r22 >= 0**: sin(b) gets
    the sign of v'_y, and at c1 = (0, 0, s) v' = s e_y, so r22 = |sin(b)|.

    Blend: c2 = normalize(p + lam q), q the r12-based unit estimate,
    lam = 1e-3 r31^2 (|sin b| + eps). For consistent input q is parallel to p (same
    column), so the blend is exact; it only decides where |p| ~ 0, i.e. near the
    degenerate case, where q takes over smoothly. With rounding error d in the entries,
    p's direction is off by ~d / |p| and q's by ~d / |sin b| (r12 ~ +-1 pins sin(b) only
    to ~sqrt(d)), hence the |sin b| factor; r31^2 switches q off where its basis u'
    degenerates (c1 = +-e_x); eps keeps lam > 0 at the exact degenerate case.
    Column 2 is re-orthogonalised against c1 and c3 = c1 x c2, so the output is always
    exactly orthonormal with det +1 and finite (also its gradients, via the NaN shims).

    References:
      Butt et al. 2021, sec. "Input" and eq. 9 (eq. 9d printed "= c32" must be "= r12").
    """
    a, r32, r33, r12 = x[..., :3], x[..., 3], x[..., 4], x[..., 5]
    ex = _basis_vec(0, a)
    c1 = _unit_or(a, ex)
    r11, r21, r31 = c1[..., 0], c1[..., 1], c1[..., 2]
    ez_perp = jnp.stack(
        [-r31 * r11, -r31 * r21, r11 * r11 + r21 * r21], axis=-1
    )  # e_z - r31 c1
    c1_x_ez = jnp.stack([r21, -r11, jnp.zeros_like(r11)], axis=-1)
    p = r32[..., None] * ez_perp - r33[..., None] * c1_x_ez

    ex_perp = ex - r11[..., None] * c1
    hx = _safe_norm(ex_perp)
    u2 = _unit_or(ex_perp, _any_perpendicular(c1))
    v2 = _cross(c1, u2)
    cos_b = jnp.clip(r12 / jnp.where(hx > 0, hx, 1.0), -1.0, 1.0)
    sin2 = 1.0 - cos_b * cos_b
    # Shim to avoid NaNs in jnp.where branches: sqrt'(0) where |r12| = 1.
    sin_b = jnp.where(sin2 > 0, jnp.sqrt(jnp.where(sin2 > 0, sin2, 1.0)), 0.0)
    pv = _dot(p, v2)
    rule = jnp.where(v2[..., 1] < 0, -1.0, 1.0)
    # p . v' ~ h^2 sin(b) carries rounding noise ~ eps * h (h = |c1 x e_z|); below that
    # its sign is noise, so the documented rule decides instead.
    h = _safe_norm(c1_x_ez)
    informative = jnp.abs(pv) > 8.0 * float(jnp.finfo(x.dtype).eps) * h
    sign = jnp.where(informative, jnp.sign(pv), rule)
    q = cos_b[..., None] * u2 + (sign * sin_b)[..., None] * v2

    lam = _FALLBACK_WEIGHT * r31 * r31 * (sin_b + float(jnp.finfo(x.dtype).eps))
    c2 = p + lam[..., None] * q
    c2 = c2 - _dot(c2, c1)[..., None] * c1
    c2 = _unit_or(c2, _any_perpendicular(c1))
    return _columns(c1, c2, _cross(c1, c2))


@jax.jit
def root_relative(R_w_s) -> Array:
    """Eq. 1: orientations of the five non-root sensors in the root (pelvis) sensor frame.

    R_root_si = R_w_root^T R_w_si, with the root the last sensor (index 5). The result
    is invariant to any rotation applied to the whole body (left-multiplying all six).

    Args:
      R_w_s: (..., 6, 3, 3) sensor-to-world rotations, order left forearm, right forearm,
        left lower leg, right lower leg, head, pelvis.

    Returns:
      (..., 5, 3, 3) R_root_si, same sensor order without the pelvis.

    References:
      Butt et al. 2021, eq. 1.
    """
    R = _as_float(R_w_s)
    _check_trailing(R, (6, 3, 3), "root_relative", "six sensor orientations")
    return jnp.einsum(
        "...ji,...sjk->...sik", R[..., ROOT_SENSOR, :, :], R[..., :ROOT_SENSOR, :, :]
    )


def angular_rate(R, fps: float) -> Array:
    """Angular velocity (rad/s) from consecutive orientations.

    omega_t = so3_log(R_{t+1} R_t^T) * fps: the increment is left-multiplied, so omega
    is expressed in the frame R maps INTO (the world for R_w_s; the root frame for
    root-relative R_root_s, i.e. the sensor's rate relative to the root, in root
    coordinates). The last frame repeats the previous value; a single frame gives zeros.

    Args:
      R: (T, ..., 3, 3) rotations, time axis first.
      fps: frame rate in Hz.

    Returns:
      (T, ..., 3) angular rates in rad/s.

    References:
      Butt et al. 2021, "pitchroll3+rate" input.
    """
    R = _as_float(R)
    _check_trailing(R, (3, 3), "angular_rate", "matrices")
    if R.ndim < 3:
        raise ValueError(f"angular_rate: expected (T, ..., 3, 3), got {tuple(R.shape)}")
    if R.shape[0] < 2:
        return jnp.zeros(R.shape[:-1], dtype=R.dtype)
    return _angular_rate(R, jnp.asarray(fps, dtype=R.dtype))


@jax.jit
def _angular_rate(R: Array, fps: Array) -> Array:
    delta = _matmul(R[1:], jnp.swapaxes(R[:-1], -1, -2))
    omega = rotations.so3_log(delta) * fps
    return jnp.concatenate([omega, omega[-1:]], axis=0)
