"""The process: the true robot (Khepera II actuator, exact unicycle) seen by the true camera,
with measurement noise, outliers, dropped detections and an optional one-sample delay.

Randomness comes only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.models import unicycle
from flatvpc.models.camera import MAX_MARKER_HEIGHT_M, MIN_DEPTH_M, Camera
from flatvpc.models.checks import check_array, check_instance, check_int, check_real
from flatvpc.models.khepera import KheperaActuator
from flatvpc.sim import plant as plant_model
from flatvpc.sim.plant import PlantModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MeasurementModel:
    """Image-measurement imperfections: Gaussian noise (px, per axis), outliers (with
    probability ``outlier_prob`` a jump of ``outlier_px`` in a random direction), dropped
    detections (NaN with probability ``dropout_prob``)."""

    noise_px: float = 0.0
    outlier_prob: float = 0.0
    outlier_px: float = 30.0
    dropout_prob: float = 0.0

    def __post_init__(self) -> None:
        for name in ("noise_px", "outlier_px"):
            object.__setattr__(self, name, check_real(name, getattr(self, name), 0.0))
        for name in ("outlier_prob", "dropout_prob"):
            object.__setattr__(self, name, check_real(name, getattr(self, name), 0.0, 1.0))

    def measure(self, uv_px: ArrayLike, rng: np.random.Generator) -> FloatArray:
        """The measurement of the true image point ``uv_px`` (2,), drawn from ``rng``."""
        u, v = _two_floats("uv_px", uv_px, shape=(2,))
        if type(rng) is not np.random.Generator:  # the fast path: no generic check
            check_instance("rng", rng, np.random.Generator)
        # draw the same number of variates every sample so that runs stay aligned: a normal
        # pair (noise), then three uniforms (outlier or not, its direction, dropout or not),
        # the numbers rng.normal(0, 1, 2), rng.random(), rng.uniform(0, 2 pi), rng.random() give
        g_u, g_v = rng.standard_normal(2).tolist()
        jump, turn, drop = rng.random(3).tolist()
        if drop < self.dropout_prob:
            return np.full(2, np.nan)
        u, v = u + g_u * self.noise_px, v + g_v * self.noise_px
        if jump < self.outlier_prob:
            angle = 2.0 * math.pi * turn
            u, v = u + self.outlier_px * math.cos(angle), v + self.outlier_px * math.sin(angle)
        return np.array([u, v])


def _two_floats(name: str, value: ArrayLike, shape: tuple[int, ...] | None = None,
                size: int | None = None) -> tuple[float, float]:
    """``check_array(name, value, shape, size=size)`` (two entries) as two floats; a finite
    float64 array (2,), the simulation's own, takes a fast path (the same numbers)."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (2,):
        a, b = value.tolist()
        if math.isfinite(a) and math.isfinite(b):
            return a, b
    a, b = check_array(name, value, shape, size=size).tolist()
    return a, b


@dataclass(frozen=True)
class FloorDetector:
    """What the detector does with a marker ``height_m`` above the floor: its image point,
    back-projected on the plane z = h through ``camera`` (the calibration the detector has,
    i.e. the controller's model camera), gives the point above the axle's floor point,
    which eq. (2) projects: the image point of the floor point, free of the parallax (as
    far as the calibration is right)."""

    camera: Camera
    height_m: float
    raised: Camera = field(init=False, repr=False)  # the camera of the plane z = h

    def __post_init__(self) -> None:
        check_instance("camera", self.camera, Camera)
        object.__setattr__(self, "height_m", check_real("height_m", self.height_m, 0.0,
                                                        MAX_MARKER_HEIGHT_M))
        object.__setattr__(self, "raised", self.camera.raised(self.height_m))

    def floor_px(self, marker_px: FloatArray) -> FloatArray:
        """The floor point's image point for the marker's (NaN stays NaN: not detected)."""
        if self.height_m == 0.0 or not bool(np.all(np.isfinite(marker_px))):
            return marker_px
        a, b, c = self.raised.horizon_line
        if not a * marker_px[0] + b * marker_px[1] + c > 0:
            return np.full(2, np.nan)  # on or above the plane's horizon: no point of it
        p = self.raised.back_project(marker_px, check=False)
        return self.camera.project(p, check=False)


class Process:
    """The true robot and camera; ``advance`` integrates eq. (1) exactly over Te, or, with a
    ``plant`` off the unicycle (slip, lag, delay, ...), through ``sim/plant.py``."""

    def __init__(self, camera: Camera, x0_m_rad: ArrayLike, Te_s: float,
                 actuator: KheperaActuator | None = None,
                 measurement: MeasurementModel | None = None, delay_steps: int = 0,
                 plant: PlantModel | None = None,
                 detector: FloorDetector | None = None) -> None:
        self.camera: Camera = check_instance("camera", camera, Camera)
        self.detector = check_instance("detector", detector, FloorDetector, allow_none=True)
        self.x = check_array("x0_m_rad", x0_m_rad, size=3)
        try:
            camera.project(self.x[:2])
        except ValueError as exc:
            raise ValueError(f"x0_m_rad: {exc}") from None
        self.Te_s = check_real("Te_s", Te_s, 0.0, strict_min=True)
        self.actuator = check_instance("actuator", actuator, KheperaActuator, allow_none=True)
        self.measurement = check_instance("measurement", measurement, MeasurementModel,
                                          allow_none=True) or MeasurementModel()
        self.delay_steps = check_int("delay_steps", delay_steps, 0, 1)
        self._pending = (0.0, 0.0)  # command (v, w) waiting one sample (delay)
        self.plant = check_instance("plant", plant, PlantModel, allow_none=True)
        self._plant_state = plant.initial_state() if plant is not None else None
        self.ground_command = np.zeros(2)  # the plant's mean (v, w) on the floor last period
        # the camera as it sees the marker (its height: parallax); the error is judged on
        # the axle's floor point, the measurement is of the marker
        self.marker_camera = (plant_model.marker_camera(camera, plant.marker_height_m)
                              if plant is not None else camera)

    @property
    def image_px(self) -> FloatArray:
        """True image point of the robot's axle middle."""
        return self.camera.project(self.x[:2])

    def measure(self, rng: np.random.Generator) -> FloatArray:
        """The measured image point (noise, outliers, dropouts drawn from ``rng``) of the
        marker (the axle's floor point when it is on the floor)."""
        return self.observe(self.image_px, rng)

    def observe(self, floor_image_px: FloatArray, rng: np.random.Generator) -> FloatArray:
        """What the detector reports, given the axle floor point's true image point: the
        marker's image point measured (noise, outliers, dropouts) and corrected for its
        height (``detect``); NaN when the marker is not seen (at or behind the camera's
        plane), the same variates drawn, so that runs stay aligned."""
        marker_px = self.marker_image_px(floor_image_px)
        if bool(np.all(np.isfinite(marker_px))):
            return self.detect(self.measurement.measure(marker_px, rng))
        self.measurement.measure(floor_image_px, rng)
        return marker_px

    def detect(self, marker_px: FloatArray) -> FloatArray:
        """What the detector reports for the marker's measured image point: the floor
        point's, when it is told the marker's height (``FloorDetector``)."""
        return marker_px if self.detector is None else self.detector.floor_px(marker_px)

    def marker_image_px(self, floor_image_px: FloatArray) -> FloatArray:
        """The marker's true image point, given the axle floor point's (the same when the
        marker is on the floor)."""
        if self.marker_camera is self.camera:
            return floor_image_px
        uv, depth = self.marker_camera.image_and_depth(self.x[:2])
        # a marker at or behind the camera's plane is not seen (the run then ends on the
        # floor point's own check, as without the height)
        return uv if depth > MIN_DEPTH_M and bool(np.all(np.isfinite(uv))) else np.full(2, np.nan)

    def advance(self, u_sent: ArrayLike) -> FloatArray:
        """Apply the command sent at k over [k, k+1); returns what the robot executed."""
        v, w = _two_floats("u_sent", u_sent, size=2)
        if self.delay_steps:
            (v, w), self._pending = self._pending, (v, w)
        if self.actuator is not None:
            v, w = self.actuator.executed_of(v, w)
        executed = np.array([v, w])
        if self.plant is not None and self._plant_state is not None:
            # what the robot acknowledges is the command; what it does on the floor (slip,
            # lag, delay) is the plant's, unknown to the controller (kept for the logs)
            self.x, self._plant_state, self.ground_command = plant_model.advance(
                self.plant, self._plant_state, self.x, executed, self.Te_s)
            return executed
        self.x = unicycle.step_exact(self.x, executed, self.Te_s, check=False)
        return executed
