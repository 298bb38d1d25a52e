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
        v, w = check_array("u", u, size=2).tolist()
        return np.array(self.wheel_speeds_of(v, w))

    def wheel_speeds_of(self, v_mps: float, w_radps: float) -> tuple[float, float]:
        """``wheel_speeds`` of one command given as two finite floats (no argument checks:
        the simulation's own commands), in scalar arithmetic: the same numbers."""
        half = 0.5 * self.wheel_base_m * w_radps
        left, right = v_mps - half, v_mps + half
        peak = max(abs(left), abs(right))
        if peak > self.wheel_max_mps:
            scale = self.wheel_max_mps / peak
            left, right = left * scale, right * scale
        if self.quantise:
            top = float(math.floor(self.wheel_max_mps / self.pulse_mps + 1e-9))  # whole pulses
            # round half to even and clip to +-top, keeping the sign of a zero (as np.round)
            left = math.copysign(min(float(round(abs(left) / self.pulse_mps)), top), left)
            right = math.copysign(min(float(round(abs(right) / self.pulse_mps)), top), right)
            left, right = left * self.pulse_mps, right * self.pulse_mps
        return left, right

    def pulses(self, u: ArrayLike) -> tuple[int, int]:
        """Integer (left, right) speed in pulses, as the ``D,l,r`` command sends them."""
        left, right = self.wheel_speeds(u) / self.pulse_mps
        return round(float(left)), round(float(right))

    def executed(self, u: ArrayLike) -> FloatArray:
        """The unicycle command the robot really executes for ``u``."""
        v, w = check_array("u", u, size=2).tolist()
        return np.array(self.executed_of(v, w))

    def executed_of(self, v_mps: float, w_radps: float) -> tuple[float, float]:
        """``executed`` of one command given as two finite floats (no argument checks)."""
        left, right = self.wheel_speeds_of(v_mps, w_radps)
        return 0.5 * (left + right), (right - left) / self.wheel_base_m
