"""Old home of the chunk -> path, displacement -> action and camera maths; re-exports them.

The maths now lives in one module per idea: :mod:`eve_gym.ops.rotations` (quaternions),
:mod:`eve_gym.ops.camera` (``project_points``), :mod:`eve_gym.ops.ee_control` (end-effector delta
integration and its inverse), :mod:`eve_gym.ops.panda` (Panda FK, Jacobians, DLS IK),
:mod:`eve_gym.ops.path_decoder` (chunk -> TCP path per control mode); the controller-gain fits,
which build real envs, are in :mod:`eve_gym.eval.controller_gain`. Import from those; this module
keeps old imports working.
"""

from __future__ import annotations

from eve_gym.ops.camera import project_points
from eve_gym.ops.ee_control import EE_DELTA_POS_GAIN, displacement_to_ee_actions, integrate_ee_delta_pos
from eve_gym.ops.panda import JOINT_DELTA_POS_GAIN, PandaKinematics, panda_urdf_path
from eve_gym.ops.path_decoder import SUPPORTED_CONTROL_MODES, ControlMode, PathDecoder, make_path_decoder

__all__ = [
    "EE_DELTA_POS_GAIN",
    "JOINT_DELTA_POS_GAIN",
    "SUPPORTED_CONTROL_MODES",
    "ControlMode",
    "PandaKinematics",
    "PathDecoder",
    "displacement_to_ee_actions",
    "integrate_ee_delta_pos",
    "make_path_decoder",
    "panda_urdf_path",
    "project_points",
]
