"""Closed loop at sample time Te: reference -> controller -> process -> measurement."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.control.vpc import StepResult, VisualPredictiveController
from flatvpc.models import unicycle
from flatvpc.models.camera import Camera

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ClosedLoopLog:
    """One row per sample k = 0..N-1 (arrays of length N)."""

    t_s: FloatArray  # (N,)
    reference_px: FloatArray  # (N, 2) image_d(k)
    process_px: FloatArray  # (N, 2) true image point of the process
    measured_px: FloatArray  # (N, 2) what the controller got (noise, NaN)
    model_px: FloatArray  # (N, 2) internal model output y_m(k)
    state_m_rad: FloatArray  # (N, 3) true posture
    u: FloatArray  # (N, 2) command sent over [k, k+1)
    results: tuple[StepResult, ...]

    @property
    def error_px(self) -> FloatArray:
        """|image_d(k) - y_p(k)| (N,)."""
        return np.linalg.norm(self.reference_px - self.process_px, axis=1)

    @property
    def criterion_px(self) -> float:
        """The paper's criterion sqrt(sum |error|^2) over the run (Table 1)."""
        return float(np.sqrt(np.sum(self.error_px**2)))

    @property
    def solve_ms(self) -> FloatArray:
        return np.array([r.solve_time_s for r in self.results]) * 1e3


def run_closed_loop(controller: VisualPredictiveController, true_camera: Camera,
                    x0_m_rad: ArrayLike, reference: Callable[[FloatArray], FloatArray],
                    steps: int) -> ClosedLoopLog:
    """Simulate ``steps`` samples; the process integrates eq. (1) exactly (ZOH commands)."""
    Te, Np = controller.config.Te_s, controller.config.Np
    x = np.asarray(x0_m_rad, dtype=float).copy()
    rows: dict[str, list] = {k: [] for k in ("ref", "proc", "meas", "model", "x", "u", "res")}
    for k in range(steps):
        t = k * Te
        y = true_camera.project(x[:2])
        ref_h = reference(t + Te * np.arange(1, Np + 1))
        res = controller.step(y, ref_h)
        rows["ref"].append(reference(t))
        rows["proc"].append(y)
        rows["meas"].append(y)
        rows["model"].append(res.model_uv_px)
        rows["x"].append(x.copy())
        rows["u"].append(res.u)
        rows["res"].append(res)
        x = unicycle.step_exact(x, res.u, Te)
    return ClosedLoopLog(np.arange(steps) * Te, np.array(rows["ref"]), np.array(rows["proc"]),
                         np.array(rows["meas"]), np.array(rows["model"]), np.array(rows["x"]),
                         np.array(rows["u"]), tuple(rows["res"]))
