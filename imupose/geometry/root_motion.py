"""Root (pelvis) translation from a pose sequence alone, without learning (TransPose's first branch).

The supporting foot, the one that is lower and slower relative to the pelvis, is held still on the
ground and the pelvis moves with the leg: each frame the pelvis travels by minus the support foot's
horizontal displacement relative to the pelvis. The support hands over to the other foot when that one
becomes lower-and-slower by a margin (hysteresis). While the person stands (both feet down and still relative
to each other) the pelvis is held still. The height keeps the lowest foot point on the floor
(y = 0), so flight phases of a run are flattened to ground contact.

The distances are those of the skeleton the rotations are put on (the neutral SMPL template unless
`offsets` says otherwise): a person with shorter legs travels proportionally less per step.
"""

from __future__ import annotations

import numpy as np

from imupose.geometry import skeleton

# Contact points per leg: (ankle, toe) joints of the left and the right leg (SMPL indices).
FOOT_POINTS = ((7, 10), (8, 11))
# Support score = height (m) + SPEED_WEIGHT * horizontal speed (m/s) relative to the pelvis: a foot
# that moves at 1 m/s counts as 3 cm higher. The other foot takes over the support only when its score
# is HANDOVER_MARGIN (m) lower. Both picked on the val split of the ds2 bank's walks and runs
# (`experiments/root_motion.py`; a larger speed weight hands over too early in walks, a smaller margin flickers).
SPEED_WEIGHT = 0.03
HANDOVER_MARGIN = 0.03
# Standing: both feet on the floor (their lower points within STAND_HEIGHT_M of each other) and still relative to
# each other (the horizontal speed of one foot relative to the other, averaged over STAND_WINDOW_S, under
# STAND_SPEED_MPS) for at least STAND_MIN_S. The pelvis is then held still: otherwise the pose's jitter, fed
# through the support foot, walks a standing person around (the TransPose recording: 6.3 m of path for 0.30 m
# net over its first 16 s, 1.1 m with this). In a walk one foot swings past the other at about twice the walking
# speed: on the paper6 poses of 16 val walks and runs of the both-sets bank no frame counts as standing below
# 1.2 m/s (0.5 keeps a 2x margin), on 12 val wave / raise-up clips (standing) every frame does at 0.3-1.2
# (`tests/test_root_motion.py`; the drift of `experiments/root_motion.py` is unchanged).
STAND_HEIGHT_M = 0.06
STAND_SPEED_MPS = 0.5
STAND_WINDOW_S = 0.5
STAND_MIN_S = 0.3


def joint_positions(rot, offsets=skeleton.OFFSETS, parents=skeleton.PARENTS) -> np.ndarray:
    """(T, J, 3) float64 joint positions (metres) with the pelvis at the origin, NumPy FK.

    Args:
      rot: (T, J, 3, 3) local rotations; joint 0 is R_world_pelvis (so the positions are world-oriented).
    """
    rot = np.asarray(rot, np.float64)
    off = np.asarray(offsets, np.float64)
    G = np.empty_like(rot)
    P = np.zeros(rot.shape[:2] + (3,))
    for j, p in enumerate(parents):
        if p < 0:
            G[:, j] = rot[:, j]
        else:
            G[:, j] = G[:, p] @ rot[:, j]
            P[:, j] = P[:, p] + G[:, p] @ off[j]
    return P


def support_foot(rel: np.ndarray, fps: float) -> np.ndarray:
    """(T,) int support leg per frame (0 = left, 1 = right) from (T, J, 3) pelvis-relative positions."""
    pts = np.stack([rel[:, list(leg)] for leg in FOOT_POINTS], 1)  # (T, 2 legs, 2 points, 3)
    low = np.argmin(pts[..., 1], axis=2)  # (T, 2) the lower point of each leg
    p = np.take_along_axis(pts, low[..., None, None], axis=2)[:, :, 0]  # (T, 2, 3)
    vel = np.zeros_like(p)
    if len(p) > 1:
        vel[1:] = (p[1:] - p[:-1]) * fps
        vel[0] = vel[1]
    score = p[..., 1] + SPEED_WEIGHT * np.linalg.norm(vel[..., [0, 2]], axis=-1)  # (T, 2)
    sup = np.empty(len(p), np.int64)
    cur = int(np.argmin(score[0])) if len(p) else 0
    for t in range(len(p)):
        other = 1 - cur
        if score[t, other] < score[t, cur] - HANDOVER_MARGIN:
            cur = other
        sup[t] = cur
    return sup


def _lower_points(rel: np.ndarray) -> np.ndarray:
    """(T, 2, 3) the lower contact point (ankle or toe) of each leg, from (T, J, 3) pelvis-relative positions."""
    pts = np.stack([rel[:, list(leg)] for leg in FOOT_POINTS], 1)  # (T, 2 legs, 2 points, 3)
    low = np.argmin(pts[..., 1], axis=2)
    return np.take_along_axis(pts, low[..., None, None], axis=2)[:, :, 0]


def standing(rel: np.ndarray, fps: float) -> np.ndarray:
    """(T,) bool: frames where the person stands (both feet down and still relative to each other, see
    STAND_*), from (T, J, 3) pelvis-relative joint positions."""
    p = _lower_points(rel)
    T = len(p)
    if T < 2:
        return np.zeros(T, bool)
    d = p[:, 0] - p[:, 1]  # one foot relative to the other: the pelvis' own sway and turning cancel out
    h = max(int(round(STAND_WINDOW_S * fps / 2)), 1)
    a, b = np.clip(np.arange(T) - h, 0, T - 1), np.clip(np.arange(T) + h, 0, T - 1)
    speed = np.linalg.norm((d[b] - d[a])[:, [0, 2]], axis=-1) * fps / np.maximum(b - a, 1)
    still = (speed < STAND_SPEED_MPS) & (np.abs(d[:, 1]) < STAND_HEIGHT_M)
    out = np.zeros(T, bool)
    need = max(int(round(STAND_MIN_S * fps)), 1)
    t = 0
    while t < T:  # runs of `still` frames at least `need` long
        if still[t]:
            u = t
            while u < T and still[u]:
                u += 1
            if u - t >= need:
                out[t:u] = True
            t = u
        else:
            t += 1
    return out


def root_translation(rot, fps: float, *, offsets=skeleton.OFFSETS, hold_standing: bool = True) -> np.ndarray:
    """(T, 3) float32 SMPL `trans` (metres, Y up) that walks the pose over a floor at y = 0.

    The pelvis sits at offsets[0] + trans (SMPL semantics, as `skeleton.forward_kinematics`). Frame 0
    starts above the world origin (trans x = z = 0 there); every frame the lowest foot point (ankle or
    toe) is at height 0.

    Args:
      rot: (T, 24, 3, 3) local rotations, joint 0 the global pelvis orientation R_world_pelvis (a
        heading is needed: with an identity root every step goes the same way).
      fps: frame rate (Hz), for the foot speeds.
      offsets: (24, 3) skeleton offsets in metres (default: the neutral SMPL template).
      hold_standing: hold the pelvis still (horizontally) on the frames `standing` finds.
    """
    rot = np.asarray(rot, np.float64)
    if rot.ndim != 4 or rot.shape[1:] != (24, 3, 3):
        raise ValueError(f"rot must be (T, 24, 3, 3), got {rot.shape}")
    T = rot.shape[0]
    rel = joint_positions(rot, offsets)
    sup = support_foot(rel, fps)
    still = standing(rel, fps) if hold_standing else np.zeros(T, bool)
    pelvis = np.zeros((T, 3))
    for t in range(1, T):
        if still[t]:
            pelvis[t, [0, 2]] = pelvis[t - 1, [0, 2]]
            continue
        leg = FOOT_POINTS[sup[t]]
        k = leg[int(np.argmin(rel[t, list(leg), 1]))]
        step = rel[t - 1, k] - rel[t, k]  # the support point stays put: the pelvis moves the other way
        pelvis[t, [0, 2]] = pelvis[t - 1, [0, 2]] + step[[0, 2]]
    feet = [j for leg in FOOT_POINTS for j in leg]
    pelvis[:, 1] = -rel[:, feet, 1].min(axis=1)
    off0 = np.asarray(offsets, np.float64)[0]
    trans = pelvis - np.array([0.0, off0[1], 0.0])
    return trans.astype(np.float32)


def floor_height(rot, trans=None, *, offsets=skeleton.OFFSETS) -> float:
    """Height (m) of the lowest foot point at frame 0 of a motion placed by `trans` ((T, 3) or None)."""
    rel = joint_positions(np.asarray(rot)[:1], offsets)[0]
    pelvis_y = float(np.asarray(offsets)[0, 1]) + (0.0 if trans is None else float(np.asarray(trans)[0, 1]))
    return pelvis_y + float(min(rel[j, 1] for leg in FOOT_POINTS for j in leg))
