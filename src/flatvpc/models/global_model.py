"""Global model robot + camera, eq. (4)-(5): state ``(x, y, theta)``, input ``(v, w)``,
output ``y_m = (u_p, v_p)`` in pixels, discretised exactly over ``Te_s`` (zero-order hold).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.models import unicycle
from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_array, check_instance, check_real

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Rollout:
    """Prediction over a command sequence.

    ``states_m_rad``: postures at samples 0..Np, shape (..., Np+1, 3);
    ``uv_px``: image points at samples 1..Np, shape (..., Np, 2);
    ``duv_dU``: ``d uv_px[j] / d U[i]`` (zero for i > j: the prediction is causal),
    shape (..., Np, 2, Np, 2), or None when not asked for.
    """

    states_m_rad: FloatArray
    uv_px: FloatArray
    duv_dU: FloatArray | None = None


def output(camera: Camera, x: ArrayLike, check: bool = True) -> FloatArray:
    """Eq. (4): image point ``h(g(x))`` (..., 2) of the axle middle at posture ``x`` (..., 3)."""
    check_instance("camera", camera, Camera)
    x = check_array("x", x, finite=check)
    if x.ndim < 1 or x.shape[-1] != 3:
        raise ValueError(f"x (the state) must have shape (..., 3), got shape {x.shape}")
    return camera.project(x[..., :2], check=check)


def step(camera: Camera, x: ArrayLike, u: ArrayLike, Te_s: float) -> tuple[FloatArray, FloatArray]:
    """One exact sample: ``(x_{k+1}, y_m(k+1))``."""
    x_next = unicycle.step_exact(x, u, Te_s)
    return x_next, output(camera, x_next)


def _checked(camera: Camera, x0: ArrayLike, U: ArrayLike, Te_s: float
             ) -> tuple[FloatArray, FloatArray, float]:
    """``rollout``'s arguments checked; every error names the parameter."""
    check_instance("camera", camera, Camera)
    Te_s = check_real("Te_s", Te_s, 0.0, strict_min=True)
    x0, U = check_array("x0", x0), check_array("U", U)
    if x0.ndim < 1 or x0.shape[-1] != 3:
        raise ValueError(f"x0: the state must have 3 entries (x, y, theta), got shape {x0.shape}")
    if U.ndim < 2 or U.shape[-1] != 2:
        raise ValueError(f"U: the commands must have shape (..., Np, 2), got {U.shape}")
    return x0, U, Te_s


def rollout(camera: Camera, x0: ArrayLike, U: ArrayLike, Te_s: float,
            jacobian: bool = False) -> Rollout:
    """Predict the image trajectory for commands ``U`` (..., Np, 2) from ``x0`` (..., 3).

    The exact arcs are summed in closed form over the horizon: with
    ``theta_j = theta_0 + Te sum_{l<j} w_l`` and ``phi_j = theta_j + w_j Te / 2``, the chord of
    sample j is ``c_j = v_j Te sinc(w_j Te / 2)`` along ``phi_j`` and ``p_{j+1} = p_0 + sum c_l``.
    With ``jacobian`` the sensitivities follow from the same sums (``i <= j``):

    * ``dp_{j+1}/dv_i = Te sinc(a_i) (cos phi_i, sin phi_i)``,
    * ``dp_{j+1}/dw_i = dc_i/dw_i (cos, sin)(phi_i) + (Te/2) c_i (-sin, cos)(phi_i)
      + Te E (p_{j+1} - p_{i+1})`` with ``E`` the rotation by +90 degrees,

    and ``d uv_px[j] / dU = J_h(p_{j+1}) dp_{j+1}/dU``.
    """
    x0, U, Te_s = _checked(camera, x0, U, Te_s)
    Np = U.shape[-2]
    v, w = U[..., 0], U[..., 1]
    half = 0.5 * Te_s * w
    # the arguments are checked once above; the inner calls skip the checks (hot path)
    s = unicycle._sinc(half)
    turn = Te_s * w
    theta_end = x0[..., 2:3] + np.cumsum(turn, axis=-1)  # theta_{j+1}
    phi = theta_end - turn + half
    chord = v * Te_s * s
    c, sn = np.cos(phi), np.sin(phi)
    dx, dy = chord * c, chord * sn
    px = x0[..., 0:1] + np.cumsum(dx, axis=-1)  # x_{j+1}
    py = x0[..., 1:2] + np.cumsum(dy, axis=-1)
    batch = np.broadcast_shapes(x0.shape[:-1], U.shape[:-2])
    states = np.empty((*batch, Np + 1, 3))
    states[..., 0, :] = x0
    states[..., 1:, 0] = px
    states[..., 1:, 1] = py
    states[..., 1:, 2] = theta_end
    if not jacobian:
        return Rollout(states, camera.project(states[..., 1:, :2]))
    uv, Jh = camera.project_jacobian(states[..., 1:, :2])
    dchord_dw = v * Te_s * unicycle._dsinc(half) * 0.5 * Te_s
    causal = np.tril(np.ones((Np, Np)))  # [j, i] = 1 for i <= j
    dp = np.zeros((*batch, Np, 2, Np, 2))  # d p_{j+1}[a] / d U_i[b]
    dp[..., :, 0, :, 0] = causal * (Te_s * s * c)[..., None, :]
    dp[..., :, 1, :, 0] = causal * (Te_s * s * sn)[..., None, :]
    bx = dchord_dw * c - 0.5 * Te_s * dy
    by = dchord_dw * sn + 0.5 * Te_s * dx
    dp[..., :, 0, :, 1] = causal * (bx[..., None, :] - Te_s * (py[..., :, None] - py[..., None, :]))
    dp[..., :, 1, :, 1] = causal * (by[..., None, :] + Te_s * (px[..., :, None] - px[..., None, :]))
    duv = np.einsum("...jab,...jbic->...jaic", Jh, dp)
    return Rollout(states, uv, duv)


@dataclass(frozen=True)
class GlobalModel:
    """Eq. (4) bound to a camera and a sample time: a thin object over the functions above."""

    camera: Camera
    Te_s: float

    def __post_init__(self) -> None:
        check_instance("camera", self.camera, Camera)
        object.__setattr__(self, "Te_s", check_real("Te_s", self.Te_s, 0.0, strict_min=True))

    def output(self, x: ArrayLike) -> FloatArray:
        return output(self.camera, x)

    def step(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        return step(self.camera, x, u, self.Te_s)

    def rollout(self, x0: ArrayLike, U: ArrayLike, jacobian: bool = False) -> Rollout:
        return rollout(self.camera, x0, U, self.Te_s, jacobian)
