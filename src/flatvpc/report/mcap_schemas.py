"""The JSON messages of the MCAP logs and the live view, as pydantic models.

Each JSON channel's schema is generated from its model (``model_json_schema``) rather than
written by hand, so that the schema cannot drift from the messages: a value that can be
missing (a command the dropped link never executed, a NaN made strict JSON) is declared
``number | null``, and a test validates every message against its channel's schema.

The camera's pose as a ``FrameTransform``: Foxglove and ROS give the child frame's pose in
its parent, ``p_floor = R_cam_to_floor @ p_cam + c``, the inverse of the model's
``p_cam = R_plane_to_cam @ p_floor + T_plane_to_cam_m`` (``models/camera.py``).
"""

from __future__ import annotations

import json
import math

import numpy as np
from pydantic import BaseModel, ConfigDict

from flatvpc.models.camera import Camera
from flatvpc.types import FloatArray

FLOOR_FRAME = "floor"
CAMERA_FRAME = "camera"


class _Message(BaseModel):
    """A JSON message: no field but those declared (a typo is an error, not a new field)."""

    model_config = ConfigDict(extra="forbid")


class Command(_Message):
    """/controller/command: the command sent and the one the robot executed (null when
    the link was down: nothing was executed)."""

    v_mps: float | None
    w_radps: float | None
    v_exec_mps: float | None
    w_exec_radps: float | None


class Error(_Message):
    """/controller/error: the image error, reference minus robot (null: not finite)."""

    error_px: float | None
    u_error_px: float | None
    v_error_px: float | None


class Step(_Message):
    """/controller/step: the solver's step."""

    solve_ms: float | None
    iterations: int
    cost_px2: float | None
    status: str
    solver_status: str


class Period(_Message):
    """/loop/period (realtime): the period's timing and error; ``link_ok`` 0 or 1."""

    k: int
    latency_ms: float | None
    lateness_ms: float | None
    overrun: int
    error_px: float | None
    link_ok: int


#: the JSON topics and their models
MODELS: dict[str, type[_Message]] = {"/controller/command": Command, "/controller/error": Error,
                                     "/controller/step": Step, "/loop/period": Period}


def schema_name(model: type[BaseModel]) -> str:
    """The schema's name in the MCAP (``flatvpc.Command``: as before the models)."""
    return f"flatvpc.{model.__name__}"


def schema_json(model: type[BaseModel]) -> bytes:
    """The JSON schema of ``model``, titled with its MCAP name."""
    doc = model.model_json_schema()
    doc["title"] = schema_name(model)
    return json.dumps(doc, allow_nan=False).encode()


def quaternion(R: FloatArray) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of the rotation matrix ``R`` (Shepperd's method:
    the largest diagonal term first, so that no division is near zero)."""
    m = np.asarray(R, dtype=float)
    trace = float(np.trace(m))
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        v = [0.0, 0.0, 0.0]
        v[i], v[j], v[k] = s / 4, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s
        q = (v[0], v[1], v[2], (m[k, j] - m[j, k]) / s)
    norm = math.sqrt(sum(c * c for c in q))
    x, y, z, w = (float(c) / norm for c in q)
    return x, y, z, w


def camera_pose(camera: Camera) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    """The camera frame's pose in the floor frame: its centre (m) and rotation (x, y, z, w)."""
    c = camera.center_m
    return (float(c[0]), float(c[1]), float(c[2])), quaternion(camera.R_plane_to_cam.T)
