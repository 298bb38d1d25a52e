"""Contract of the models' public API: a bad argument raises, at the call, a ``TypeError``
(wrong type: bool, str, None, objects) or a ``ValueError`` (range, shape, NaN) whose message
names the parameter; never an AttributeError, a bare numpy message or a silent acceptance.

Rows marked ``# audit`` failed on the code before the shared ``check_array`` /
``check_instance`` checks: they raised a numpy conversion message that did not name the
parameter ("could not convert string to float"), an AttributeError, or nothing at all.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from flatvpc.models import flatness as F
from flatvpc.models import global_model, unicycle
from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.models.khepera import KheperaActuator
from tests.helpers import contract_tests

INTR = Intrinsics(800.0, 800.0, 320.0, 240.0)
CAM = Camera.from_look_at(INTR, [0.0, -1.5, 1.5], [0.0, 0.3])
R0, T0 = CAM.R_plane_to_cam.copy(), CAM.T_plane_to_cam_m.copy()
NAN = float("nan")

#: name -> (callable, good keyword arguments)
TARGETS: dict[str, tuple[Callable[..., Any], dict[str, Any]]] = {
    "Intrinsics": (Intrinsics, dict(alpha_u_px=800.0, alpha_v_px=800.0, u0_px=320.0,
                                    v0_px=240.0)),
    "Intrinsics.from_matrix": (Intrinsics.from_matrix, dict(K=INTR.K, width_px=640,
                                                            height_px=480)),
    "Intrinsics.scaled": (INTR.scaled, dict(factor=0.5)),
    "Camera": (Camera, dict(intrinsics=INTR, R_plane_to_cam=R0, T_plane_to_cam_m=T0)),
    "Camera.from_pose": (Camera.from_pose, dict(intrinsics=INTR, R_plane_to_cam=R0,
                                                T_plane_to_cam_m=T0)),
    "Camera.from_look_at": (Camera.from_look_at, dict(intrinsics=INTR, position_m=[0, -1.5, 1.5],
                                                      look_at_m=[0.0, 0.3], roll_rad=0.1)),
    "Camera.from_opencv": (Camera.from_opencv, dict(K=INTR.K, rvec=[-2.0, 0.0, 0.0],
                                                    tvec=[0.0, 0.0, 2.0], width_px=640,
                                                    height_px=480)),
    "Camera.with_intrinsics": (CAM.with_intrinsics, dict(intrinsics=INTR.scaled(0.5))),
    "Camera.project": (CAM.project, dict(xy_m=[0.0, 0.3])),
    "Camera.back_project": (CAM.back_project, dict(uv_px=[320.0, 300.0])),
    "Camera.depth_m": (CAM.depth_m, dict(xy_m=[0.0, 0.3])),
    "Camera.sees": (CAM.sees, dict(xy_m=[0.0, 0.3])),
    "Camera.check_workspace": (CAM.check_workspace, dict(xy_min_m=[-0.2, 0.0],
                                                         xy_max_m=[0.2, 0.5])),
    "KheperaActuator": (KheperaActuator, {}),
    "KheperaActuator.executed": (KheperaActuator().executed, dict(u=[0.1, 1.0])),
    "unicycle.step_exact": (unicycle.step_exact, dict(x=[0.0, 0.0, 0.0], u=[0.1, 0.5],
                                                      Te_s=0.1)),
    "unicycle.step_rk4": (unicycle.step_rk4, dict(x=[0.0, 0.0, 0.0], u=[0.1, 0.5], Te_s=0.1,
                                                  substeps=2)),
    "unicycle.dynamics": (unicycle.dynamics, dict(x=[0.0, 0.0, 0.0], u=[0.1, 0.5])),
    "unicycle.wrap_angle": (unicycle.wrap_angle, dict(theta_rad=[4.0, NAN])),
    "unicycle.sinc": (unicycle.sinc, dict(a=[0.0, 1.0])),
    "global_model.output": (global_model.output, dict(camera=CAM, x=[0.0, 0.3, 0.0])),
    "global_model.rollout": (global_model.rollout, dict(camera=CAM, x0=[0.0, 0.3, 0.0],
                                                        U=np.full((3, 2), 0.1), Te_s=0.1)),
    "GlobalModel": (global_model.GlobalModel, dict(camera=CAM, Te_s=0.1)),
    "flatness.state_from_flat": (F.state_from_flat, dict(camera=CAM, z_px=[320.0, 300.0],
                                                         dz_pxps=[10.0, 0.0])),
    "flatness.inputs_from_flat": (F.inputs_from_flat, dict(
        camera=CAM, z_px=[320.0, 300.0], dz_pxps=[10.0, 0.0], ddz_pxps2=[0.0, 1.0])),
    "flatness.flat_from_state": (F.flat_from_state, dict(
        camera=CAM, x_m_rad=[0.0, 0.3, 0.0], v_mps=0.1, w_radps=0.0, dv_mps2=0.0)),
    "flatness.linearising_feedback": (F.linearising_feedback, dict(
        camera=CAM, x_m_rad=[0.0, 0.3, 0.0], v_mps=0.1, V_pxps2=[1.0, 0.0])),
    "flatness.brunovsky_discrete": (F.brunovsky_discrete, dict(Te_s=0.1)),
    "flatness.brunovsky_rollout": (F.brunovsky_rollout, dict(Z0=np.zeros(4), V=np.zeros((3, 2)),
                                                             Te_s=0.1)),
}

T, V = TypeError, ValueError
#: (target, bad keyword arguments, exception, parameter named in the message)
CASES: list[tuple[str, dict[str, Any], type[Exception], str]] = [
    ("Intrinsics", {"alpha_u_px": "800"}, T, "alpha_u_px"),
    ("Intrinsics.from_matrix", {"K": "eye"}, T, "K"),  # audit
    ("Intrinsics.from_matrix", {"K": [[1, 2], [3]]}, V, "K"),  # audit: numpy's ragged message
    ("Intrinsics.scaled", {"factor": "2"}, T, "factor"),  # audit: numpy's message
    ("Intrinsics.scaled", {"factor": -1.0}, V, "factor"),  # audit: accepted, fails later
    ("Camera", {"intrinsics": None}, T, "intrinsics"),  # audit: AttributeError
    ("Camera", {"R_plane_to_cam": "abc"}, T, "R_plane_to_cam"),  # audit
    ("Camera", {"R_plane_to_cam": np.eye(3, dtype=bool)}, T, "R_plane_to_cam"),  # audit
    ("Camera", {"T_plane_to_cam_m": [0.0, 1.0]}, V, "T_plane_to_cam_m"),
    ("Camera", {"T_plane_to_cam_m": None}, T, "T_plane_to_cam_m"),  # audit
    ("Camera.from_pose", {"R_plane_to_cam": object()}, T, "R_plane_to_cam"),  # audit
    ("Camera.from_pose", {"T_plane_to_cam_m": [0.0, NAN, 1.0]}, V, "T_plane_to_cam_m"),
    ("Camera.from_pose", {"intrinsics": "INTR"}, T, "intrinsics"),  # audit
    ("Camera.from_look_at", {"position_m": "abc"}, T, "position_m"),  # audit
    ("Camera.from_look_at", {"position_m": [0.0, 1.0]}, V, "position_m"),
    ("Camera.from_look_at", {"position_m": [0.0, -1.5, -1.0]}, V, "position_m"),  # audit
    ("Camera.from_look_at", {"position_m": [True, False, True]}, T, "position_m"),  # audit
    ("Camera.from_look_at", {"look_at_m": None}, T, "look_at_m"),  # audit
    ("Camera.from_look_at", {"look_at_m": [[0.0, 0.3], [1.0]]}, V, "look_at_m"),  # audit
    ("Camera.from_look_at", {"roll_rad": "x"}, T, "roll_rad"),  # audit
    ("Camera.from_look_at", {"roll_rad": [0.1, 0.2]}, T, "roll_rad"),  # audit: silently used
    ("Camera.from_look_at", {"roll_rad": NAN}, V, "roll_rad"),
    ("Camera.from_look_at", {"intrinsics": None}, T, "intrinsics"),  # audit: AttributeError
    ("Camera.from_opencv", {"rvec": "abc"}, T, "rvec"),  # audit
    ("Camera.from_opencv", {"tvec": [0.0, 0.0]}, V, "tvec"),  # audit: T_plane_to_cam_m
    ("Camera.from_opencv", {"width_px": "640"}, T, "width_px"),
    ("Camera.with_intrinsics", {"intrinsics": None}, T, "intrinsics"),  # audit
    ("Camera.project", {"xy_m": "ab"}, T, "xy_m"),  # audit
    ("Camera.project", {"xy_m": [NAN, 0.3]}, V, "xy_m"),  # audit: "floor points"
    ("Camera.project", {"xy_m": [0.0, 0.3, 0.0]}, V, "xy_m"),  # audit: numpy's message
    ("Camera.back_project", {"uv_px": None}, T, "uv_px"),  # audit
    ("Camera.depth_m", {"xy_m": "ab"}, T, "xy_m"),  # audit
    ("Camera.sees", {"xy_m": object()}, T, "xy_m"),  # audit
    ("Camera.check_workspace", {"xy_min_m": "ab"}, T, "xy_min_m"),  # audit
    ("Camera.check_workspace", {"xy_max_m": [1.0]}, V, "xy_max_m"),  # audit: numpy's message
    ("KheperaActuator", {"wheel_base_m": "0.05"}, T, "wheel_base_m"),  # audit
    ("KheperaActuator", {"pulse_mps": None}, T, "pulse_mps"),  # audit
    ("KheperaActuator", {"wheel_max_mps": True}, T, "wheel_max_mps"),  # audit: accepted
    ("KheperaActuator", {"wheel_max_mps": float("inf")}, V, "wheel_max_mps"),  # audit
    ("KheperaActuator", {"quantise": "no"}, T, "quantise"),  # audit: accepted (truthy)
    ("KheperaActuator.executed", {"u": "ab"}, T, "u"),  # audit
    ("KheperaActuator.executed", {"u": [0.1]}, V, "u"),  # audit
    ("unicycle.step_exact", {"x": "abc"}, T, "x"),  # audit
    ("unicycle.step_exact", {"u": [0.1, 0.5, 0.0]}, V, "u"),  # audit: silently truncated
    ("unicycle.step_exact", {"Te_s": "0.1"}, T, "Te_s"),  # audit
    ("unicycle.step_rk4", {"substeps": 2.5}, T, "substeps"),  # audit
    ("unicycle.step_rk4", {"x": [0.0, NAN, 0.0]}, V, "x"),  # audit: NaN out
    ("unicycle.dynamics", {"u": None}, T, "u"),  # audit
    ("unicycle.wrap_angle", {"theta_rad": "pi"}, T, "theta_rad"),  # audit
    ("unicycle.sinc", {"a": None}, T, "a"),  # audit
    ("global_model.output", {"camera": None}, T, "camera"),  # audit: AttributeError
    ("global_model.output", {"x": [0.0, 0.3]}, V, "x"),  # audit: projected (x, y) only
    ("global_model.rollout", {"x0": "abc"}, T, "x0"),  # audit
    ("global_model.rollout", {"U": np.zeros((3, 3))}, V, "U"),  # audit: "commands"
    ("global_model.rollout", {"U": [[0.1, NAN]]}, V, "U"),  # audit: "floor points"
    ("global_model.rollout", {"Te_s": "0.1"}, T, "Te_s"),  # audit
    ("global_model.rollout", {"camera": "cam"}, T, "camera"),  # audit: AttributeError
    ("GlobalModel", {"camera": None}, T, "camera"),  # audit: accepted
    ("GlobalModel", {"Te_s": "0.1"}, T, "Te_s"),  # audit
    ("flatness.state_from_flat", {"z_px": "ab"}, T, "z_px"),  # audit
    ("flatness.state_from_flat", {"dz_pxps": [NAN, 0.0]}, V, "dz_pxps"),  # audit: unnamed
    ("flatness.state_from_flat", {"direction": "forward"}, T, "direction"),  # audit
    ("flatness.state_from_flat", {"v_eps_mps": "1e-6"}, T, "v_eps_mps"),  # audit
    ("flatness.state_from_flat", {"camera": None}, T, "camera"),  # audit: AttributeError
    ("flatness.inputs_from_flat", {"ddz_pxps2": None}, T, "ddz_pxps2"),  # audit
    ("flatness.inputs_from_flat", {"ddz_pxps2": [0.0, 1.0, 2.0]}, V, "ddz_pxps2"),  # audit
    ("flatness.flat_from_state", {"x_m_rad": [0.0, 0.3]}, V, "x_m_rad"),  # audit
    ("flatness.flat_from_state", {"v_mps": "0.1"}, T, "v_mps"),  # audit
    ("flatness.linearising_feedback", {"V_pxps2": "ab"}, T, "V_pxps2"),  # audit
    ("flatness.brunovsky_discrete", {"Te_s": "0.1"}, T, "Te_s"),  # audit
    ("flatness.brunovsky_rollout", {"V": np.zeros(2)}, V, "V"),  # audit: IndexError
    ("flatness.brunovsky_rollout", {"Z0": [0.0, 0.0]}, V, "Z0"),  # audit: numpy's message
]


test_good_arguments_are_accepted, test_bad_argument_raises_naming_the_parameter = \
    contract_tests(TARGETS, CASES)
