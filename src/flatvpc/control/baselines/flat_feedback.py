"""``"flat_feedback"``: the linearising feedback of eq. (18) with a PD law on the Brunovsky
model — the unconstrained tracker that flatness gives without MPC (as in Rao et al. 2003,
cited by the paper).

With the flat output ``z = y_m`` (px), eq. (18) makes the system the double integrator
``z'' = V`` (eq. 19-20). The PD law with the reference's image acceleration fed forward,

    V = z_ref'' + Kd (z_ref' - z') + Kp (z_ref - z),

gives the error dynamics ``e'' + Kd e' + Kp e = 0`` (critically damped for
``Kd = 2 sqrt(Kp)``). As Flat-MPC does:

* the loop is the IMC one: ``z_ref`` is the internal model's target ``image_d - d`` over the
  horizon, and ``z_ref``, ``z_ref'``, ``z_ref''`` at the current sample come from finite
  differences of it (``ReferenceFit``);
* the flat state is the internal model's: ``z = y_m``, ``z' = J_H(p_m) v0 (cos th, sin th)``
  (``flatness.flat_from_state``) with ``v0`` the speed running now, or at rest (where the
  flat inverse is singular, ``det M = v det J_H``) the creeping speed ``+-v_start_mps``
  towards the target; at rest within ``rest_tolerance_px`` of the target the robot stays.

The commands come from the inverse of eq. (18) (``flatness.linearising_feedback``):
``(v', w)`` such that ``z'' = V`` at the current posture and speed, and ``v = v0 + Te v'``
(the dynamic extension of the unicycle by its speed, integrated over the period), then the
same saturation as the VPC's (``config.limits.clip``: amplitude and, when given, rate; the
speed integrator is the saturated command, so it cannot wind up). Visibility is ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike

from flatvpc.control.baselines import BaselineController, BaselineSpec, Sample
from flatvpc.control.config import VPCConfig
from flatvpc.control.predictors.flat import start_speed
from flatvpc.models import flatness
from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_instance
from flatvpc.types import Command, Posture, Px2


def pd_acceleration(z: Px2, dz: Px2, z_ref: Px2, dz_ref: Px2, ddz_ref: Px2,
                    Kp: float, Kd: float) -> Px2:
    """``V = z_ref'' + Kd (z_ref' - z') + Kp (z_ref - z)`` (px/s^2)."""
    V: Px2 = ddz_ref + Kd * (dz_ref - dz) + Kp * (z_ref - z)
    return V


def flat_command(camera: Camera, posture: Posture, v0_mps: float, V_pxps2: Px2,
                 Te_s: float) -> Command:
    """The command that makes the image acceleration ``V`` at ``posture`` and speed
    ``v0_mps`` (eq. 18 inverted), ``(v0 + Te v', w)``; ``FlatSingularityError`` (a
    ``ValueError``) at ``v0 = 0``."""
    dv, w = flatness.linearising_feedback(camera, posture, v0_mps, V_pxps2, v_eps_mps=0.0)
    return np.array([v0_mps + Te_s * float(dv), float(w)])


@dataclass(frozen=True)
class FlatFeedbackModel(BaselineSpec):
    """The flatness-based PD tracker (module docstring). ``Kp_per_s2``, ``Kd_per_s``: the PD
    gains on the image error (1/s^2, 1/s); ``v_start_mps``: the creeping speed at rest;
    ``rest_tolerance_px``: at rest and within this of the target, the robot stays at rest
    (Flat-MPC's options of the same names, with its defaults).

    The default gains are measured (``benchmarks/baselines.py``, exp1-exp3, seeds 1-2) over
    critically damped pairs ``Kp = wn^2, Kd = 2 wn``: the error after the transient falls
    up to wn = 5 rad/s (exp1: 0.84 px rms at wn = 2, 0.26 at 4, 0.23 at 5; exp2: 2.9, 1.5,
    1.35) and the loop diverges on exp2 (20 % focal error) from wn = 8 (wn Te = 0.8). wn = 4
    (Kp = 16, Kd = 8) keeps a factor 2 from that and is within 0.2 px of the best.
    """

    name: ClassVar[str] = "flat_feedback"
    Kp_per_s2: float = 16.0
    Kd_per_s: float = 8.0
    v_start_mps: float = 0.01
    rest_tolerance_px: float = 1.0

    positive: ClassVar[tuple[str, ...]] = ("Kp_per_s2", "Kd_per_s", "v_start_mps", "rest_tolerance_px")

    def __post_init__(self) -> None:
        self._check_positive()


class FlatFeedbackController(BaselineController):
    """The PD law on the flat output through eq. (18), saturated (module docstring).

    Memory between samples: the direction of motion (+1 forward), kept at rest so that
    measurement noise cannot flip it back and forth (as Flat-MPC's)."""

    def __init__(self, config: VPCConfig, camera: Camera, x0_m_rad: ArrayLike,
                 u_prev: ArrayLike = (0.0, 0.0)) -> None:
        self.spec: FlatFeedbackModel = check_instance("config.model", config.model,
                                                      FlatFeedbackModel)
        super().__init__(config, camera, x0_m_rad, u_prev)

    def _reset_memory(self) -> None:
        self._direction = 1.0

    def _speed(self, sample: Sample) -> tuple[float, float]:
        """Flat-MPC's rule for the speed of the flat state and the direction of motion."""
        return start_speed(self.camera, sample.x_start, float(sample.u_prev[0]),
                           sample.target_px[0], self._direction, self.spec.v_start_mps,
                           self.config.Te_s)

    def _command(self, sample: Sample) -> Command:
        x, spec = sample.x_start, self.spec
        target = sample.target_px
        if (abs(sample.u_prev[0]) < spec.v_start_mps
                and np.abs(target - sample.y_m_px).max() <= spec.rest_tolerance_px):
            return np.zeros(2)  # at rest on the target: stay at rest
        v0, direction = self._speed(sample)
        z, dz, _ = flatness.flat_from_state(self.camera, x, v0, float(sample.u_prev[1]), 0.0)
        z_ref, dz_ref, ddz_ref = self.fit.at_start(target)
        V = pd_acceleration(z, dz, z_ref, dz_ref, ddz_ref, spec.Kp_per_s2, spec.Kd_per_s)
        u = flat_command(self.camera, x, v0, V, self.config.Te_s)
        self._direction = direction
        return u


__all__ = ["FlatFeedbackController", "FlatFeedbackModel", "flat_command", "pd_acceleration"]


FlatFeedbackModel.controller = FlatFeedbackController
