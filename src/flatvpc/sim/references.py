"""Reference trajectories in the image: ``image_d(t)`` as a callable of time (s) -> px."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.models.camera import Camera

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class FloorCircleReference:
    """The image of a floor circle run at constant angular rate (trackable by construction
    when ``radius_m * |omega_radps|`` and ``|omega_radps|`` are within the robot's limits)."""

    camera: Camera
    center_m: tuple[float, float]
    radius_m: float
    omega_radps: float
    phase_rad: float = 0.0

    def floor_m(self, t_s: ArrayLike) -> FloatArray:
        a = self.phase_rad + self.omega_radps * np.asarray(t_s, dtype=float)
        return np.stack((self.center_m[0] + self.radius_m * np.cos(a),
                         self.center_m[1] + self.radius_m * np.sin(a)), axis=-1)

    def __call__(self, t_s: ArrayLike) -> FloatArray:
        return self.camera.project(self.floor_m(t_s))
