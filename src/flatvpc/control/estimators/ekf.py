"""An extended Kalman filter on the robot's posture and its slow kinematic errors.

State ``z = (x, y, theta, s_v, s_w, b_w)``: the posture (m, rad), a scale on v, a scale on w
and a bias on w (rad/s): the robot executes ``(s_v v, s_w w + b_w)`` when commanded
``(v, w)``. Slip, wheel radii and a heading drift all show up there, and a constant error
of either kind is what makes the paper's IMC drift.

* **prediction**: the exact arc of eq. (1) over Te with the executed command, its Jacobian
  by the chain rule through the scales and the bias; process noise per second of a random
  walk on every state;
* **update**: the image point through the (model) camera's homography, eq. (2), and,
  when the vision gives one, the floor heading (the marker's corners) with its innovation
  wrapped to (-pi, pi]; the Joseph form keeps P symmetric positive; a measurement whose
  normalised innovation is beyond the 99.9 % chi-square bound (2 dof for the point, 1 for
  the heading) is rejected (an outlier, a false detection), and counted.

The arithmetic is ``ekf_kernels``: small functions compiled with the control step, whose
Python code is also the pure-Python path (``compiled.twin.python_twin``); this module keeps
the filter's state between periods and calls one of them per period (``EKF.period``).

Without a heading measurement the heading is observable only through motion: from rest
the filter keeps its prior on theta, and corrects it once the robot moves (the image
point's direction of travel).

Why an EKF: the model is smooth and only mildly nonlinear over one period; its
Jacobians exist in closed form, and 6 states cost a few hundred multiplications per
period (measured in ``docs/robustness.md``). An UKF would need 13 sigma-point projections
for the same; moving-horizon estimation on the SQP would add an optimisation per period.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from flatvpc.control.compiled.twin import python_twin
from flatvpc.control.estimators import ekf_kernels as kernels
from flatvpc.control.estimators.ekf_kernels import (
    ABSENT,
    ACCEPTED,
    B_W,
    CHI2_1_999,
    CHI2_2_999,
    REJECTED,
    S_V,
    S_W,
)
from flatvpc.control.options import EstimatorNoise
from flatvpc.models.camera import Camera
from flatvpc.types import Command, FloatArray, Posture, Px2

__all__ = ["ABSENT", "ACCEPTED", "B_W", "CHI2_1_999", "CHI2_2_999", "EKF", "REJECTED", "S_V",
           "S_W", "initial", "prior", "walk", "walk_variances"]

_NAN2 = np.full(2, np.nan)  # no command sent yet, no image point measured


def prior(noise: EstimatorNoise) -> FloatArray:
    """The initial covariance (6, 6), diagonal."""
    sd = [noise.prior_xy_m] * 2 + [noise.prior_theta_rad] + [noise.prior_scale] * 2 + [
        noise.prior_bias_radps]
    return np.diag(np.square(sd))


def walk_variances(noise: EstimatorNoise) -> FloatArray:
    """The random walks' variances per second (6,): the process noise's diagonal over 1 s."""
    sd = [noise.walk_xy_m] * 2 + [noise.walk_theta_rad] + [noise.walk_scale] * 2 + [
        noise.walk_bias_radps]
    return np.square(np.array(sd, dtype=np.float64))


def walk(noise: EstimatorNoise, dt_s: float) -> FloatArray:
    """The process noise over ``dt_s`` (6, 6), diagonal."""
    return np.diag(walk_variances(noise) * dt_s)


def initial(posture: Posture) -> FloatArray:
    """The state at a posture with the nominal robot (scales 1, no bias)."""
    return np.array([*np.asarray(posture, dtype=np.float64), 1.0, 1.0, 0.0])


class EKF:
    """The filter's state between periods (``Estimator``)."""

    def __init__(self, camera: Camera, posture: Posture, noise: EstimatorNoise | None = None) -> None:
        self.camera = camera
        self.noise = noise or EstimatorNoise()
        # the kernel's own arrays: writable, contiguous float64 (its compiled signature)
        self._H = np.array(camera.H, dtype=np.float64, order="C")
        self._walk_var = walk_variances(self.noise)
        self._meas_var_px2 = self.noise.meas_px ** 2
        self._heading_var_rad2 = self.noise.heading_rad ** 2
        self._out = np.zeros(kernels.OUT_SIZE)
        self._python: Callable[..., None] = python_twin(kernels.ekf_period)
        self.reset(posture)

    def reset(self, posture: Posture) -> None:
        self.z, self.P = initial(posture), prior(self.noise)
        self.rejected = 0  # image points the gate rejected
        self.rejected_heading = 0  # headings the gate rejected
        self.last_nis = math.nan  # the last measured image point's NIS (NaN: none yet)
        self.last_nis_heading = math.nan  # the last measured heading's

    def period(self, u_sent: Command | None, dt_s: float, y_px: Px2 | None,
               heading_rad: float | None, compiled: bool = False) -> FloatArray:
        """One period: the time update over ``dt_s`` with ``u_sent`` (None: none sent
        yet), the update with the image point ``y_px`` and the heading (None or not
        finite: not measured). Returns the kernel's output buffer (``ekf_kernels.O_*``;
        overwritten by the next period). ``compiled``: with the compiled kernel, which the
        caller has found loaded (``ekf_kernels.loaded``); else (and by default) its Python
        twin, the same code."""
        out = self._out
        args: tuple[Any, ...] = (
            self.z, self.P, self._walk_var, self._meas_var_px2, self._heading_var_rad2,
            self._H, _NAN2 if u_sent is None else u_sent, dt_s,
            _NAN2 if y_px is None else y_px, math.nan if heading_rad is None else heading_rad,
            out)
        if not compiled:
            self._python(*args)
        else:
            kernel: Callable[..., None] = kernels.ekf_period
            try:
                kernel(*args)
            except TypeError:  # an argument of another type (int, strided): never compile
                kernel(*(np.require(a, np.float64, ("C", "W")) if isinstance(a, np.ndarray)
                         else float(a) for a in args))
        if out[kernels.O_IMAGE] != ABSENT:
            self.last_nis = float(out[kernels.O_NIS_PX])
            self.rejected += int(out[kernels.O_IMAGE] == REJECTED)
        if out[kernels.O_HEADING] != ABSENT:
            self.last_nis_heading = float(out[kernels.O_NIS_HEADING])
            self.rejected_heading += int(out[kernels.O_HEADING] == REJECTED)
        return out

    def predict(self, u_sent: Command, dt_s: float) -> None:
        """The time update over ``dt_s`` with the command ``u_sent`` held."""
        self.period(np.array(u_sent, dtype=np.float64), float(dt_s), None, None)

    def update(self, y_px: Px2 | None, heading_rad: float | None = None) -> bool:
        """Correct from the measured image point and/or heading (None or NaN: not
        measured); False when one of them was rejected (gate)."""
        y = None if y_px is None else np.array(y_px, dtype=np.float64)
        out = self.period(None, 0.0, y, None if heading_rad is None else float(heading_rad))
        return REJECTED not in (out[kernels.O_IMAGE], out[kernels.O_HEADING])

    @property
    def posture(self) -> Posture:
        return self.z[:3].copy()

    @property
    def parameters(self) -> FloatArray:
        """(s_v, s_w, b_w)."""
        return self.z[3:].copy()
