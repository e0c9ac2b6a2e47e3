"""Live output over the VMC protocol (Virtual Motion Capture: OSC over UDP), received by VSeeFace, Warudo, EVMC4U
(Unity) and VMC4B (Blender): `imupose predict --stream --vmc HOST:PORT`.

Per pose one OSC bundle (protocol.vmc.info, "Performer -> Marionette"):
  /VMC/Ext/Root/Pos  "root" p.x p.y p.z q.x q.y q.z q.w   the avatar's root: at the origin, unrotated
  /VMC/Ext/Bone/Pos  NAME   p.x p.y p.z q.x q.y q.z q.w   per Unity humanoid bone: local position (m) and local
                                                          rotation relative to the parent, T-pose rest = identity
  /VMC/Ext/OK        1                                    model loaded
  /VMC/Ext/T         t                                    seconds since the sender started
in Unity's left-handed frame (Y up, the avatar faces +Z, its left hand at -X). SMPL's frame is right-handed (Y up,
faces +Z, left = +X), so positions are mirrored in X (p -> M p) and rotations conjugated (R -> M R M, i.e.
quaternion (w, x, y, z) -> (w, x, -y, -z)), M = diag(-1, 1, 1). SMPL's rest pose is a T-pose with every joint frame
aligned to the world, which is what VMC receivers (VRM's normalised bones) expect of a rotation of identity.

Needs the optional `python-osc` package (`pip install "imupose[vmc]"`).
"""

from __future__ import annotations

import time

import numpy as np

from imupose.core.errors import InputError
from imupose.core.smpl import JOINT_INDEX, OFFSETS, PARENTS
from imupose.geometry import rotations_np

DEFAULT_ADDRESS = ("127.0.0.1", 39539)  # the VMC protocol's default receiver port

# SMPL joint -> Unity HumanBodyBones name (SMPL's hand joints, 22 and 23, have no pose of their own: not sent).
UNITY_BONES = {
    "pelvis": "Hips", "spine1": "Spine", "spine2": "Chest", "spine3": "UpperChest", "neck": "Neck", "head": "Head",
    "left_collar": "LeftShoulder", "left_shoulder": "LeftUpperArm", "left_elbow": "LeftLowerArm",
    "left_wrist": "LeftHand", "right_collar": "RightShoulder", "right_shoulder": "RightUpperArm",
    "right_elbow": "RightLowerArm", "right_wrist": "RightHand", "left_hip": "LeftUpperLeg",
    "left_knee": "LeftLowerLeg", "left_ankle": "LeftFoot", "left_foot": "LeftToes", "right_hip": "RightUpperLeg",
    "right_knee": "RightLowerLeg", "right_ankle": "RightFoot", "right_foot": "RightToes",
}
_JOINTS = [JOINT_INDEX[j] for j in UNITY_BONES]


def parse_address(text: str | None) -> tuple[str, int]:
    """"HOST:PORT", "HOST" or ":PORT" -> (host, port); None or "" -> `DEFAULT_ADDRESS`.

    Raises:
      InputError: a port that is not an integer in 1..65535.
    """
    if not text:
        return DEFAULT_ADDRESS
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, str(DEFAULT_ADDRESS[1])
    try:
        p = int(port)
    except ValueError:
        raise InputError(f"--vmc: expected HOST:PORT (e.g. 127.0.0.1:39539), got {text!r}") from None
    if not 1 <= p <= 65535:
        raise InputError(f"--vmc: port must be 1..65535, got {p}")
    return host or DEFAULT_ADDRESS[0], p


def _hips_height() -> float:
    """Rest height of SMPL's pelvis joint above its lowest (foot) joint, m: the Hips' position over the floor."""
    pos = np.zeros((len(PARENTS), 3))
    for j, p in enumerate(PARENTS):
        pos[j] = OFFSETS[j] if p < 0 else pos[p] + OFFSETS[j]
    return float(pos[0, 1] - pos[:, 1].min())


_MIRROR = np.array([-1.0, 1.0, 1.0])


def unity_frame(pose: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions (22, 3), quaternions (22, 4) x, y, z, w) of the bones in `UNITY_BONES` order, Unity's frame.

    pose: (24, 3) SMPL local axis-angle (rad); root: (3, 3) R_world_pelvis (replaces joint 0's rotation).
    """
    R = rotations_np.axis_angle_to_matrix(np.asarray(pose, np.float64)[_JOINTS])
    R[0] = np.asarray(root, np.float64)
    q = rotations_np.matrix_to_quat(R)  # w, x, y, z in SMPL's frame
    q_unity = np.stack([q[:, 1], -q[:, 2], -q[:, 3], q[:, 0]], axis=-1)  # M R M, written x, y, z, w
    pos = OFFSETS[_JOINTS] * _MIRROR
    pos[0] = (0.0, _hips_height(), 0.0)
    return pos, q_unity


class VmcSender:
    """Sends poses to a VMC receiver; callable as `stream.run_stream`'s `on_result(result, root, latency_s)`."""

    def __init__(self, address: str | tuple[str, int] | None = None):
        try:
            from pythonosc import osc_bundle_builder, osc_message_builder, udp_client
        except ImportError:
            raise InputError('--vmc: needs the python-osc package: pip install "imupose[vmc]"') from None
        self._bundle, self._message = osc_bundle_builder, osc_message_builder
        self.host, self.port = address if isinstance(address, tuple) else parse_address(address)
        self._client = udp_client.UDPClient(self.host, self.port)
        self._t0 = time.perf_counter()
        self.sent = 0

    def _msg(self, address: str, *args):
        m = self._message.OscMessageBuilder(address=address)
        for a in args:
            m.add_arg(a)
        return m.build()

    def send(self, pose, root) -> None:
        """One pose: (24, 3) SMPL local axis-angle, (3, 3) R_world_pelvis."""
        pos, quat = unity_frame(pose, root)
        b = self._bundle.OscBundleBuilder(self._bundle.IMMEDIATELY)
        b.add_content(self._msg("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
        for name, p, q in zip(UNITY_BONES.values(), pos, quat):
            b.add_content(self._msg("/VMC/Ext/Bone/Pos", name, *(float(v) for v in p), *(float(v) for v in q)))
        b.add_content(self._msg("/VMC/Ext/OK", 1))
        b.add_content(self._msg("/VMC/Ext/T", float(time.perf_counter() - self._t0)))
        self._client.send(b.build())
        self.sent += 1

    def __call__(self, result, root, latency_s=None) -> None:
        self.send(result.pose, root)
