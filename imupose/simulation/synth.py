"""Procedural SMPL-24 motion: walking, turning, waving, arm raises and random blends."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from imupose.core import errors
from imupose.geometry import rotations, skeleton
from imupose.io.motion import Motion

KINDS = ("walk", "wave", "turn", "raise", "mixed")
_BASE_KINDS = ("walk", "wave", "turn", "raise", "idle")

# Joint indices used below.
_L_HIP, _R_HIP, _SPINE1, _L_KNEE, _R_KNEE, _SPINE2 = 1, 2, 3, 4, 5, 6
_L_ANKLE, _R_ANKLE, _SPINE3, _NECK, _L_COLLAR, _R_COLLAR, _HEAD = 7, 8, 9, 12, 13, 14, 15
_L_SHOULDER, _R_SHOULDER, _L_ELBOW, _R_ELBOW, _L_WRIST, _R_WRIST = 16, 17, 18, 19, 20, 21
_FEET = (7, 8, 10, 11)
_LEG_LENGTH = 0.85  # metres, hip to sole of the neutral template
# Jitted once per sequence length: eager FK dominates the cost of `generate_set` otherwise.
_fk_positions = jax.jit(lambda rot, trans: skeleton.forward_kinematics(rot, root_pos=trans)[1])


class _Layer:
    """One motion primitive on a time grid, before blending.

    ang: (T, 24, 4) local joint angles in degrees, applied as R = Rx(a0) Ry(a1) Rz(a2) Rx(a3)
      (a3 twists a limb about its rest-pose x axis first, e.g. the upper arm about its length;
      joint 0: the pelvis tilt after the heading).
    turn: (T,) heading rate in rad/s (about world +Y).
    speed: (T,) forward speed in m/s along the current heading.
    bob: (T,) vertical pelvis offset in metres.
    """

    def __init__(self, num: int):
        self.ang = np.zeros((num, skeleton.NUM_JOINTS, 4))
        self.turn = np.zeros(num)
        self.speed = np.zeros(num)
        self.bob = np.zeros(num)


def _bump(x, power: float):
    """Smooth periodic bump in [0, 1], peaking at x = 0 (mod 2 pi)."""
    return ((1.0 + np.cos(x)) / 2.0) ** power


def _wander(rng: np.random.Generator, t: np.ndarray, amp_deg: float, fmax: float = 0.4):
    """Smooth random signal: three sinusoids below `fmax` Hz, peak about `amp_deg`."""
    out = np.zeros_like(t)
    for _ in range(3):
        f = rng.uniform(0.05, fmax)
        out += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return amp_deg * out / 2.0


def _standing(rng: np.random.Generator, t: np.ndarray) -> _Layer:
    """Upright rest posture with arms down and slow postural sway (breathing, weight shift)."""
    lay = _Layer(t.shape[0])
    a = lay.ang
    down = rng.uniform(65.0, 82.0)
    # Arms hang down: the T-pose arm (left along +X) rotates about z, -z for left, +z for right.
    a[:, _L_SHOULDER, 2] = -down + _wander(rng, t, 3.0)
    a[:, _R_SHOULDER, 2] = down + _wander(rng, t, 3.0)
    a[:, _L_SHOULDER, 0] = _wander(rng, t, 4.0)
    a[:, _R_SHOULDER, 0] = _wander(rng, t, 4.0)
    # Elbow flexion: about local y, negative for the left elbow, positive for the right.
    a[:, _L_ELBOW, 1] = -rng.uniform(5.0, 20.0) + _wander(rng, t, 3.0)
    a[:, _R_ELBOW, 1] = rng.uniform(5.0, 20.0) + _wander(rng, t, 3.0)
    a[:, _L_KNEE, 0] = rng.uniform(2.0, 8.0) + np.abs(_wander(rng, t, 2.0))
    a[:, _R_KNEE, 0] = rng.uniform(2.0, 8.0) + np.abs(_wander(rng, t, 2.0))
    for j in (_SPINE1, _SPINE2, _SPINE3):
        a[:, j, 0] = rng.uniform(-2.0, 4.0) + _wander(rng, t, 1.5)  # +x leans forward
        a[:, j, 2] = _wander(rng, t, 1.0)
    a[:, _NECK, 0] = _wander(rng, t, 3.0)
    a[:, _HEAD, 0] = _wander(rng, t, 6.0)  # nod
    a[:, _HEAD, 1] = _wander(rng, t, 10.0)  # look around
    a[:, 0, 2] = _wander(rng, t, 1.5)  # weight shift roll
    return lay


def _walk(rng: np.random.Generator, t: np.ndarray, turn_rate: float = 0.0, scale=1.0) -> _Layer:
    """Sinusoidal gait; `scale` shrinks the step (turning on the spot), `turn_rate` in rad/s.

    Left-leg phase phi, right leg phi + pi. With hip flexion A sin(phi) (hip forwards at
    phi = pi/2), the swing phase has cos(phi) > 0; the knee peaks (~60 deg) early in swing and
    has a small loading bump after heel strike; the ankle plantarflexes at push-off.
    Arms swing opposite to the legs on the same side.
    """
    lay = _standing(rng, t)
    a = lay.ang
    freq = rng.uniform(0.8, 1.1)  # gait cycles per second
    hip_amp = scale * rng.uniform(18.0, 28.0)
    knee_amp = scale * rng.uniform(45.0, 62.0)
    arm_amp = scale * rng.uniform(12.0, 28.0)
    phi = 2 * np.pi * freq * t + rng.uniform(0, 2 * np.pi)
    for side, ph in ((0, phi), (1, phi + np.pi)):
        hip, knee, ankle = (_L_HIP, _L_KNEE, _L_ANKLE) if side == 0 else (_R_HIP, _R_KNEE, _R_ANKLE)
        flex = hip_amp * np.sin(ph) + 4.0
        a[:, hip, 0] = -flex  # hip flexion (thigh forwards) is negative about x
        knee_flex = 4.0 + knee_amp * _bump(ph + 0.35, 3.0) + 0.25 * knee_amp * _bump(
            ph - np.pi / 2 - 0.7, 4.0
        )
        a[:, knee, 0] = knee_flex  # knee flexion is positive about x
        plantar = 15.0 * scale * _bump(ph + np.pi / 2 + 0.5, 4.0) - 8.0 * scale * _bump(ph - 0.3, 2.0)
        a[:, ankle, 0] = plantar  # plantarflexion is positive about x
        sign = 1.0 if side == 0 else -1.0  # abduction is +z for the left hip, -z for the right
        a[:, hip, 2] = sign * (2.0 + 2.5 * scale * np.sin(ph))
        shoulder, elbow = (_L_SHOULDER, _L_ELBOW) if side == 0 else (_R_SHOULDER, _R_ELBOW)
        # Shoulder angle order is Rx(swing) Rz(down): arm forwards is negative about x.
        swing = arm_amp * np.sin(ph + np.pi)
        a[:, shoulder, 0] += -swing
        a[:, elbow, 1] += -sign * (8.0 + 0.6 * arm_amp * (1.0 + np.sin(ph + np.pi)) / 2.0)
    # Pelvis rotates with the forward leg; the thorax counter-rotates.
    a[:, 0, 1] = scale * rng.uniform(3.0, 7.0) * np.sin(phi)
    a[:, 0, 2] += scale * 3.0 * np.cos(phi)
    a[:, 0, 0] = rng.uniform(0.0, 6.0)  # slight forward pelvic tilt
    for j in (_SPINE1, _SPINE2, _SPINE3):
        a[:, j, 1] = -scale * 2.5 * np.sin(phi)
    a[:, _HEAD, 1] = _wander(rng, t, 5.0)
    step = 2.0 * _LEG_LENGTH * math.sin(math.radians(hip_amp))
    lay.speed[:] = 2.0 * step * freq * 0.8
    lay.bob[:] = -0.02 * scale * np.cos(2.0 * phi)
    lay.turn[:] = turn_rate
    return lay


def _turn(rng: np.random.Generator, t: np.ndarray) -> _Layer:
    """Walking on a curve or stepping round on the spot; torso and head lead the turn."""
    rate = math.radians(rng.uniform(30.0, 90.0)) * rng.choice([-1.0, 1.0])
    scale = rng.uniform(0.35, 1.0)
    lay = _walk(rng, t, turn_rate=rate, scale=scale)
    lead = math.degrees(rate) * 0.15
    for j in (_SPINE2, _SPINE3):
        lay.ang[:, j, 1] += 0.5 * lead
    lay.ang[:, _HEAD, 1] += lead
    lay.speed *= scale
    return lay


def _wave(rng: np.random.Generator, t: np.ndarray) -> _Layer:
    """Standing and waving with one or both hands raised, forearm oscillating."""
    lay = _standing(rng, t)
    a = lay.ang
    sides = [(0, 1.0), (1, -1.0)]
    choice = rng.integers(3)  # 0 left, 1 right, 2 both
    freq = rng.uniform(1.2, 2.5)
    for side, sign in sides:
        if choice != 2 and choice != side:
            continue
        shoulder, elbow = (_L_SHOULDER, _L_ELBOW) if side == 0 else (_R_SHOULDER, _R_ELBOW)
        # Upper arm raised sideways to about horizontal or a little above.
        a[:, shoulder, 2] = sign * rng.uniform(-10.0, 30.0) + _wander(rng, t, 4.0)
        a[:, shoulder, 0] = 0.0
        a[:, shoulder, 1] = -sign * rng.uniform(10.0, 40.0)  # upper arm a little forwards
        a[:, shoulder, 3] = -rng.uniform(70.0, 95.0)  # twist: elbow flexion now lifts the forearm
        ph = 2 * np.pi * freq * t + rng.uniform(0, 2 * np.pi)
        a[:, elbow, 1] = -sign * (rng.uniform(60.0, 90.0) + rng.uniform(15.0, 30.0) * np.sin(ph))
        wrist = _L_WRIST if side == 0 else _R_WRIST
        a[:, wrist, 2] = 10.0 * np.sin(ph)
    a[:, _HEAD, 1] += _wander(rng, t, 8.0)
    return lay


def _raise(rng: np.random.Generator, t: np.ndarray) -> _Layer:
    """Slow arm raises, sideways (to overhead) or forwards (to horizontal), one or both arms."""
    lay = _standing(rng, t)
    a = lay.ang
    freq = rng.uniform(0.15, 0.5)
    ph = 2 * np.pi * freq * t + rng.uniform(0, 2 * np.pi)
    lift = (1.0 - np.cos(ph)) / 2.0  # 0 (arms down) .. 1 (raised)
    choice = rng.integers(3)
    forwards = rng.random() < 0.5
    top = rng.uniform(60.0, 90.0) if forwards else rng.uniform(110.0, 150.0)
    for side, sign in ((0, 1.0), (1, -1.0)):
        if choice != 2 and choice != side:
            continue
        shoulder = _L_SHOULDER if side == 0 else _R_SHOULDER
        if forwards:
            a[:, shoulder, 0] = -top * lift  # flexion: arm forwards and up
        else:
            # Abduction through the side: z angle from "down" towards overhead.
            a[:, shoulder, 2] = a[:, shoulder, 2] + sign * top * lift
    # Knees dip a little with the effort, as in a squat-and-reach.
    dip = rng.uniform(0.0, 25.0) * lift
    a[:, _L_KNEE, 0] += dip
    a[:, _R_KNEE, 0] += dip
    a[:, _L_HIP, 0] -= 0.6 * dip
    a[:, _R_HIP, 0] -= 0.6 * dip
    a[:, _L_ANKLE, 0] -= 0.4 * dip
    a[:, _R_ANKLE, 0] -= 0.4 * dip
    a[:, _SPINE3, 0] -= 5.0 * lift  # slight back extension when reaching up
    return lay


def _make_layer(kind: str, rng: np.random.Generator, t: np.ndarray) -> _Layer:
    if kind == "walk":
        return _walk(rng, t, turn_rate=np.radians(_wander(rng, t, 8.0, fmax=0.1)))
    if kind == "turn":
        return _turn(rng, t)
    if kind == "wave":
        return _wave(rng, t)
    if kind == "raise":
        return _raise(rng, t)
    return _standing(rng, t)


def _blend_weights(rng: np.random.Generator, t: np.ndarray, k: int) -> np.ndarray:
    """(T, k) piecewise weights: random-length segments (2-5 s) with 0.8 s cross-fades."""
    num = t.shape[0]
    fps = 1.0 / (t[1] - t[0]) if num > 1 else 1.0
    weights = np.zeros((num, k))
    start, cur = 0.0, int(rng.integers(k))
    duration = t[-1] + 1.0 / fps if num else 0.0
    while start < duration:
        length = rng.uniform(2.0, 5.0)
        ramp = 0.8
        up = np.clip((t - start + ramp / 2) / ramp, 0.0, 1.0)
        down = np.clip((start + length + ramp / 2 - t) / ramp, 0.0, 1.0)
        weights[:, cur] += np.minimum(up, down)
        start += length
        cur = (cur + int(rng.integers(1, k))) % k if k > 1 else cur
    total = weights.sum(axis=1, keepdims=True)
    return np.where(total > 0, weights / np.maximum(total, 1e-9), 1.0 / k)


def _to_matrices(ang_deg: np.ndarray) -> np.ndarray:
    """(..., 4) degrees -> (..., 3, 3) float64 R = Rx(a0) Ry(a1) Rz(a2) Rx(a3)."""
    r = jnp.asarray(np.radians(ang_deg).astype(np.float32))
    rx, ry = rotations.rot_x(r[..., 0]), rotations.rot_y(r[..., 1])
    rz, tw = rotations.rot_z(r[..., 2]), rotations.rot_x(r[..., 3])
    out = jnp.einsum("...ij,...jk,...kl,...lm->...im", rx, ry, rz, tw)
    return np.asarray(out, dtype=np.float64)


def generate(seed: int, kind: str, seconds: float, fps: float = 60.0) -> Motion:
    """A procedural, human-looking motion on the SMPL-24 skeleton.

    Kinds:
      walk: sinusoidal gait (0.8-1.1 cycles/s) with hip/knee/ankle phase relations (knee peak
        early in swing, push-off plantarflexion), contralateral arm swing, pelvis rotation and
        bob, counter-rotating thorax, slowly wandering heading; the root translates forwards.
      turn: gait on a curve (30-90 deg/s, either direction), from walking to stepping round on
        the spot; torso and head lead the turn.
      wave: standing, one or both arms raised with the forearm waving at 1.2-2.5 Hz.
      raise: standing, slow sideways (to overhead) or forward (to horizontal) arm raises with a
        small knee dip.
      mixed: a random sequence of 2-5 s segments of the kinds above and idle standing, cross-faded
        over 0.8 s (joint angles, heading rate and speed are blended).
    All kinds add slow postural sway and head motion; amplitudes, frequencies and phases are
    random per seed, and the initial heading is uniform in [-pi, pi).

    Conventions (SMPL: Y up, body facing +Z, left = +X): knee flexion is positive about the
    knee's local x (the shin swings backwards), hip flexion negative about x, elbow flexion
    about local y (negative for the left elbow, positive for the right), arms hang down by a
    rotation about z (negative for the left shoulder). Each local rotation is
    Rx(a0) Ry(a1) Rz(a2) Rx(a3) of the angles (a3: twist about the rest-pose limb axis); joint angles stay well inside +-150 deg. The pelvis
    orientation is Ry(heading) times its local tilt. `trans` follows SMPL semantics (pelvis at
    OFFSETS[0] + trans) and is shifted vertically so the lowest foot joint over the whole
    sequence touches y = 0.

    Args:
      seed: integer seed; the same (seed, kind, seconds, fps) gives the same motion.
      kind: one of `KINDS`.
      seconds: duration (> 0); T = max(1, round(seconds * fps)) frames.
      fps: frame rate in Hz.

    Returns:
      Motion(rot (T, 24, 3, 3) float32, fps, name "synth-KIND-SEED", trans (T, 3) float32,
      source_fps = fps).

    Raises:
      errors.InputError: unknown kind, non-positive duration or frame rate.
    """
    if kind not in KINDS:
        raise errors.InputError(f"unknown motion kind {kind!r}; choose one of {', '.join(KINDS)}")
    if not (seconds > 0 and fps > 0):
        raise errors.InputError(f"seconds and fps must be positive, got {seconds} and {fps}")
    num = max(1, int(round(seconds * fps)))
    t = np.arange(num, dtype=np.float64) / fps
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, KINDS.index(kind)]))
    if kind == "mixed":
        layers = [_make_layer(k, rng, t) for k in _BASE_KINDS]
        w = _blend_weights(rng, t, len(layers))
        ang = sum(w[:, i, None, None] * lay.ang for i, lay in enumerate(layers))
        turn = sum(w[:, i] * lay.turn for i, lay in enumerate(layers))
        speed = sum(w[:, i] * lay.speed for i, lay in enumerate(layers))
        bob = sum(w[:, i] * lay.bob for i, lay in enumerate(layers))
    else:
        lay = _make_layer(kind, rng, t)
        ang, turn, speed, bob = lay.ang, lay.turn, lay.speed, lay.bob
    heading = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(turn[:-1])]) / fps
    rot = _to_matrices(ang)
    yaw = np.asarray(rotations.rot_y(jnp.asarray(heading.astype(np.float32))), dtype=np.float64)
    rot[:, 0] = yaw @ rot[:, 0]
    forward = np.stack([np.sin(heading), np.zeros(num), np.cos(heading)], axis=-1)
    trans = np.concatenate([np.zeros((1, 3)), np.cumsum(forward[:-1] * speed[:-1, None], 0) / fps])
    trans[:, 1] += bob
    rot32 = rotations.project_to_so3(jnp.asarray(rot, dtype=jnp.float32))
    pos = _fk_positions(rot32, jnp.asarray(trans, dtype=jnp.float32))
    trans[:, 1] -= float(np.min(np.asarray(pos)[:, list(_FEET), 1]))
    return Motion(
        rot=np.asarray(rot32, dtype=np.float32),
        fps=float(fps),
        name=f"synth-{kind}-{seed}",
        trans=trans.astype(np.float32),
        source_fps=float(fps),
    )


def generate_set(seed: int, n: int, seconds: float, fps: float = 60.0) -> list[Motion]:
    """`n` procedural motions with varied kinds (each kind equally often, order shuffled).

    Motion i gets its own seed drawn from `seed`, so a set is reproducible and motions within a
    set differ. Names are "synth-KIND-SEED".

    Args:
      seed: set seed.
      n: number of motions (>= 0).
      seconds: duration of each motion.
      fps: frame rate in Hz.

    Returns:
      list of `n` Motion.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 7919]))
    kinds = [KINDS[i % len(KINDS)] for i in range(n)]
    rng.shuffle(kinds)
    seeds = rng.integers(0, 2**31 - 1, size=n)
    return [generate(int(s), k, seconds, fps) for s, k in zip(seeds, kinds)]
