"""A plant that is off its model: what a real two-wheel robot does with a command.

The controller's model is the unicycle of eq. (1) executing every command exactly. A real
robot does not: its wheels slip (a wheel's ground speed is a fraction of its rim speed),
their radii are not the nominal ones, its gyro-free heading drifts (a bias on w), its
motors reach a new speed only after a lag, its link delays each command by whole periods,
and the camera sees a marker above the floor, not the axle's floor point (parallax).

``PlantModel`` holds those errors; ``PlantState`` what the robot remembers between periods
(the wheels' present speeds, the commands still in transit). ``advance`` integrates the
robot over one period: each wheel's speed follows its command through a first-order lag
(exact exponential), the ground speeds give (v, w), and the posture is integrated with
``substeps`` exact arcs at each substep's mean speeds (so the heading is exact; tested
against a far finer integration).
All functions are pure: they return new states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flatvpc.models import unicycle
from flatvpc.models.camera import MAX_MARKER_HEIGHT_M, Camera
from flatvpc.models.checks import check_int, check_real
from flatvpc.types import Command, FloatArray, Posture

#: The longest transport delay, in periods.
MAX_DELAY_STEPS = 5


@dataclass(frozen=True)
class PlantModel:
    """How the robot differs from the unicycle: per-wheel slip (the share of the rim speed
    lost, 0..0.5), a wheel-radius scale (both wheels), a bias on w (rad/s), a first-order
    motor lag (s, 0: none), a transport delay (whole periods), the marker's height above
    the floor (m: its image point is seen with parallax), and the wheel base (m)."""

    slip_left: float = 0.0
    slip_right: float = 0.0
    radius_scale: float = 1.0
    w_bias_radps: float = 0.0
    motor_lag_s: float = 0.0
    delay_steps: int = 0
    marker_height_m: float = 0.0
    wheel_base_m: float = 0.052

    def __post_init__(self) -> None:
        for name in ("slip_left", "slip_right"):
            object.__setattr__(self, name, check_real(name, getattr(self, name), 0.0, 0.5))
        checks = (("radius_scale", 0.5, 1.5), ("w_bias_radps", -1.0, 1.0),
                  ("motor_lag_s", 0.0, 1.0), ("marker_height_m", 0.0, MAX_MARKER_HEIGHT_M),
                  ("wheel_base_m", 1e-3, 2.0))
        for name, lo, hi in checks:
            object.__setattr__(self, name, check_real(name, getattr(self, name), lo, hi))
        object.__setattr__(self, "delay_steps",
                           check_int("delay_steps", self.delay_steps, 0, MAX_DELAY_STEPS))

    @property
    def is_exact(self) -> bool:
        """No error at all: the plant is the controller's own unicycle."""
        return self == PlantModel(wheel_base_m=self.wheel_base_m)

    def initial_state(self) -> PlantState:
        """At rest, with the links' queue full of stops."""
        return PlantState(np.zeros(2), tuple((0.0, 0.0) for _ in range(self.delay_steps)))


@dataclass(frozen=True)
class PlantState:
    """The wheels' rim speeds now (left, right, m/s) and the commands in transit, oldest
    first (``delay_steps`` of them)."""

    wheels_mps: FloatArray
    in_transit: tuple[tuple[float, float], ...]


def wheel_commands(plant: PlantModel, u: Command) -> FloatArray:
    """(left, right) rim speeds that the unicycle command ``u = (v, w)`` asks for."""
    half = 0.5 * plant.wheel_base_m * float(u[1])
    return np.array([float(u[0]) - half, float(u[0]) + half])


def ground_command(plant: PlantModel, wheels_mps: FloatArray) -> Command:
    """The unicycle (v, w) that rim speeds give on the ground: slip and radius scale each
    wheel's speed, the heading has its bias."""
    grip = plant.radius_scale * np.array([1.0 - plant.slip_left, 1.0 - plant.slip_right])
    left, right = (grip * wheels_mps).tolist()
    return np.array([0.5 * (left + right),
                     (right - left) / plant.wheel_base_m + plant.w_bias_radps])


def _lagged(plant: PlantModel, start: FloatArray, target: FloatArray, t_s: float) -> FloatArray:
    """The rim speeds ``t_s`` after ``start`` while commanded ``target`` (exact first order)."""
    if plant.motor_lag_s == 0.0:
        return target.copy()
    return target + (start - target) * math.exp(-t_s / plant.motor_lag_s)


def _lagged_mean(plant: PlantModel, start: FloatArray, target: FloatArray, t0_s: float,
                 h_s: float) -> FloatArray:
    """The rim speeds' mean over [t0, t0 + h] (the exact integral of the exponential), so
    that each substep's distance and turn are exact."""
    tau = plant.motor_lag_s
    if tau == 0.0:
        return target.copy()
    decay = tau / h_s * (math.exp(-t0_s / tau) - math.exp(-(t0_s + h_s) / tau))
    return target + (start - target) * decay


def advance(plant: PlantModel, state: PlantState, x: Posture, u_sent: Command, Te_s: float,
            substeps: int = 20) -> tuple[Posture, PlantState, Command]:
    """One period: the command sent now enters the link, the one leaving it drives the
    wheels; returns the posture after ``Te_s``, the new state, and the mean executed
    (v, w) over the period (what odometry would report)."""
    queue = (*state.in_transit, (float(u_sent[0]), float(u_sent[1])))
    acting, queue = queue[0], queue[1:]
    target = wheel_commands(plant, np.asarray(acting))
    h = Te_s / substeps
    wheels, xk = state.wheels_mps, np.asarray(x, dtype=np.float64)
    mean = np.zeros(2)
    for i in range(substeps):
        u_mid = ground_command(plant, _lagged_mean(plant, wheels, target, i * h, h))
        xk = unicycle.step_exact(xk, u_mid, h, check=False)
        mean += u_mid / substeps
    wheels = _lagged(plant, wheels, target, Te_s)
    return xk, PlantState(wheels, queue), mean


def marker_camera(camera: Camera, height_m: float) -> Camera:
    """The camera as it sees points ``height_m`` above the floor (``Camera.raised``)."""
    return camera.raised(height_m)
