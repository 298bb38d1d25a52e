"""Khepera II actuator: the unicycle command as the robot's two wheels execute it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.models.checks import check_array, check_instance, check_real

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class KheperaActuator:
    """Unicycle command -> wheel speeds (quantised, saturated) -> executed unicycle command.

    Khepera II: wheel base 52 mm, speeds in pulses of 8 mm/s. ``wheel_max_mps`` saturates
    each wheel; the ratio of the two wheel speeds is kept when saturating, so the path's
    curvature is preserved.
    """

    wheel_base_m: float = 0.052
    pulse_mps: float = 0.008
    wheel_max_mps: float = 1.0
    quantise: bool = True

    def __post_init__(self) -> None:
        for name in ("wheel_base_m", "pulse_mps", "wheel_max_mps"):
            object.__setattr__(self, name, check_real(name, getattr(self, name), 0.0,
                                                      strict_min=True))
        check_instance("quantise", self.quantise, bool | np.bool_)
        object.__setattr__(self, "quantise", bool(self.quantise))

    def wheel_speeds(self, u: ArrayLike) -> FloatArray:
        """(left, right) wheel speeds in m/s for ``u = (v, w)``, saturated and quantised."""
        v, w = (float(a) for a in check_array("u", u, size=2))
        half = 0.5 * self.wheel_base_m * w
        wheels = np.array([v - half, v + half])
        peak = float(np.abs(wheels).max())
        if peak > self.wheel_max_mps:
            wheels *= self.wheel_max_mps / peak
        if self.quantise:
            top = math.floor(self.wheel_max_mps / self.pulse_mps + 1e-9)  # whole pulses only
            wheels = np.clip(np.round(wheels / self.pulse_mps), -top, top) * self.pulse_mps
        return wheels

    def pulses(self, u: ArrayLike) -> tuple[int, int]:
        """Integer (left, right) speed in pulses, as the ``D,l,r`` command sends them."""
        left, right = self.wheel_speeds(u) / self.pulse_mps
        return round(float(left)), round(float(right))

    def executed(self, u: ArrayLike) -> FloatArray:
        """The unicycle command the robot really executes for ``u``."""
        left, right = self.wheel_speeds(u)
        return np.array([0.5 * (left + right), (right - left) / self.wheel_base_m])
