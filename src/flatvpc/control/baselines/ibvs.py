"""``"ibvs"``: classical image-based visual servoing of the robot seen by a fixed camera.

The textbook law (Chaumette & Hutchinson, "Visual servo control, Part I: Basic
approaches", IEEE Robotics & Automation Magazine 13(4):82-90, 2006): with the feature
``s``, its desired value ``s*`` and the interaction matrix ``L`` of ``s_dot = L u``,

    e = s - s*,    u = L^-1 (s*_dot - lambda e),

so that ``e_dot = -lambda e``; ``s*_dot`` is the feed-forward of a moving target ("Part II:
Advanced approaches", IEEE RAM 14(1):109-118, 2007, target tracking). Here the camera is
fixed (eye-to-hand) and the robot moves on the floor, so the image velocity of a floor
point ``P`` is ``J_H(P) P_dot``, with ``J_H`` the Jacobian of the floor-to-image homography
(eq. 12) — the point's interaction matrix restricted to the floor.

**Which point.** The axle's midpoint, whose image is the tracked output y_m, does not move
under w: ``s_dot = J_H(p) (cos th, sin th) v`` has rank 1 in ``(v, w)``. The standard remedy
(input-output linearisation of the unicycle through an off-axle point: Siciliano, Sciavicco,
Villani & Oriolo, "Robotics: Modelling, Planning and Control", Springer 2009, sec. 11.6.2)
is the point ``P = p + d (cos th, sin th)`` at the look-ahead distance ``d`` ahead of the
axle, whose floor velocity is ``[cos th, -d sin th; sin th, d cos th] (v, w)``. The feature
is its image ``s = H(P)`` and

    L = J_H(P) [[cos th, -d sin th], [sin th, d cos th]]      (det L = d det J_H),

invertible for any ``d > 0`` (``interaction_matrix``). ``s`` is what a marker at ``P``
would show: it is rebuilt from the measured image point y_p(k) (back-projected with the
controller's camera) and the heading of the internal model (the unicycle driven by the
commands applied, as in the IMC loop). Its desired value is the image of the reference's
own look-ahead point, ``s*(t) = H(G(r(t)) + d t_r(t))`` with ``t_r`` the unit direction of
the reference's floor velocity (the robot's heading when the reference stands still): when
the robot is on the reference, heading along it, ``s = s*``. ``s*`` and ``s*_dot`` at the
current sample come from finite differences of the reference horizon (``ReferenceFit``).

The command is then saturated exactly as the VPC's (``config.limits.clip``: amplitude and,
when given, rate). Nothing handles visibility: image bounds and forbidden areas are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, cast

import numpy as np
from numpy.typing import ArrayLike

from flatvpc.control.baselines import BaselineController, BaselineSpec, Sample
from flatvpc.control.config import VPCConfig
from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_instance
from flatvpc.types import Command, FloatArray, Posture, Px2, PxN2

#: Reference floor speeds (m/s) below this have no direction: the robot's heading is used.
STILL_MPS = 1e-6


def lookahead_point(posture: Posture, lookahead_m: float) -> FloatArray:
    """The floor point ``p + d (cos th, sin th)`` (2,) at ``d`` ahead of the axle."""
    th = float(posture[2])
    ahead: FloatArray = (np.asarray(posture[:2], dtype=float)
                         + lookahead_m * np.array([np.cos(th), np.sin(th)]))
    return ahead


def interaction_matrix(camera: Camera, posture: Posture,
                       lookahead_m: float) -> tuple[Px2, FloatArray]:
    """The feature ``s`` (2,) — the image of the look-ahead point — and its interaction
    matrix ``L`` (2, 2) with respect to ``(v, w)``: ``s_dot = L (v, w)`` (see the module
    docstring); ``ValueError`` when the point is behind the camera."""
    th = float(posture[2])
    c, s = np.cos(th), np.sin(th)
    q, J = camera.project_jacobian(lookahead_point(posture, lookahead_m))
    K = np.array([[c, -lookahead_m * s], [s, lookahead_m * c]])
    return q, J @ K


@dataclass(frozen=True)
class IBVSModel(BaselineSpec):
    """Classical IBVS (module docstring). ``gain_per_s``: lambda, the error's decay rate
    (1/s, ``lambda Te < 1`` for a monotone discrete decay, < 2 for a stable one);
    ``lookahead_m``: ``d``, the distance of the servoed point ahead of the axle (m).

    The defaults are measured (``benchmarks/baselines.py``, exp1-exp3, seeds 1-2): the error
    after the transient falls with lambda up to about 5/s (exp2's 20 % focal error scales
    the image velocity the command produces, which leaves a lag of about |r'| 0.2 / lambda)
    and then rises again with the noise the gain lets through (exp1: 0.23 px rms at 3-5/s,
    0.29 at 8/s); d = 0.02-0.05 m changes little (the robot's radius is 0.035 m): a larger d
    lets the axle cut the reference's turns more (exp2: 1.8 px rms at 0.03 m, 2.1 at 0.05 m,
    3.4 at 0.12 m), a smaller one turns image noise into larger turn rates (w ~ lateral
    error / d). lambda = 5/s (lambda Te = 0.5, a quarter of the stability limit) and
    d = 0.03 m.
    """

    name: ClassVar[str] = "ibvs"
    gain_per_s: float = 5.0
    lookahead_m: float = 0.03

    positive: ClassVar[tuple[str, ...]] = ("gain_per_s", "lookahead_m")

    def __post_init__(self) -> None:
        self._check_positive()


class IBVSController(BaselineController):
    """``u = L^-1 (s*_dot - lambda (s - s*))``, saturated (module docstring)."""

    def __init__(self, config: VPCConfig, camera: Camera, x0_m_rad: ArrayLike,
                 u_prev: ArrayLike = (0.0, 0.0)) -> None:
        self.spec: IBVSModel = check_instance("config.model", config.model, IBVSModel)
        if self.spec.gain_per_s * config.Te_s >= 2.0:
            raise ValueError(f"gain_per_s must be < 2 / Te_s = {2.0 / config.Te_s:g} (the "
                             f"discrete error decay 1 - gain Te is unstable), got "
                             f"{self.spec.gain_per_s:g}")
        super().__init__(config, camera, x0_m_rad, u_prev)

    def robot_floor_point(self, sample: Sample) -> FloatArray:
        """The axle's floor point where the command takes effect: the measured (or IMC
        estimated) image point back-projected, moved as the internal model moves over the
        lead; the internal model's own when the point is not on the floor."""
        a, b, c = self.camera.horizon_line
        y = sample.y_hat_px
        if a * y[0] + b * y[1] + c > 0:
            p = self.camera.back_project(y, check=False)
            if np.all(np.isfinite(p)):
                return p + (sample.x_start[:2] - sample.x_now[:2])
        return sample.x_start[:2].copy()

    def desired_feature(self, reference_px: PxN2, heading_rad: float) -> tuple[Px2, Px2]:
        """``s*`` and ``s*_dot`` at the current sample from the reference horizon (module
        docstring); ``ValueError`` when the reference is not on the floor."""
        n = min(reference_px.shape[0], self.fit.n + 1)  # enough rows for the directions
        q = self.camera.back_project(reference_px[:n])  # raises above the horizon line
        d = self.spec.lookahead_m
        if n >= 2:
            dq = np.gradient(q, self.config.Te_s, axis=0, edge_order=2 if n >= 3 else 1)
        else:
            dq = np.zeros_like(q)
        speed = np.hypot(dq[:, 0], dq[:, 1])
        still = speed <= STILL_MPS
        tangent = np.where(still[:, None], np.array([np.cos(heading_rad), np.sin(heading_rad)]),
                           dq / np.where(still, 1.0, speed)[:, None])
        s_star = self.camera.project(q + d * tangent)
        s0, ds0, _ = self.fit.at_start(s_star)
        return s0, ds0

    def _command(self, sample: Sample) -> Command:
        th = float(sample.x_start[2])
        posture = np.array([*self.robot_floor_point(sample), th])
        s, L = interaction_matrix(self.camera, posture, self.spec.lookahead_m)
        s_star, ds_star = self.desired_feature(sample.reference_px, th)
        return cast(Command, np.linalg.solve(L, ds_star - self.spec.gain_per_s * (s - s_star)))


__all__ = ["IBVSController", "IBVSModel", "interaction_matrix", "lookahead_point"]


IBVSModel.controller = IBVSController
