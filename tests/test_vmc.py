"""VMC output (`predict --stream --vmc`): an OSC server on 127.0.0.1 receives every bone of every pose; the
handedness is checked by forward kinematics written here (plain quaternion maths on the received numbers), not with
the sender's own conversion code."""

import io
import json
import os
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import pytest

pytest.importorskip("pythonosc", reason="the [vmc] extra (python-osc) is not installed")
from pythonosc import dispatcher, osc_server

from imupose.apps import vmc
from imupose.core import configs
from imupose.core.errors import InputError
from imupose.inference import stream
from imupose.network import model
from imupose.simulation import sensors, synth

# Unity humanoid hierarchy of the bones VMC sends (child -> parent), written out independently of the sender.
PARENT = {"Hips": None, "Spine": "Hips", "Chest": "Spine", "UpperChest": "Chest", "Neck": "UpperChest",
          "Head": "Neck", "LeftUpperLeg": "Hips", "RightUpperLeg": "Hips", "LeftLowerLeg": "LeftUpperLeg",
          "RightLowerLeg": "RightUpperLeg", "LeftFoot": "LeftLowerLeg", "RightFoot": "RightLowerLeg",
          "LeftToes": "LeftFoot", "RightToes": "RightFoot", "LeftShoulder": "UpperChest",
          "RightShoulder": "UpperChest", "LeftUpperArm": "LeftShoulder", "RightUpperArm": "RightShoulder",
          "LeftLowerArm": "LeftUpperArm", "RightLowerArm": "RightUpperArm", "LeftHand": "LeftLowerArm",
          "RightHand": "RightLowerArm"}


class Receiver:
    """A VMC receiver: collects the bundles' messages per frame (a frame ends with /VMC/Ext/T)."""

    def __init__(self):
        self.frames, self._cur, self.ok = [], {}, []
        d = dispatcher.Dispatcher()
        d.map("/VMC/Ext/Bone/Pos", lambda _a, name, *v: self._cur.__setitem__(name, np.array(v, float)))
        d.map("/VMC/Ext/Root/Pos", lambda _a, name, *v: self._cur.__setitem__("__root__", np.array(v, float)))
        d.map("/VMC/Ext/OK", lambda _a, *v: self.ok.append(v))
        d.map("/VMC/Ext/T", self._end)
        self.server = osc_server.BlockingOSCUDPServer(("127.0.0.1", 0), d)  # one thread: bundles in order
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def _end(self, _a, t):
        self.frames.append((t, self._cur))
        self._cur = {}

    def wait(self, n, timeout=30.0):
        end = time.time() + timeout
        while len(self.frames) < n and time.time() < end:
            time.sleep(0.02)
        self.server.shutdown()
        self.server.server_close()
        return self.frames


def qmul(a, b):  # x, y, z, w
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def qrot(q, v):
    qv = np.array([*v, 0.0])
    conj = np.array([-q[0], -q[1], -q[2], q[3]])
    return qmul(qmul(q, qv), conj)[:3]


def world_positions(frame):
    """Bone name -> position in Unity's world frame, by composing the received local transforms."""
    pos, rot = {}, {}

    def solve(name):
        if name in pos:
            return
        p, q = frame[name][:3], frame[name][3:]
        parent = PARENT[name]
        if parent is None:
            pos[name], rot[name] = p, q
            return
        solve(parent)
        pos[name] = pos[parent] + qrot(rot[parent], p)
        rot[name] = qmul(rot[parent], q)

    for n in PARENT:
        solve(n)
    return pos


def _send(poses, roots):
    rx = Receiver()
    sender = vmc.VmcSender(("127.0.0.1", rx.port))
    for p, r in zip(poses, roots):
        sender.send(p, r)
    return rx.wait(len(poses))


def _raised_left_arm():
    pose = np.zeros((24, 3))
    pose[16] = (0, 0, np.pi / 2)  # left_shoulder: the left arm's bone (+X in SMPL's T-pose) turned to +Y, up
    return pose


def test_known_poses_in_unity_frame():
    frames = _send([np.zeros((24, 3)), _raised_left_arm()], [np.eye(3), np.eye(3)])
    assert len(frames) == 2
    for _t, f in frames:
        assert set(PARENT) <= set(f) and np.allclose(f["__root__"], [0, 0, 0, 0, 0, 0, 1])
        for name in PARENT:
            assert abs(np.linalg.norm(f[name][3:]) - 1) < 1e-5
    tpose, raised = (world_positions(f) for _t, f in frames)
    # T-pose, facing +Z in Unity's left-handed frame: the left hand is at -X of the hips, the right at +X
    assert tpose["LeftHand"][0] < tpose["Hips"][0] - 0.4 and tpose["RightHand"][0] > tpose["Hips"][0] + 0.4
    assert tpose["Head"][1] > tpose["Hips"][1] + 0.4 and tpose["Hips"][1] > tpose["LeftFoot"][1] + 0.7
    assert abs(tpose["LeftHand"][1] - tpose["LeftShoulder"][1]) < 0.1
    # a raised left arm puts the left hand above the left shoulder; the right arm stays level
    assert raised["LeftHand"][1] > raised["LeftShoulder"][1] + 0.4
    assert abs(raised["RightHand"][1] - raised["RightShoulder"][1]) < 0.1


def test_root_rotation_turns_the_avatar():
    # the pelvis turned 90 deg to its left (about +Y in SMPL): it faces SMPL +X, i.e. Unity -X
    R = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    (_t, f), = _send([np.zeros((24, 3))], [R])
    pos = world_positions(f)
    # facing -X, its left hand is at -Z in Unity's frame
    assert pos["LeftHand"][2] < pos["Hips"][2] - 0.4


def test_parse_address():
    assert vmc.parse_address(None) == ("127.0.0.1", 39539)
    assert vmc.parse_address("192.168.1.5:39540") == ("192.168.1.5", 39540)
    assert vmc.parse_address(":40000") == ("127.0.0.1", 40000)
    with pytest.raises(InputError, match="--vmc"):
        vmc.parse_address("host:port")


@pytest.mark.slow  # compiles the tiny model's window: ~30 s on the shared 2-core machine
def test_streamed_clip_sends_every_bone_of_every_pose():
    cfg = configs.get_config("tiny")
    params = model.init(jax.random.key(0), cfg.model)
    n = 12
    ori = np.asarray(sensors.synthesize(synth.generate(3, "mixed", 0.2, 60.0).rot, 60.0).ori)[:n]
    text = "\n".join(json.dumps({"ori": o.tolist()}) for o in ori) + "\n"
    rx = Receiver()
    out = io.StringIO()
    sender = vmc.VmcSender(f"127.0.0.1:{rx.port}")
    summary = stream.run_stream((cfg, params), infile=io.StringIO(text), outfile=out, past=3, future=2, stride=2,
                                mc_samples=1, on_result=sender)
    frames = rx.wait(n)
    assert summary["poses"] == n == len(frames) == sender.sent
    assert [t for t, _ in frames] == sorted(t for t, _ in frames)
    for _t, f in frames:
        assert set(f) == set(PARENT) | {"__root__"}
        assert all(abs(np.linalg.norm(f[b][3:]) - 1) < 1e-5 for b in PARENT)


@pytest.mark.slow
def test_predict_stream_vmc_from_stdin_lines(tmp_path):
    """The command: stdin lines of a standing person with the left arm raised -> paper6 -> VMC."""
    n = 90
    rot = np.broadcast_to(np.eye(3), (n, 24, 3, 3)).copy()
    rot[:, 16] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # left_shoulder: Rz(+90 deg), the arm up
    rot[:, 17] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # right_shoulder: Rz(+90 deg), its bone (-X) turned down
    imu = sensors.synthesize(rot, 60.0)
    lines = "\n".join(json.dumps({"ori": np.asarray(o).tolist()}) for o in imu.ori) + "\n"
    rx = Receiver()
    env = dict(os.environ)
    r = subprocess.run([sys.executable, "-m", "imupose", "predict", "--stream", "--fps", "60", "--mc-samples", "1",
                        "--vmc", f"127.0.0.1:{rx.port}"], check=False, input=lines, capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    frames = rx.wait(n)
    assert len(frames) == n == len(r.stdout.splitlines())
    pos = world_positions(frames[-1][1])
    assert pos["LeftHand"][0] < pos["Hips"][0] - 0.1  # facing +Z: the left side is -X in Unity
    assert pos["LeftHand"][1] > pos["LeftShoulder"][1]  # the raised left arm
    assert pos["RightHand"][1] < pos["RightShoulder"][1] - 0.2  # the lowered right arm
