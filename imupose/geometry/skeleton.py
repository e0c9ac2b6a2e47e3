"""The SMPL-24 skeleton: forward kinematics and left-right mirroring, with the static layout of `core.smpl`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# The static layout lives in core.smpl (NumPy only); re-exported here beside the kinematics.
from imupose.core.smpl import (  # noqa: F401
    JOINT_GROUPS,
    JOINT_INDEX,
    JOINT_NAMES,
    NUM_JOINTS,
    NUM_PREDICTED,
    NUM_SENSORS,
    OFFSETS,
    PARENTS,
    PREDICTED_JOINTS,
    ROOT_SENSOR,
    SENSOR_JOINTS,
    SENSOR_NAMES,
)

_MIRROR_PAIRS = ((1, 2), (4, 5), (7, 8), (10, 11), (13, 14), (16, 17), (18, 19), (20, 21), (22, 23))


def _mirror_perm() -> tuple[int, ...]:
    perm = list(range(NUM_JOINTS))
    for a, b in _MIRROR_PAIRS:
        perm[a], perm[b] = b, a
    return tuple(perm)


MIRROR_PERM = _mirror_perm()
# Reflection about the YZ plane (x -> -x); M R M flips the sign of entries (0,1),(0,2),(1,0),(2,0).
_MIRROR_DIAG = np.array([-1.0, 1.0, 1.0], dtype=np.float32)
_MIRROR_SIGNS = np.outer(_MIRROR_DIAG, _MIRROR_DIAG)


def group_positions() -> dict[str, tuple[int, ...]]:
    """Positions of each MPJAE group's joints within `PREDICTED_JOINTS` (0..14).

    Returns:
      {"distal": (11, 12, 0, 1), "tracking": (3, 4, 13, 14, 10), "other": (2, 5, 6, 7, 8, 9)}.
    """
    pos = {j: i for i, j in enumerate(PREDICTED_JOINTS)}
    return {name: tuple(pos[j] for j in joints) for name, joints in JOINT_GROUPS.items()}


def forward_kinematics(
    local_rot: jax.Array,
    offsets=OFFSETS,
    parents: tuple[int, ...] = PARENTS,
    root_pos: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Global joint orientations and positions from local rotations.

    The loop over joints is Python, unrolled at trace time (24 joints); `parents` must be a
    static tuple in topological order.

    Args:
      local_rot: (..., J, 3, 3) local rotations R_parent_joint; joint 0 is R_world_root.
      offsets: (J, 3) rest offsets in metres; row 0 is the root's rest position.
      parents: length-J tuple of parent indices, root = -1.
      root_pos: (..., 3) root translation added to the root's rest position (SMPL `trans`
        semantics: the pelvis sits at offsets[0] + root_pos), or None for zero.

    Returns:
      global_rot (..., J, 3, 3) R_world_joint and global_pos (..., J, 3) in metres.
    """
    num = len(parents)
    if local_rot.shape[-3:] != (num, 3, 3):
        raise ValueError(f"local_rot must be (..., {num}, 3, 3), got {local_rot.shape}")
    dtype = local_rot.dtype
    off = jnp.asarray(offsets, dtype=dtype)
    if off.shape != (num, 3):
        raise ValueError(f"offsets must be ({num}, 3), got {off.shape}")
    batch = local_rot.shape[:-3]
    root = jnp.broadcast_to(off[0], batch + (3,))
    if root_pos is not None:
        root = root + jnp.asarray(root_pos, dtype=dtype)
    rots, poss = [], []
    for j, p in enumerate(parents):
        if p < 0:
            rots.append(local_rot[..., j, :, :])
            poss.append(root)
        else:
            rots.append(jnp.einsum("...ij,...jk->...ik", rots[p], local_rot[..., j, :, :]))
            poss.append(poss[p] + jnp.einsum("...ij,j->...i", rots[p], off[j]))
    return jnp.stack(rots, axis=-3), jnp.stack(poss, axis=-2)


def rest_positions(offsets=OFFSETS, parents: tuple[int, ...] = PARENTS) -> np.ndarray:
    """(J, 3) float32 rest-pose joint positions (identity rotations), NumPy."""
    pos = np.zeros((len(parents), 3), np.float64)
    for j, p in enumerate(parents):
        pos[j] = offsets[j] if p < 0 else pos[p] + offsets[j]
    return pos.astype(np.float32)


def mirror_local_rotations(local_rot: jax.Array) -> jax.Array:
    """Left-right mirror of a motion about the world YZ plane (x -> -x).

    With M = diag(-1, 1, 1), every joint becomes R'_j = M R_{perm(j)} M, where perm swaps left
    and right joints (`MIRROR_PERM`); the root orientation is mirrored the same way. Mirroring
    twice is the identity. The SMPL offsets are only nearly symmetric, so positions of a
    mirrored motion match the mirror images to within a few millimetres.

    Args:
      local_rot: (..., 24, 3, 3) local rotations.

    Returns:
      (..., 24, 3, 3) mirrored local rotations.
    """
    if local_rot.shape[-3:] != (NUM_JOINTS, 3, 3):
        raise ValueError(f"local_rot must be (..., 24, 3, 3), got {local_rot.shape}")
    swapped = jnp.take(local_rot, jnp.asarray(MIRROR_PERM), axis=-3)
    signs = jnp.asarray(_MIRROR_SIGNS, dtype=local_rot.dtype)
    return swapped * jnp.broadcast_to(signs, swapped.shape)


def mirror_translation(trans: jax.Array) -> jax.Array:
    """(..., 3) root translation mirrored with the motion (x -> -x).

    Exact for the pelvis path up to the template's 2 mm pelvis offset in x (J_0 x = -1.8 mm).
    """
    trans = jnp.asarray(trans)
    return trans * jnp.broadcast_to(jnp.asarray(_MIRROR_DIAG, dtype=trans.dtype), trans.shape)


def observed_joints(present) -> np.ndarray:
    """(15,) bool over `PREDICTED_JOINTS`: True where a present sensor constrains the joint.

    A joint is observed when the pelvis (root) sensor is present and some present sensor sits on the joint's
    own segment or below it in the tree (`SENSOR_JOINTS`); e.g. without the left lower-leg sensor the left hip
    and knee are unobserved, without both forearm sensors and the head sensor the spine too. Without the pelvis
    sensor nothing is observed (every input is relative to it).

    Args:
      present: (6,) bool in `SENSOR_NAMES` order.
    """
    present = np.asarray(present, bool).reshape(len(SENSOR_NAMES))
    if not present[ROOT_SENSOR]:
        return np.zeros(NUM_PREDICTED, bool)
    below = {j: set() for j in range(len(PARENTS))}
    for s, j in enumerate(SENSOR_JOINTS):
        if present[s]:
            while j >= 0:
                below[j].add(s)
                j = PARENTS[j]
    return np.array([bool(below[j]) for j in PREDICTED_JOINTS])
