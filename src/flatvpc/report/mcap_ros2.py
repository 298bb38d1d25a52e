"""``--mcap-profile ros2``: the run's MCAP as ROS 2 messages in CDR (the viewer extra:
``rosbags``), which ``rosbags`` and the ROS 2 tools read (profile ``ros2``, schemas
``ros2msg``), as Foxglove's profile cannot be.

Standard message types only (``rosbags``' ROS 2 Humble type store, which serializes them):

===================================  ===================================  =========================
topic                                type                                 content
===================================  ===================================  =========================
/image/reference, /image/process,    geometry_msgs/msg/PointStamped       x = u, y = v (px), z = 0,
/image/measured, /image/model                                             frame ``image``
/controller/command                  geometry_msgs/msg/TwistStamped       linear.x = v, angular.z = w
/controller/command_executed         geometry_msgs/msg/TwistStamped       as executed (NaN: link down)
/controller/error                    geometry_msgs/msg/Vector3Stamped     x, y = u, v error; z = norm
/controller/step, /loop/period       diagnostic_msgs/msg/DiagnosticArray  the JSON fields as key/values
/camera/camera_info                  sensor_msgs/msg/CameraInfo           K, D = 0, plumb_bob
/tf                                  tf2_msgs/msg/TFMessage               floor -> camera
/camera/image/compressed (realtime)  sensor_msgs/msg/CompressedImage      the frame as JPEG
===================================  ===================================  =========================

The predicted horizon (``/image/annotations`` in the Foxglove profile) has no standard ROS
type: it is in ``log.csv``. Image points that were not seen (NaN) are left out, as there.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from flatvpc.models.camera import Camera
from flatvpc.report.mcap_schemas import CAMERA_FRAME, FLOOR_FRAME, camera_pose
from flatvpc.sim.closed_loop import ClosedLoopLog

IMAGE_FRAME = "image"
POINT = "geometry_msgs/msg/PointStamped"
TWIST = "geometry_msgs/msg/TwistStamped"
VECTOR = "geometry_msgs/msg/Vector3Stamped"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
JPEG = "sensor_msgs/msg/CompressedImage"


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


class Ros2Mcap:
    """An MCAP of profile ``ros2`` on ``fh``: a schema (``ros2msg``) and a CDR channel per
    topic, registered on its first message; ``counts``: the messages written per topic."""

    def __init__(self, fh: IO[bytes] | Any) -> None:
        from mcap.writer import Writer

        self.store = _typestore()
        self.types = self.store.types
        self._writer = Writer(fh)
        self._writer.start(profile="ros2", library="flatvpc")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def _channel(self, topic: str, typename: str) -> int:
        if topic not in self._channels:
            if typename not in self._schemas:
                text, _ = self.store.generate_msgdef(typename, ros_version=2)
                self._schemas[typename] = self._writer.register_schema(
                    name=typename, encoding="ros2msg", data=text.encode())
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=self._schemas[typename],
                metadata={"offered_qos_profiles": ""})
            self.counts[topic] = 0
        return self._channels[topic]

    def write(self, topic: str, typename: str, message: Any, t_ns: int) -> None:
        """``message`` (a ``rosbags`` message of ``typename``) on ``topic`` at ``t_ns``."""
        channel = self._channel(topic, typename)
        data = self.store.serialize_cdr(message, typename)
        self._writer.add_message(channel, log_time=t_ns, data=bytes(data), publish_time=t_ns,
                                 sequence=self.counts[topic])
        self.counts[topic] += 1

    def close(self) -> None:
        self._writer.finish()

    # the messages, built from the type store's classes
    def header(self, t_ns: int, frame: str) -> Any:
        T = self.types
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9),
            frame_id=frame)

    def point(self, t_ns: int, u: float, v: float) -> Any:
        T = self.types
        return T[POINT](header=self.header(t_ns, IMAGE_FRAME),
                        point=T["geometry_msgs/msg/Point"](x=float(u), y=float(v), z=0.0))

    def twist(self, t_ns: int, v: float, w: float) -> Any:
        T = self.types
        vec = T["geometry_msgs/msg/Vector3"]
        return T[TWIST](header=self.header(t_ns, "base_link"), twist=T["geometry_msgs/msg/Twist"](
            linear=vec(x=float(v), y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=float(w))))

    def vector(self, t_ns: int, x: float, y: float, z: float) -> Any:
        T = self.types
        return T[VECTOR](header=self.header(t_ns, IMAGE_FRAME),
                         vector=T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z)))

    def diagnostics(self, t_ns: int, name: str, message: str, values: dict[str, Any]) -> Any:
        """A DiagnosticArray of one status (level OK): ``values`` as text key/values."""
        T = self.types
        kv = T["diagnostic_msgs/msg/KeyValue"]
        status = T["diagnostic_msgs/msg/DiagnosticStatus"](
            level=0, name=name, message=message, hardware_id="flatvpc",
            values=[kv(key=k, value="null" if v is None else str(v)) for k, v in values.items()])
        return T[DIAGNOSTICS](header=self.header(t_ns, ""), status=[status])

    def camera_info(self, t_ns: int, camera: Camera) -> Any:
        """The camera model of eq. (2): K, no distortion (D = 0, ``plumb_bob``)."""
        T, i = self.types, camera.intrinsics
        K = np.asarray(i.K, dtype=np.float64).ravel()
        P = np.zeros(12)
        P[[0, 1, 2, 4, 5, 6, 8, 9, 10]] = K
        return T[CAMERA_INFO](
            header=self.header(t_ns, CAMERA_FRAME), height=i.height_px, width=i.width_px,
            distortion_model="plumb_bob", d=np.zeros(5), k=K, r=np.eye(3).ravel(), p=P,
            binning_x=0, binning_y=0, roi=T["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))

    def tf(self, t_ns: int, camera: Camera) -> Any:
        """floor -> camera (``mcap_schemas.camera_pose``)."""
        T = self.types
        (x, y, z), (qx, qy, qz, qw) = camera_pose(camera)
        transform = T["geometry_msgs/msg/TransformStamped"](
            header=self.header(t_ns, FLOOR_FRAME), child_frame_id=CAMERA_FRAME,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
                rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)))
        return T[TF](transforms=[transform])

    def jpeg(self, t_ns: int, data: bytes) -> Any:
        return self.types[JPEG](header=self.header(t_ns, CAMERA_FRAME), format="jpeg",
                                data=np.frombuffer(data, dtype=np.uint8))

    def camera(self, t_ns: int, camera: Camera | None) -> None:
        """The camera's info and pose at ``t_ns`` (nothing without a camera)."""
        if camera is not None:
            self.write("/camera/camera_info", CAMERA_INFO, self.camera_info(t_ns, camera), t_ns)
            self.write("/tf", TF, self.tf(t_ns, camera), t_ns)


def _finite(u: float, v: float) -> bool:
    return math.isfinite(u) and math.isfinite(v)


def _steps(log: ClosedLoopLog, start_ns: int) -> Iterator[tuple[int, int]]:
    for k in range(len(log.results)):
        yield k, start_ns + round(1e9 * float(log.t_s[k]))


def write_run_ros2(path: Path, log: ClosedLoopLog, start_ns: int,
                   camera: Camera | None) -> dict[str, int]:
    """``path``: the run as ROS 2 messages, one per step on every topic (the table above);
    the messages written per topic."""
    from flatvpc.report.mcap_log import POINT_TOPICS
    from flatvpc.report.readback import checked_mcap

    fh, _ = checked_mcap(path)
    try:
        out = Ros2Mcap(fh)
        series = dict(zip(POINT_TOPICS, (log.reference_px, log.process_px, log.measured_px,
                                         log.model_px), strict=True))
        for k, t_ns in _steps(log, start_ns):
            _write_step(out, log, k, t_ns, series)
            out.camera(t_ns, camera)
        out.close()
    finally:
        fh.close()
    if fh.error is not None:
        raise fh.error
    return out.counts


def _write_step(out: Ros2Mcap, log: ClosedLoopLog, k: int, t_ns: int,
                series: dict[str, Any]) -> None:
    for topic, xy in series.items():
        u, v = (float(c) for c in xy[k])
        if _finite(u, v):
            out.write(topic, POINT, out.point(t_ns, u, v), t_ns)
    out.write("/controller/command", TWIST, out.twist(t_ns, *log.u[k]), t_ns)
    out.write("/controller/command_executed", TWIST, out.twist(t_ns, *log.u_executed[k]), t_ns)
    e = log.reference_px[k] - log.process_px[k]
    out.write("/controller/error", VECTOR, out.vector(t_ns, e[0], e[1], log.error_px[k]), t_ns)
    res = log.results[k]
    out.write("/controller/step", DIAGNOSTICS, out.diagnostics(
        t_ns, "flatvpc/step", res.status.value,
        {"solve_ms": 1e3 * res.solve_time_s, "iterations": res.iterations, "cost_px2": res.cost,
         "status": res.status.value, "solver_status": res.solver_status.value}), t_ns)
