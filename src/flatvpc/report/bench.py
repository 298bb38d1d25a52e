"""``flatvpc bench``: per-step solve time of NL-MPC, Flat-MPC and the tanh variant on one
closed-loop scenario, at the paper's settings and at longer control horizons (Table 1)."""

from __future__ import annotations

import json
import platform
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from flatvpc.control.config import (
    ImageBounds,
    InputPenalty,
    InputTransform,
    PredictionModel,
    SolverKind,
    VPCConfig,
)
from flatvpc.control.solver import SolveStatus
from flatvpc.control.vpc import VisualPredictiveController
from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.sim.closed_loop import run_closed_loop
from flatvpc.sim.references import ImageReference, floor_circle

#: (label, prediction model, input transform)
CONTROLLERS = (
    ("flat", PredictionModel.FLAT, InputTransform.NONE),
    ("nonlinear", PredictionModel.NONLINEAR, InputTransform.NONE),
    ("nonlinear-tanh", PredictionModel.NONLINEAR, InputTransform.TANH),
)
HORIZONS = ((10, 1), (10, 10), (20, 5))
#: Weight on du for Nc > 1 (px^2 per (m/s)^2 and per (rad/s)^2): without it, heading
#: wiggles that leave the sampled image points unchanged are free, and the moves zigzag.
R_DELTA_U = np.diag([10.0, 0.1])


@dataclass(frozen=True)
class BenchRow:
    controller: str
    Np: int
    Nc: int
    criterion_px: float
    mean_ms: float
    median_ms: float
    p95_ms: float
    max_ms: float
    steps: int
    not_converged: int
    mean_iterations: float


def bench_scene() -> tuple[Camera, np.ndarray, ImageReference]:
    """The benchmark's camera, start posture and reference (the image of a 0.3 m circle run
    at 0.15 m/s, started off the path and at rest)."""
    camera = Camera.from_look_at(Intrinsics(800.0, 800.0, 320.0, 240.0), [0.0, -1.2, 1.5],
                                 [0.0, 0.5])
    reference = floor_circle(camera, (0.0, 0.5), 0.3, 0.15)
    return camera, np.array([0.25, 0.35, 1.0]), reference


#: The general NLP reference (the analogue of the paper's fmincon), at the paper's settings.
REFERENCE_ROWS = (("flat-slsqp", PredictionModel.FLAT), ("nonlinear-slsqp", PredictionModel.NONLINEAR))


def run_bench(steps: int = 300, horizons: tuple[tuple[int, int], ...] = HORIZONS,
              reference_solver: bool = True) -> list[BenchRow]:
    camera, x0, reference = bench_scene()
    rows = []
    plan = [(Np, Nc, label, model, transform, SolverKind.SQP)
            for Np, Nc in horizons for label, model, transform in CONTROLLERS]
    if reference_solver:
        plan += [(10, 1, label, model, InputTransform.NONE, SolverKind.SLSQP)
                 for label, model in REFERENCE_ROWS]
    for Np, Nc, label, model, transform, solver in plan:
        cfg = VPCConfig(Np=Np, Nc=Nc, Te_s=0.1, model=model, input_transform=transform,
                        u_min=np.array([-0.5, -4.0]), u_max=np.array([0.5, 4.0]),
                        image_bounds=ImageBounds.image(640, 480), solver=solver,
                        R=R_DELTA_U if Nc > 1 else None, input_penalty=InputPenalty.DELTA_U)
        # one short warm-up run so that first-call costs are not timed
        run_closed_loop(VisualPredictiveController(cfg, camera, x0), camera, x0, reference, 5)
        log = run_closed_loop(VisualPredictiveController(cfg, camera, x0), camera, x0,
                              reference, steps)
        ms = log.solve_ms
        nc = sum(r.solver_status is not SolveStatus.CONVERGED for r in log.results)
        rows.append(BenchRow(label, Np, Nc, round(log.criterion_px, 3), float(ms.mean()),
                             float(np.median(ms)), float(np.percentile(ms, 95)),
                             float(ms.max()), steps, nc,
                             float(np.mean([r.iterations for r in log.results]))))
    return rows


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return (f"{cpu}; {os.cpu_count()} cores; Python {platform.python_version()}; "
            f"numpy {np.__version__}")


def table(rows: list[BenchRow]) -> str:
    head = ("| controller | Np | Nc | criterion (px) | mean (ms) | median (ms) | p95 (ms) | "
            "max (ms) | steps | not converged |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        lines.append(f"| {r.controller} | {r.Np} | {r.Nc} | {r.criterion_px:.1f} | {r.mean_ms:.3f} | "
                     f"{r.median_ms:.3f} | {r.p95_ms:.3f} | {r.max_ms:.3f} | {r.steps} | "
                     f"{r.not_converged} |")
    return "\n".join(lines)


def write_json(rows: list[BenchRow], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"rows": [asdict(r) for r in rows], "machine": machine()}, indent=2))
