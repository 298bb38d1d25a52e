"""The process: the true robot (Khepera II actuator, exact unicycle) seen by the true camera,
with measurement noise, outliers, dropped detections and an optional one-sample delay.

Randomness comes only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.models import unicycle
from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_array, check_instance, check_int, check_real
from flatvpc.models.khepera import KheperaActuator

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
        uv_px = check_array("uv_px", uv_px, (2,))
        check_instance("rng", rng, np.random.Generator)
        # draw the same number of variates every sample so that runs stay aligned
        noise = rng.normal(0.0, 1.0, 2) * self.noise_px
        jump, angle, drop = rng.random(), rng.uniform(0.0, 2.0 * math.pi), rng.random()
        y = uv_px + noise
        if jump < self.outlier_prob:
            y = y + self.outlier_px * np.array([math.cos(angle), math.sin(angle)])
        if drop < self.dropout_prob:
            y = np.full(2, np.nan)
        return y


class Process:
    """The true robot and camera; ``advance`` integrates eq. (1) exactly over Te."""

    def __init__(self, camera: Camera, x0_m_rad: ArrayLike, Te_s: float,
                 actuator: KheperaActuator | None = None,
                 measurement: MeasurementModel | None = None, delay_steps: int = 0) -> None:
        self.camera: Camera = check_instance("camera", camera, Camera)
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
        self._pending = np.zeros(2)  # command waiting one sample (delay)

    @property
    def image_px(self) -> FloatArray:
        """True image point of the robot's axle middle."""
        return self.camera.project(self.x[:2])

    def measure(self, rng: np.random.Generator) -> FloatArray:
        """The measured image point (noise, outliers, dropouts drawn from ``rng``)."""
        return self.measurement.measure(self.image_px, rng)

    def advance(self, u_sent: ArrayLike) -> FloatArray:
        """Apply the command sent at k over [k, k+1); returns what the robot executed."""
        u = check_array("u_sent", u_sent, size=2)
        if self.delay_steps:
            u, self._pending = self._pending, u
        executed = self.actuator.executed(u) if self.actuator is not None else u
        self.x = unicycle.step_exact(self.x, executed, self.Te_s)
        return executed
