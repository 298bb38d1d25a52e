"""An extended Kalman filter on the robot's posture and its slow kinematic errors.

State ``z = (x, y, theta, s_v, s_w, b_w)``: the posture (m, rad), a scale on v, a scale on w
and a bias on w (rad/s): the robot executes ``(s_v v, s_w w + b_w)`` when commanded
``(v, w)``. Slip, wheel radii and a heading drift all show up there, and a constant error
of either kind is what makes the paper's IMC drift.

* **prediction**: the exact arc of eq. (1) over Te with the executed command, its Jacobian
  from ``unicycle.step_exact_jacobians`` (posture and command) by the chain rule through
  the scales and the bias; process noise per second of a random walk on every state;
* **update**: the image point through the (model) camera, eq. (2), its Jacobian from
  ``Camera.project_jacobian``; the Joseph form keeps P symmetric positive; a measurement
  whose normalised innovation is beyond the 99.9 % chi-square bound is rejected (an
  outlier, a false detection), and counted.

The heading is observable only through motion: from rest the filter keeps its prior on
theta, and corrects it once the robot moves (the image point's direction of travel).

Why an EKF: the model is smooth and only mildly nonlinear over one period; its
Jacobians exist in closed form in the package already, and 6 states cost a few dozen
small array operations per period (measured in ``docs/robustness.md``). An UKF would
need 13 sigma-point projections for the same; moving-horizon estimation on the SQP would
add an optimisation per period.
"""

from __future__ import annotations

import numpy as np

from flatvpc.control.options import EstimatorNoise
from flatvpc.models import unicycle
from flatvpc.models.camera import Camera
from flatvpc.types import Command, FloatArray, Posture, Px2

#: 99.9 % quantile of the chi-square distribution with 2 degrees of freedom.
CHI2_2_999 = 13.815510557964274
#: Indices of the parameters in the state.
S_V, S_W, B_W = 3, 4, 5


def prior(noise: EstimatorNoise) -> FloatArray:
    """The initial covariance (6, 6), diagonal."""
    sd = [noise.prior_xy_m] * 2 + [noise.prior_theta_rad] + [noise.prior_scale] * 2 + [
        noise.prior_bias_radps]
    return np.diag(np.square(sd))


def walk(noise: EstimatorNoise, dt_s: float) -> FloatArray:
    """The process noise over ``dt_s`` (6, 6), diagonal."""
    sd = [noise.walk_xy_m] * 2 + [noise.walk_theta_rad] + [noise.walk_scale] * 2 + [
        noise.walk_bias_radps]
    return np.diag(np.square(sd) * dt_s)


def executed(z: FloatArray, u: Command) -> Command:
    """What the robot executes for the command ``u`` under the state's scales and bias."""
    return np.array([z[S_V] * u[0], z[S_W] * u[1] + z[B_W]])


def transition(z: FloatArray, u: Command, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """The state after ``dt_s`` with the command ``u`` held, and its Jacobian (6, 6)."""
    ue = executed(z, u)
    x_next, A, B = unicycle.step_exact_jacobians(z[:3], ue, dt_s)
    F = np.eye(6)
    F[:3, :3] = A
    # d(executed)/d(s_v, s_w, b_w) = [[v, 0, 0], [0, w, 1]]
    F[:3, S_V] = B[:, 0] * u[0]
    F[:3, S_W] = B[:, 1] * u[1]
    F[:3, B_W] = B[:, 1]
    return np.concatenate((x_next, z[3:])), F


def observation(z: FloatArray, camera: Camera) -> tuple[Px2, FloatArray]:
    """The image point the state predicts (eq. 2) and its Jacobian (2, 6)."""
    uv, J = camera.project_jacobian(z[:2])
    H = np.zeros((2, 6))
    H[:, :2] = J
    return uv, H


def predict(z: FloatArray, P: FloatArray, u: Command, dt_s: float,
            noise: EstimatorNoise) -> tuple[FloatArray, FloatArray]:
    """The EKF's time update over ``dt_s``."""
    z_next, F = transition(z, u, dt_s)
    return z_next, F @ P @ F.T + walk(noise, dt_s)


def update(z: FloatArray, P: FloatArray, y_px: Px2, camera: Camera,
           noise: EstimatorNoise) -> tuple[FloatArray, FloatArray, float]:
    """The EKF's measurement update (Joseph form); returns the normalised innovation
    squared (NIS) too. A measurement beyond the chi-square gate leaves the state as it was."""
    uv, H = observation(z, camera)
    r = np.asarray(y_px, dtype=np.float64) - uv
    S = H @ P @ H.T + noise.meas_px**2 * np.eye(2)
    nis = float(r @ np.linalg.solve(S, r))
    if nis > CHI2_2_999:
        return z, P, nis
    K = np.linalg.solve(S, H @ P).T  # P H' S^-1 (S and P symmetric)
    z_new = z + K @ r
    I_KH = np.eye(6) - K @ H
    P_new = I_KH @ P @ I_KH.T + noise.meas_px**2 * (K @ K.T)
    return z_new, P_new, nis


def initial(posture: Posture) -> FloatArray:
    """The state at a posture with the nominal robot (scales 1, no bias)."""
    return np.array([*np.asarray(posture, dtype=np.float64), 1.0, 1.0, 0.0])


class EKF:
    """The filter's state between periods (``Estimator``)."""

    def __init__(self, camera: Camera, posture: Posture, noise: EstimatorNoise | None = None) -> None:
        self.camera = camera
        self.noise = noise or EstimatorNoise()
        self.reset(posture)

    def reset(self, posture: Posture) -> None:
        self.z, self.P = initial(posture), prior(self.noise)
        self.rejected = 0  # measurements the gate rejected
        self.last_nis = float("nan")

    def predict(self, u_sent: Command, dt_s: float) -> None:
        self.z, self.P = predict(self.z, self.P, u_sent, dt_s, self.noise)

    def update(self, y_px: Px2) -> bool:
        """Correct from the measured image point; False when it was rejected (gate)."""
        self.z, self.P, self.last_nis = update(self.z, self.P, y_px, self.camera, self.noise)
        accepted = self.last_nis <= CHI2_2_999
        self.rejected += not accepted
        return accepted

    @property
    def posture(self) -> Posture:
        return self.z[:3].copy()

    @property
    def parameters(self) -> FloatArray:
        """(s_v, s_w, b_w)."""
        return self.z[3:].copy()
