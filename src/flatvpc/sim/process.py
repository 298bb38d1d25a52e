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
        if not self.noise_px >= 0 or not self.outlier_px >= 0:
            raise ValueError("noise_px and outlier_px must be >= 0")
        for name in ("outlier_prob", "dropout_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")

    def measure(self, uv_px: FloatArray, rng: np.random.Generator) -> FloatArray:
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
        if delay_steps not in (0, 1):
            raise ValueError(f"delay_steps must be 0 or 1, got {delay_steps}")
        self.camera = camera
        self.x = np.asarray(x0_m_rad, dtype=float).reshape(3).copy()
        camera.project(self.x[:2])
        self.Te_s = Te_s
        self.actuator = actuator
        self.measurement = measurement or MeasurementModel()
        self.delay_steps = delay_steps
        self._pending = np.zeros(2)  # command waiting one sample (delay)

    @property
    def image_px(self) -> FloatArray:
        """True image point of the robot's axle middle."""
        return self.camera.project(self.x[:2])

    def measure(self, rng: np.random.Generator) -> FloatArray:
        return self.measurement.measure(self.image_px, rng)

    def advance(self, u_sent: ArrayLike) -> FloatArray:
        """Apply the command sent at k over [k, k+1); returns what the robot executed."""
        u = np.asarray(u_sent, dtype=float).reshape(2)
        if self.delay_steps:
            u, self._pending = self._pending, u
        executed = self.actuator.executed(u) if self.actuator is not None else u
        self.x = unicycle.step_exact(self.x, executed, self.Te_s)
        return executed
