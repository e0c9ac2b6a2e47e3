"""The SMPL-24 skeleton as static metadata, forward kinematics and left-right mirroring."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)  # fmt: skip
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}

# Topological order (every parent index is smaller than its child's); root = -1.
PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

# Rest-pose offsets of the neutral SMPL template (beta = 0) in metres, SMPL frame (Y up, body
# facing +Z, body's left = +X). Row 0 is the absolute rest position of the pelvis joint J_0;
# row j > 0 is J_j - J_parent(j). Source: the joint regressor applied to the neutral template,
# as tabulated in `smpl_offsets` of Stanford-TML/EDGE `vis.py` (the same numbers appear as
# absolute joint positions in other public SMPL tools; J_0 = (-0.00179506, -0.22333345,
# 0.02821913) is the well-known neutral pelvis). The template is not exactly left-right symmetric.
OFFSETS = np.array(
    [
        [-0.00179506, -0.22333345, 0.02821913],  # pelvis (absolute J_0)
        [0.06951974, -0.09140623, -0.00681534],  # left_hip
        [-0.06767048, -0.09052168, -0.00431982],  # right_hip
        [-0.00253286, 0.10896323, -0.02669631],  # spine1
        [0.03427655, -0.37519860, -0.00449580],  # left_knee
        [-0.03829005, -0.38256901, -0.00885003],  # right_knee
        [0.00548703, 0.13518043, 0.00109247],  # spine2
        [-0.01359570, -0.39796036, -0.04369333],  # left_ankle
        [0.01577377, -0.39841465, -0.04231180],  # right_ankle
        [0.00145700, 0.05292223, 0.02542457],  # spine3
        [0.02635814, -0.05579088, 0.11928840],  # left_foot
        [-0.02537175, -0.04814396, 0.12334795],  # right_foot
        [-0.00277839, 0.21387036, -0.04285703],  # neck
        [0.07884474, 0.12174930, -0.03408961],  # left_collar
        [-0.08175919, 0.11883283, -0.03861529],  # right_collar
        [0.00515184, 0.06496961, 0.05134897],  # head
        [0.09097693, 0.03046890, -0.00886815],  # left_shoulder
        [-0.09601238, 0.03255117, -0.00914307],  # right_shoulder
        [0.25961225, -0.01277206, -0.02745644],  # left_elbow
        [-0.25374196, -0.01332922, -0.02140098],  # right_elbow
        [0.24923363, 0.00898603, -0.00117092],  # left_wrist
        [-0.25529808, 0.00777229, -0.00555919],  # right_wrist
        [0.08404218, -0.00816154, -0.01494537],  # left_hand
        [-0.08462193, -0.00611726, -0.01031508],  # right_hand
    ],
    dtype=np.float32,
)
OFFSETS.setflags(write=False)

# The 15 joints the model predicts (paper, "Output"); the other 9 are identity.
PREDICTED_JOINTS = (1, 2, 3, 4, 5, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19)
NUM_PREDICTED = len(PREDICTED_JOINTS)
# MPJAE groups as SMPL indices.
JOINT_GROUPS = {
    "distal": (16, 17, 1, 2),  # shoulders, hips
    "tracking": (4, 5, 18, 19, 15),  # knees, elbows, head
    "other": (3, 6, 9, 12, 13, 14),  # spine, neck, collars
}

# Virtual sensors: the segment each sensor rides on, named after the body part.
SENSOR_JOINTS = (18, 19, 4, 5, 15, 0)
SENSOR_NAMES = (
    "left_forearm", "right_forearm", "left_lower_leg", "right_lower_leg", "head", "pelvis",
)  # fmt: skip
ROOT_SENSOR = 5  # index of the pelvis sensor within SENSOR_JOINTS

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
