"""Closed loop at sample time Te: reference -> controller (internal model, assumed camera)
-> process (true robot and camera) -> measurement."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.control.controllers import Controller, step_kind
from flatvpc.control.vpc import ModelLeftImageError, StepResult
from flatvpc.models.camera import MIN_DEPTH_M, Camera
from flatvpc.models.checks import check_instance, check_int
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
    step: str | None = None  # the controller's step, "compiled" or "pure Python" (step_kind)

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
        ms: FloatArray = np.array([r.solve_time_s for r in self.results]) * 1e3
        return ms


#: Steps whose reference rows are evaluated in one call of the reference.
_REFERENCE_BLOCK_STEPS = 512
_COLUMNS = {"ref": 2, "proc": 2, "meas": 2, "model": 2, "x": 3, "u": 2, "ue": 2}


def run_closed_loop(controller: Controller, process: Process | Camera,
                    x0_m_rad: ArrayLike | None, reference: Callable[[ArrayLike], FloatArray],
                    steps: int, rng: np.random.Generator | None = None,
                    on_step: Callable[[int], None] | None = None) -> ClosedLoopLog:
    """Simulate ``steps`` samples.

    ``process`` is a ``Process`` (or, for a perfect bench, the true ``Camera`` with the start
    posture ``x0_m_rad``). The process integrates eq. (1) exactly with the commands held
    over each period; the controller is told the command the robot executed.
    ``reference`` maps a 1-D array of n times (s) to their image points (n, 2); a function
    of time only, it is evaluated ahead, for blocks of steps at once (``reference_rows``).
    """
    if isinstance(process, Camera):
        if x0_m_rad is None:
            raise TypeError("x0_m_rad must be given when process is a Camera, got None")
        process = Process(process, x0_m_rad, controller.config.Te_s)
    check_instance("process", process, Process)
    steps = check_int("steps", steps, 0)
    rng = check_instance("rng", rng if rng is not None else np.random.default_rng(0),
                         np.random.Generator)
    Te, Np = controller.config.Te_s, controller.config.horizon.Np
    cols = {key: np.empty((steps, width)) for key, width in _COLUMNS.items()}
    results: list[StepResult] = []
    executed = None
    # the internal model follows what the robot executed when it differs (actuator model)
    follow = process.actuator is not None and process.delay_steps == 0
    ended = None
    for k, ref in enumerate(reference_rows(reference, Te, Np, steps)):
        y_true, depth = process.camera.image_and_depth(process.x[:2])
        if not depth > MIN_DEPTH_M:  # nothing can be measured or drawn from behind the camera
            ended = _behind_the_camera(process, k * Te, k)
            break
        y = process.observe(y_true, rng)
        try:
            res = controller.step(y, ref[1:], executed)
        except ModelLeftImageError as exc:  # nothing to predict from: the run ends there
            ended = f"the controller stopped at t = {k * Te:.2f} s (step {k}): {exc}"
            break
        cols["x"][k] = process.x
        ue = process.advance(res.u)
        for key, row in (("ref", ref[0]), ("proc", y_true), ("meas", y),
                         ("model", res.model_uv_px), ("u", res.u), ("ue", ue)):
            cols[key][k] = row
        results.append(res)
        executed = ue if follow else None
        if on_step is not None:
            on_step(k)
    n = len(results)
    logged = {key: col[:n] if n == steps else col[:n].copy() for key, col in cols.items()}
    return ClosedLoopLog(np.arange(n, dtype=np.float64) * Te, logged["ref"], logged["proc"],
                         logged["meas"], logged["model"], logged["x"], logged["u"],
                         logged["ue"], tuple(results), ended, step_kind(controller))


def reference_rows(reference: Callable[[ArrayLike], FloatArray], Te_s: float, Np: int,
                   steps: int) -> Iterator[FloatArray]:
    """Row k (Np + 1, 2): ``reference`` at ``t``, then at ``t + Te_s * arange(1, Np + 1)``
    with ``t = k Te_s`` (the same floating-point times as one call per step would use), for
    k = 0..steps-1; evaluated in one call per block of steps (each point on its own, so the
    same numbers as one call per instant)."""
    offsets_s = np.concatenate(([0.0], Te_s * np.arange(1, Np + 1)))
    for first in range(0, steps, _REFERENCE_BLOCK_STEPS):
        k = np.arange(first, min(first + _REFERENCE_BLOCK_STEPS, steps))
        t_s = ((k * Te_s)[:, None] + offsets_s).reshape(-1)
        uv = np.asarray(reference(t_s), dtype=np.float64)
        if uv.shape != (t_s.size, 2):
            raise ValueError(f"reference must map {t_s.size} times to image points of shape "
                             f"({t_s.size}, 2), got shape {uv.shape}")
        yield from uv.reshape(k.size, Np + 1, 2)


def _behind_the_camera(process: Process, t_s: float, k: int) -> str:
    """Why the run must end at step ``k``: the true robot went behind the camera (a
    controller driving it out of the view, a camera error that hides the workspace)."""
    return (f"the robot went behind the camera at t = {t_s:.2f} s (step {k}, floor point "
            f"{np.round(process.x[:2], 3).tolist()} m)")
