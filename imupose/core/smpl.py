"""The SMPL-24 body and world layout as static data (NumPy only, no JAX): joints, parents, rest offsets, the
predicted joints, the six sensors, gravity.

`imupose.geometry.skeleton` re-exports these names beside forward kinematics; modules that run in the bank's
worker processes (readers, retargeting) import them from here so that they stay free of JAX.
"""

from __future__ import annotations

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
NUM_SENSORS = len(SENSOR_JOINTS)

GRAVITY = 9.81  # m/s^2; world gravity is (0, -GRAVITY, 0) in the Y-up SMPL frame
