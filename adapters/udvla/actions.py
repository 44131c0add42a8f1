"""SimplerEnv (Bridge / WidowX) action conversion of the released pipeline.

The Bridge model predicts end-effector deltas (xyz, roll-pitch-yaw, open in [0, 1]). The released wrapper
(``RoboVLMs/eval/simpler/model_wrapper.py``, ``transform_action``) turns roll-pitch-yaw into an axis-angle
vector with ``transforms3d.euler.euler2axangle(roll, pitch, yaw)``: static-frame x-y-z Euler angles, i.e.
R = Rz(yaw) Ry(pitch) Rx(roll) (scipy ``"xyz"``), and feeds ``axis * angle`` to SimplerEnv (ManiSkill2),
whose ``arm_pd_ee_target_delta_pose_align2`` controller reads axis-angle. The gripper is +1 (open) when
open > 0.5, else -1 (the late-close counter with threshold 1 is the identity).

This harness runs the Bridge tasks on ManiSkill3, whose same-named controller reads the rotation as
``euler_angles_to_matrix(rot, "XYZ")`` = Rx(a) Ry(b) Rz(c) (intrinsic, scipy ``"XYZ"``), composed the same
way (root-aligned, left-multiplied). ``target="maniskill3"`` re-expresses the released rotation in that
convention, so the robot turns by the same rotation the released pipeline commands; ``target="axangle"``
returns the released axis-angle vector itself (for a ManiSkill2 SimplerEnv).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from vla_bench.types import VlaBenchError

TARGETS = ("maniskill3", "axangle", "rpy")


def rpy_to_axangle(rpy) -> np.ndarray:
    """(..., 3) roll-pitch-yaw (transforms3d 'sxyz') -> (..., 3) axis * angle, angle in [0, pi]."""
    rpy = np.asarray(rpy, dtype=np.float64)
    return Rotation.from_euler("xyz", rpy.reshape(-1, 3)).as_rotvec().reshape(rpy.shape)


def axangle_to_maniskill3(rotvec) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3) ManiSkill3 delta-rotation action (intrinsic XYZ Euler angles)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_euler("XYZ").reshape(rotvec.shape)


def bridge_gripper(open_value, threshold: float = 0.5) -> np.ndarray:
    return np.where(np.asarray(open_value) > threshold, 1.0, -1.0)


def bridge_to_simpler(actions, target: str = "maniskill3", gripper_threshold: float = 0.5) -> np.ndarray:
    """Unnormalised Bridge chunk (k, 7) = (xyz, rpy, open) -> the SimplerEnv action (k, 7)."""
    if target not in TARGETS:
        raise VlaBenchError(f"udvla: unknown SimplerEnv rotation target {target!r}; choose one of {', '.join(TARGETS)}")
    a = np.array(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 7:
        raise VlaBenchError(f"Bridge actions are (k, 7) = xyz, roll-pitch-yaw, open; got {a.shape}")
    if target != "rpy":
        rot = rpy_to_axangle(a[:, 3:6])
        a[:, 3:6] = rot if target == "axangle" else axangle_to_maniskill3(rot)
    a[:, 6] = bridge_gripper(a[:, 6], gripper_threshold)
    return a
