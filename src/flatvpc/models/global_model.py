"""Global model robot + camera, eq. (4)-(5): state ``(x, y, theta)``, input ``(v, w)``,
output ``y_m = (u_p, v_p)`` in pixels, discretised exactly over ``Te_s`` (zero-order hold).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.models import unicycle
from flatvpc.models.camera import Camera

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
    return camera.project(np.asarray(x, dtype=float)[..., :2], check=check)


def step(camera: Camera, x: ArrayLike, u: ArrayLike, Te_s: float) -> tuple[FloatArray, FloatArray]:
    """One exact sample: ``(x_{k+1}, y_m(k+1))``."""
    x_next = unicycle.step_exact(x, u, Te_s)
    return x_next, output(camera, x_next)


def _check_commands(x0: FloatArray, U: FloatArray, Te_s: float) -> None:
    if not (np.isfinite(Te_s) and Te_s > 0):
        raise ValueError(f"sample time Te_s must be > 0 s, got {Te_s}")
    if x0.shape[-1] != 3:
        raise ValueError(f"state must have 3 entries (x, y, theta), got shape {x0.shape}")
    if U.ndim < 2 or U.shape[-1] != 2:
        raise ValueError(f"commands must have shape (..., Np, 2), got {U.shape}")


def rollout(camera: Camera, x0: ArrayLike, U: ArrayLike, Te_s: float,
            jacobian: bool = False) -> Rollout:
    """Predict the image trajectory for commands ``U`` (..., Np, 2) from ``x0`` (..., 3).

    With ``jacobian`` the analytic sensitivities of every predicted image point to every
    command are propagated forward: ``S_{j+1} = A_j S_j + B_j E_j`` (``S_j = dx_j/dU``)
    with the exact-step Jacobians ``A_j``, ``B_j``; the image at sample j+1 then has
    ``d uv_px[j] / dU = J_h(x_{j+1}) S_{j+1}``.
    """
    x0 = np.asarray(x0, dtype=float)
    U = np.asarray(U, dtype=float)
    _check_commands(x0, U, Te_s)
    Np = U.shape[-2]
    batch = np.broadcast_shapes(x0.shape[:-1], U.shape[:-2])
    states = np.empty((*batch, Np + 1, 3))
    states[..., 0, :] = x0
    if not jacobian:
        for j in range(Np):
            states[..., j + 1, :] = unicycle.step_exact(states[..., j, :], U[..., j, :], Te_s)
        return Rollout(states, output(camera, states[..., 1:, :]))
    S = np.zeros((*batch, 3, Np, 2))
    duv = np.zeros((*batch, Np, 2, Np, 2))
    for j in range(Np):
        x_next, A, B = unicycle.step_exact_jacobians(states[..., j, :], U[..., j, :], Te_s)
        states[..., j + 1, :] = x_next
        S = np.einsum("...ab,...bic->...aic", A, S)
        S[..., :, j, :] += B
        _, Jh, _ = camera.project_derivatives(x_next[..., :2])
        duv[..., j, :, :, :] = np.einsum("...ab,...bic->...aic", Jh, S[..., :2, :, :])
    return Rollout(states, output(camera, states[..., 1:, :]), duv)


@dataclass(frozen=True)
class GlobalModel:
    """Eq. (4) bound to a camera and a sample time: a thin object over the functions above."""

    camera: Camera
    Te_s: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.Te_s) and self.Te_s > 0):
            raise ValueError(f"sample time Te_s must be > 0 s, got {self.Te_s}")

    def output(self, x: ArrayLike) -> FloatArray:
        return output(self.camera, x)

    def step(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        return step(self.camera, x, u, self.Te_s)

    def rollout(self, x0: ArrayLike, U: ArrayLike, jacobian: bool = False) -> Rollout:
        return rollout(self.camera, x0, U, self.Te_s, jacobian)
