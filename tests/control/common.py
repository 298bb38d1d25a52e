"""Shared set-up of the control tests: the typical camera, the circle reference, finite
differences and a small closed-loop simulator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from flatvpc.control import (
    CostWeights,
    FlatModel,
    Horizon,
    IMCOptions,
    Limits,
    ModelSpec,
    NonlinearModel,
    SolverOptions,
    StepResult,
    VisualPredictiveController,
    VPCConfig,
)
from flatvpc.models import unicycle
from flatvpc.models.camera import Camera, Intrinsics
from tests.numerics import fd_jacobian  # noqa: F401  (re-exported for the control tests)

TE = 0.1
X0 = np.array([0.25, 0.35, 1.0])
#: The two shipped models, as test parameters.
MODELS = [pytest.param(NonlinearModel(), id="nonlinear"), pytest.param(FlatModel(), id="flat")]
CIRCLE_CENTRE_M = np.array([0.0, 0.5])
CIRCLE_RADIUS_M = 0.3


def config(Np: int = 10, Nc: int = 1, model: ModelSpec | None = None, *, Te_s: float = TE,
           cost: CostWeights | None = None, limits: Limits | None = None,
           solver: SolverOptions | None = None, imc: IMCOptions | None = None) -> VPCConfig:
    """A ``VPCConfig`` with the test defaults (Te = TE) and any part replaced."""
    return VPCConfig(horizon=Horizon(Np, Nc, Te_s), model=model or FlatModel(),
                     cost=cost or CostWeights(), limits=limits or Limits(),
                     solver=solver or SolverOptions(), imc=imc or IMCOptions())


def typical_camera() -> Camera:
    return Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 0.5])


#: The typical camera and the image point of X0 through it.
CAM = typical_camera()
Y0 = CAM.project(X0[:2])


def circle_floor(t_s: np.ndarray, rate_radps: float = 0.5) -> np.ndarray:
    """Floor points (N, 2) of the reference circle at times ``t_s``."""
    a = rate_radps * np.asarray(t_s, float)
    return CIRCLE_CENTRE_M + CIRCLE_RADIUS_M * np.column_stack((np.cos(a), np.sin(a)))


def circle_reference(camera: Camera, k: int, n: int, rate_radps: float = 0.5) -> np.ndarray:
    """image_d(k+1 .. k+n) (n, 2)."""
    return camera.project(circle_floor((k + 1 + np.arange(n)) * TE, rate_radps))


def assert_jacobian_close(J, fd, rtol=1e-6, atol=1e-9):
    """|J - fd| <= atol + rtol * max|fd|, entrywise (scale-aware: FD error is absolute)."""
    J = np.asarray(J)
    fd = np.asarray(fd)
    assert J.shape == fd.shape
    scale = float(np.abs(fd).max(initial=0.0))
    err = float(np.abs(J - fd).max(initial=0.0))
    assert err <= atol + rtol * scale, f"Jacobian error {err:.3g} (scale {scale:.3g})"


@dataclass
class LoopLog:
    x: np.ndarray  # (N+1, 3) process postures
    y: np.ndarray  # (N, 2) measured image points y_p(k)
    ref_now: np.ndarray  # (N, 2) image_d(k)
    results: list[StepResult]

    @property
    def u(self) -> np.ndarray:
        return np.array([r.u for r in self.results])

    @property
    def criterion_px(self) -> float:
        """The paper's criterion sqrt(sum_k |y_p(k) - image_d(k)|^2) (px)."""
        e = self.y - self.ref_now
        return float(np.sqrt(np.sum(e * e)))


def closed_loop(config: VPCConfig, steps: int, camera: Camera | None = None,
                x0=X0, u_prev=(0.0, 0.0), rate_radps: float = 0.5,
                reference=None) -> LoopLog:
    """Process = exact unicycle seen by the true camera; controller with the same camera.

    ``reference(k, n)`` gives image_d(k+1..k+n); by default the floor circle."""
    cam = camera if camera is not None else typical_camera()
    if reference is None:
        def reference(k, n):
            return circle_reference(cam, k, n, rate_radps)
    ctrl = VisualPredictiveController(config, cam, x0, u_prev)
    x = np.asarray(x0, float)
    xs, ys, refs, results = [x], [], [], []
    for k in range(steps):
        y = cam.project(x[:2])
        res = ctrl.step(y, reference(k, config.horizon.Np))
        ys.append(y)
        refs.append(reference(k - 1, 1)[0])
        results.append(res)
        x = unicycle.step_exact(x, res.u, config.Te_s)
        xs.append(x)
    return LoopLog(np.array(xs), np.array(ys), np.array(refs), results)
