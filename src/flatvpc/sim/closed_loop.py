"""Closed loop at sample time Te: reference -> controller (internal model, assumed camera)
-> process (true robot and camera) -> measurement."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.control.controllers import Controller
from flatvpc.control.vpc import StepResult
from flatvpc.models.camera import MIN_DEPTH_M, Camera
from flatvpc.sim.process import Process

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ClosedLoopLog:
    """One row per sample k = 0..N-1 (arrays of length N)."""

    t_s: FloatArray  # (N,)
    reference_px: FloatArray  # (N, 2) image_d(k)
    process_px: FloatArray  # (N, 2) true image point of the process
    measured_px: FloatArray  # (N, 2) what the controller got (noise, outliers, NaN)
    model_px: FloatArray  # (N, 2) internal model output y_m(k)
    state_m_rad: FloatArray  # (N, 3) true posture at k
    u: FloatArray  # (N, 2) command sent over [k, k+1)
    u_executed: FloatArray  # (N, 2) what the robot executed (actuator, delay)
    results: tuple[StepResult, ...]
    ended_early: str | None = None  # why the run stopped before its last step, if it did

    @property
    def completed(self) -> bool:
        return self.ended_early is None

    @property
    def error_px(self) -> FloatArray:
        """|image_d(k) - y_p(k)| (N,) on the true process image point."""
        err: FloatArray = np.linalg.norm(self.reference_px - self.process_px, axis=1)
        return err

    @property
    def model_error_px(self) -> FloatArray:
        """|image_d(k) - y_m(k)| (N,): how far the internal model is from the reference."""
        err: FloatArray = np.linalg.norm(self.reference_px - self.model_px, axis=1)
        return err

    @property
    def criterion_px(self) -> float:
        """The paper's criterion sqrt(sum |error|^2) over the run (Table 1)."""
        return float(np.sqrt(np.sum(self.error_px**2)))

    @property
    def solve_ms(self) -> FloatArray:
        return np.array([r.solve_time_s for r in self.results]) * 1e3


def run_closed_loop(controller: Controller, process: Process | Camera,
                    x0_m_rad: ArrayLike | None, reference: Callable[[ArrayLike], FloatArray],
                    steps: int, rng: np.random.Generator | None = None,
                    on_step: Callable[[int], None] | None = None) -> ClosedLoopLog:
    """Simulate ``steps`` samples.

    ``process`` is a ``Process`` (or, for a perfect bench, the true ``Camera`` with the start
    posture ``x0_m_rad``). The process integrates eq. (1) exactly with the commands held
    over each period; the controller is told the command the robot executed.
    """
    if isinstance(process, Camera):
        if x0_m_rad is None:
            raise TypeError("x0_m_rad must be given when process is a Camera, got None")
        process = Process(process, x0_m_rad, controller.config.Te_s)
    rng = rng if rng is not None else np.random.default_rng(0)
    Te, Np = controller.config.Te_s, controller.config.horizon.Np
    cols: dict[str, list] = {k: [] for k in ("ref", "proc", "meas", "model", "x", "u", "ue", "res")}
    executed = None
    ended = None
    for k in range(steps):
        t = k * Te
        ended = _left_the_view(process, t, k)
        if ended is not None:  # nothing can be measured or drawn from behind the camera
            break
        y_true = process.image_px
        y = process.measure(rng)
        res = controller.step(y, reference(t + Te * np.arange(1, Np + 1)), executed)
        cols["ref"].append(reference(t))
        cols["proc"].append(y_true)
        cols["meas"].append(y)
        cols["model"].append(res.model_uv_px)
        cols["x"].append(process.x.copy())
        cols["u"].append(res.u)
        cols["res"].append(res)
        ue = process.advance(res.u)
        cols["ue"].append(ue)
        # the internal model follows what the robot executed when it differs (actuator model)
        executed = ue if process.actuator is not None and process.delay_steps == 0 else None
        if on_step is not None:
            on_step(k)
    n = len(cols["res"])
    return ClosedLoopLog(np.arange(n, dtype=np.float64) * Te, np.array(cols["ref"]).reshape(n, 2),
                         np.array(cols["proc"]).reshape(n, 2), np.array(cols["meas"]).reshape(n, 2),
                         np.array(cols["model"]).reshape(n, 2), np.array(cols["x"]).reshape(n, 3),
                         np.array(cols["u"]).reshape(n, 2), np.array(cols["ue"]).reshape(n, 2),
                         tuple(cols["res"]), ended)


def _left_the_view(process: Process, t_s: float, k: int) -> str | None:
    """Why the run must end at step ``k``: the true robot went behind the camera (a
    controller driving it out of the view, a camera error that hides the workspace)."""
    depth = float(process.camera.depth_m(process.x[:2]))
    if depth > MIN_DEPTH_M:
        return None
    return (f"the robot went behind the camera at t = {t_s:.2f} s (step {k}, floor point "
            f"{np.round(process.x[:2], 3).tolist()} m)")
