"""Metrics of a closed-loop run (``metrics.json``) and its per-sample log (``log.csv``)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from flatvpc.control.config import VPCConfig
from flatvpc.control.forbidden import ForbiddenArea
from flatvpc.control.solver import SolveStatus
from flatvpc.control.vpc import StepStatus
from flatvpc.report.atomic import write_json
from flatvpc.sim.closed_loop import ClosedLoopLog

#: Reference points closer than this to a forbidden area are "near the obstacle".
OBSTACLE_MARGIN_PX = 30.0
#: ``dw_rms_radps`` is measured on the commands from this time on (s): past the start, where
#: a large turn is expected, it tells a smooth loop from one that chatters.
DW_AFTER_S = 5.0


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"mean": float(np.mean(x)), "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95)), "max": float(np.max(x))}


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def violations(log: ClosedLoopLog, config: VPCConfig, tol_forbidden_px: float,
               forbidden: tuple[ForbiddenArea, ...]) -> dict[str, int]:
    """Steps that break each constraint kind, judged on the command sent and on the
    process's true image point."""
    u = log.u
    eps = 1e-9
    act = np.zeros(len(u), bool)
    if config.limits.u_min is not None:
        act |= np.any(u < config.limits.u_min - eps, axis=1)
    if config.limits.u_max is not None:
        act |= np.any(u > config.limits.u_max + eps, axis=1)
    du = np.diff(u, axis=0, prepend=np.zeros((1, 2)))
    rate = np.zeros(len(u), bool)
    if config.limits.du_min is not None:
        rate |= np.any(du < config.limits.du_min - eps, axis=1)
    if config.limits.du_max is not None:
        rate |= np.any(du > config.limits.du_max + eps, axis=1)
    img = np.zeros(len(u), bool)
    if config.limits.image_bounds is not None:
        b = config.limits.image_bounds
        p = log.process_px
        img = np.any(p < b.lower - eps, axis=1) | np.any(p > b.upper + eps, axis=1)
    forb = np.zeros(len(u), bool)
    for area in forbidden:
        g, _ = area.clearance(log.process_px)
        forb |= g < -tol_forbidden_px
    return {"actuator": int(act.sum()), "rate": int(rate.sum()), "image_bounds": int(img.sum()),
            "forbidden": int(forb.sum())}


def dw_rms_radps(log: ClosedLoopLog, after_s: float = DW_AFTER_S) -> float:
    """The rms change of the commanded w from one period to the next (rad/s), over the
    commands from ``after_s`` on (NaN with fewer than two of them)."""
    w = log.u[log.t_s >= after_s - 1e-9, 1]
    return _rms(np.diff(w)) if w.size >= 2 else float("nan")


def mean_v_mps(log: ClosedLoopLog, transient_s: float) -> float:
    """The mean commanded v after the transient (m/s): negative when the robot drives
    backwards most of the time (NaN without a command after it)."""
    v = log.u[log.t_s >= transient_s - 1e-9, 0]
    return float(np.mean(v)) if v.size else float("nan")


def metrics(log: ClosedLoopLog, config: VPCConfig, scenario: str, controller: str,
            transient_s: float, noise_px: float = 0.0,
            forbidden: tuple[ForbiddenArea, ...] | None = None) -> dict[str, Any]:
    """Everything ``metrics.json`` holds; ``forbidden``: the true areas (default: the
    controller's)."""
    forbidden = config.limits.forbidden if forbidden is None else forbidden
    e = log.error_px
    after = log.t_s >= transient_s - 1e-9
    em = log.model_error_px
    tol_f = 3.0 * noise_px + 1e-6
    out: dict[str, Any] = {
        "scenario": scenario,
        "controller": controller,
        "ending": "completed" if log.completed else "fault",
        "error": log.ended_early,
        "steps": len(log.t_s),
        "Te_s": config.Te_s,
        "Np": config.horizon.Np,
        "Nc": config.horizon.Nc,
        "rms_px": _rms(e),
        "max_px": float(e.max()) if e.size else float("nan"),
        "criterion_px": log.criterion_px,
        "transient_s": transient_s,
        "rms_px_after_transient": _rms(e[after]),
        "max_px_after_transient": float(e[after].max()) if after.any() else float("nan"),
        "model_rms_px_after_transient": _rms(em[after]),
        "model_max_px_after_transient": float(em[after].max()) if after.any() else float("nan"),
        "violations": violations(log, config, tol_f, forbidden),
        "dw_rms_radps": dw_rms_radps(log),
        "mean_v_mps": mean_v_mps(log, transient_s),
        "forbidden_tolerance_px": tol_f,
        "infeasible_steps": sum(r.status is StepStatus.INFEASIBLE for r in log.results),
        "not_converged_steps": sum(r.solver_status is not SolveStatus.CONVERGED for r in log.results),
        "invalid_measurements": sum(not r.measurement_valid for r in log.results),
        "solve_ms": _stats(log.solve_ms),
        "mean_iterations": (float(np.mean([r.iterations for r in log.results])) if log.results
                            else float("nan")),
    }
    if forbidden:
        clear = np.min([a.clearance(log.reference_px)[0] for a in forbidden], axis=0)
        far = after & (clear > OBSTACLE_MARGIN_PX)
        out["obstacle_margin_px"] = OBSTACLE_MARGIN_PX
        out["max_px_away_from_obstacles"] = float(e[far].max()) if far.any() else float("nan")
        out["rms_px_away_from_obstacles"] = _rms(e[far])
        out["min_clearance_px"] = float(np.min([a.clearance(log.process_px)[0]
                                                for a in forbidden]))
    return out


def write_metrics(m: dict[str, Any], path: Path) -> None:
    """Strict JSON: undefined statistics (NaN here) are written as null."""
    write_json(path, m)


LOG_COLUMNS = ("k", "t_s", "ref_u_px", "ref_v_px", "proc_u_px", "proc_v_px", "meas_u_px",
               "meas_v_px", "model_u_px", "model_v_px", "x_m", "y_m", "theta_rad", "v_mps",
               "w_radps", "v_exec_mps", "w_exec_radps", "cost", "status", "solver_status",
               "iterations")


def horizon_columns(Np: int) -> tuple[str, ...]:
    """The predicted horizon's columns of ``log.csv``: the process point predicted at
    samples k+1..k+Np, ``pred_u_px_1, pred_v_px_1, ..., pred_v_px_Np``."""
    return tuple(f"pred_{a}_px_{j}" for j in range(1, Np + 1) for a in ("u", "v"))


def write_log(log: ClosedLoopLog, path: Path) -> None:
    """One row per sample (``LOG_COLUMNS``, then the predicted horizon's
    ``horizon_columns``); floats written with repr precision, so that two runs with the
    same seed give the same bytes. The solve times (wall clock, never reproducible) go to
    ``timing.csv`` beside it (``write_timing``)."""
    Np = log.results[0].predicted_uv_px.shape[0] if log.results else 0
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow((*LOG_COLUMNS, *horizon_columns(Np)))
        for k, r in enumerate(log.results):
            w.writerow([k, repr(float(log.t_s[k])), *map(repr, log.reference_px[k].tolist()),
                        *map(repr, log.process_px[k].tolist()), *map(repr, log.measured_px[k].tolist()),
                        *map(repr, log.model_px[k].tolist()), *map(repr, log.state_m_rad[k].tolist()),
                        *map(repr, log.u[k].tolist()), *map(repr, log.u_executed[k].tolist()),
                        repr(float(r.cost)), r.status.value, r.solver_status.value, r.iterations,
                        *map(repr, r.predicted_uv_px.reshape(-1).tolist())])


def write_timing(log: ClosedLoopLog, path: Path) -> None:
    """Per-sample solve time (ms), measured around the whole controller step."""
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("k", "t_s", "solve_ms"))
        for k, r in enumerate(log.results):
            w.writerow([k, repr(float(log.t_s[k])), f"{r.solve_time_s * 1e3:.4f}"])
