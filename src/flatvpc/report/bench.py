"""``flatvpc bench``: per-step solve time of NL-MPC, Flat-MPC and the tanh variant on one
closed-loop scenario (``exp1``), at the paper's settings and at longer control horizons."""

from __future__ import annotations

import platform
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from flatvpc.control.config import VPCConfig
from flatvpc.control.options import (
    CostWeights,
    Globalization,
    HessianApprox,
    Horizon,
    InputPenalty,
    SolverKind,
)
from flatvpc.control.predictors import FlatModel, InputTransform, ModelSpec, NonlinearModel
from flatvpc.control.solver import SolveStatus
from flatvpc.report.atomic import dumps, write_file_atomic
from flatvpc.sim.runner import simulate
from flatvpc.sim.scenario import Scenario, load_shipped

#: With eq. (21) only linear box rows stay hard: plain Gauss-Newton with a monotone search
#: converges on every bench step (measured: the BFGS phase or the non-monotone search leave
#: one step from rest at the iteration limit in each Nc > 1 row). The caller's choice.
TANH_SOLVER: dict[str, object] = {"hessian_approx": HessianApprox.GAUSS_NEWTON,
                                  "globalization": Globalization.MERIT_BACKTRACKING}
#: (label, prediction model, whether the model carries its own smoothing of the moves,
#: solver options of the row)
CONTROLLERS: tuple[tuple[str, ModelSpec, bool, dict[str, object]], ...] = (
    ("flat", FlatModel(), True, {}),
    ("nonlinear", NonlinearModel(), False, {}),
    ("nonlinear-tanh", NonlinearModel(InputTransform.TANH), False, TANH_SOLVER),
)
HORIZONS = ((10, 1), (10, 10), (20, 5))
#: The general NLP reference (the analogue of the paper's fmincon), at the paper's settings.
REFERENCE_ROWS: tuple[tuple[str, ModelSpec], ...] = (
    ("flat-slsqp", FlatModel()), ("nonlinear-slsqp", NonlinearModel()))
#: Said with ``-v``: the compiled step covers the SQP solver, not this reference.
REFERENCE_NOTE = (f"the SLSQP reference rows ({', '.join(label for label, _ in REFERENCE_ROWS)}) "
                  "run the pure-Python step, as intended: the compiled step covers SQP only")
#: Smoothing for Nc > 1 of the models without their own. Without it, heading wiggles that
#: leave the sampled image points unchanged are free, and the moves zigzag. NL-MPC: weight
#: on du (px^2 per (m/s)^2 and per (rad/s)^2); Flat-MPC smooths V itself (``FlatModel.RV``).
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
    p99_ms: float
    max_ms: float
    steps: int  # closed-loop samples per repetition
    not_converged: int  # steps of one repetition that ended otherwise than CONVERGED
    mean_iterations: float
    repeats: int  # repetitions pooled into the time statistics


BENCH_SCENARIO = "exp1"


def _plan(horizons: tuple[tuple[int, int], ...], reference_solver: bool
          ) -> list[tuple[int, int, str, ModelSpec, bool, dict[str, object]]]:
    """The rows ``run_bench`` times: (Np, Nc, label, model, smooths, solver options)."""
    plan = [(Np, Nc, label, model, smooths, {"method": SolverKind.SQP, **opts})
            for Np, Nc in horizons for label, model, smooths, opts in CONTROLLERS]
    if reference_solver:  # the pure-Python step by design: no fallback notice for them
        plan += [(10, 1, label, model, True, {"method": SolverKind.SLSQP, "compiled": False})
                 for label, model in REFERENCE_ROWS]
    return plan


def row_count(reference_solver: bool = True,
              horizons: tuple[tuple[int, int], ...] = HORIZONS) -> int:
    """How many rows ``run_bench`` times."""
    return len(_plan(horizons, reference_solver))


def run_bench(steps: int = 300, horizons: tuple[tuple[int, int], ...] = HORIZONS,
              reference_solver: bool = True, repeats: int = 3,
              on_run: Callable[[int], None] | None = None) -> list[BenchRow]:
    """Time every row on the same closed loop: the shipped ``exp1`` scenario (an ellipse
    drawn in the image, Khepera actuator, 0.3 px noise, paper settings), cut to ``steps``.

    The rows are run ``repeats`` times, interleaved (all rows, then all rows again), and the
    per-step times of the repetitions are pooled: a burst of load on a shared machine then
    touches a few steps of every row instead of the whole of one (``on_run(i)``: run ``i``
    of the ``repeats`` x rows is done, for a progress bar). The closed loop itself is
    deterministic (same seed), so the criterion and the solver statuses are those of any
    repetition."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    base = load_shipped(BENCH_SCENARIO)
    plan = _plan(horizons, reference_solver)
    scenarios = [_variant(base, steps, Np, Nc, model, smooths, opts)
                 for Np, Nc, _, model, smooths, opts in plan]
    times: list[list[np.ndarray]] = [[] for _ in plan]
    logs = []
    for rep in range(repeats):
        for i, sc in enumerate(scenarios):
            simulate(replace(sc, spec=sc.spec.model_copy(update={"duration_s": 5 * sc.config.Te_s})))
            log = simulate(sc)  # after a 5-step warm-up
            times[i].append(log.solve_ms)
            if rep == 0:
                logs.append(log)
            if on_run is not None:
                on_run(rep * len(scenarios) + i)
    rows = []
    for (Np, Nc, label, *_), log, runs in zip(plan, logs, times, strict=True):
        ms = np.concatenate(runs)
        nc = sum(r.solver_status is not SolveStatus.CONVERGED for r in log.results)
        rows.append(BenchRow(label, Np, Nc, round(log.criterion_px, 3), float(ms.mean()),
                             float(np.median(ms)), float(np.percentile(ms, 95)),
                             float(np.percentile(ms, 99)), float(ms.max()), len(log.solve_ms), nc,
                             float(np.mean([r.iterations for r in log.results])), repeats))
    return rows


def _variant(base: Scenario, steps: int, Np: int, Nc: int, model: ModelSpec, smooths: bool,
             solver: dict[str, Any]) -> Scenario:
    """The bench scenario with one row's controller, cut to ``steps``."""
    cfg = base.config
    R = R_DELTA_U if Nc > 1 and not smooths else None
    config = VPCConfig(horizon=Horizon(Np, Nc, cfg.Te_s), model=model,
                       cost=CostWeights(cfg.cost.Q, R, InputPenalty.DELTA_U),
                       limits=cfg.limits, solver=replace(cfg.solver, **solver), imc=cfg.imc)
    return replace(base, config=config,
                   spec=base.spec.model_copy(update={"duration_s": steps * cfg.Te_s}))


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
            "p99 (ms) | max (ms) | steps x repeats | not converged |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        lines.append(f"| {r.controller} | {r.Np} | {r.Nc} | {r.criterion_px:.1f} | {r.mean_ms:.3f} | "
                     f"{r.median_ms:.3f} | {r.p95_ms:.3f} | {r.p99_ms:.3f} | {r.max_ms:.3f} | "
                     f"{r.steps} x {r.repeats} | {r.not_converged} |")
    return "\n".join(lines)


def cpu_times() -> tuple[float, float] | None:
    """(steal, total) CPU time of the machine so far, in clock ticks (``/proc/stat``);
    None where it cannot be read. On a shared virtual machine the hypervisor's steal is
    the share of time the benchmark's cores were given to others."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        ticks = [float(x) for x in fields[1:9]]  # user nice system idle iowait irq softirq steal
    except (OSError, IndexError, ValueError):
        return None
    return ticks[7], sum(ticks)


def steal_share(before: tuple[float, float] | None,
                after: tuple[float, float] | None) -> float | None:
    """The share of CPU time stolen between two ``cpu_times`` readings (None: unknown)."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])


def describe_run(steal: float | None) -> str:
    """The machine line of a benchmark, with the CPU steal during it when known."""
    return machine() + ("" if steal is None else f"; CPU steal during the run {steal:.0%}")


def write_json(rows: list[BenchRow], path: Path, steal: float | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_file_atomic(path, dumps({"rows": [asdict(r) for r in rows], "machine": machine(),
                                   "cpu_steal": steal}))
