"""``flatvpc bench --against casadi``: flatvpc's own controller beside our CasADi statement of
the same step (``report.casadi_reference``) over qpOASES and over DAQP, on the bench's closed
loop (the shipped ``exp1`` scenario, as ``flatvpc bench``).

Each configuration (Flat-MPC and NL-MPC at Np = 10, Nc = 1 and Nc = 10, with ``flatvpc
bench``'s cost options at Nc > 1) is run by the three engines interleaved (ours, CasADi +
qpOASES, CasADi + DAQP, then again), each run after a short warm-up of the same controller
on the same loop; the per-step times (``StepResult.solve_time_s``, the whole step) of the
repetitions are pooled. The closed loop is deterministic, so the criterion and the solver
statuses are those of the first repetition; the CasADi criterion must agree with ours within
``CRITERION_RTOL``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from flatvpc.control.controllers import Controller, make_controller
from flatvpc.control.options import SolverKind
from flatvpc.control.predictors import FlatModel, ModelSpec, NonlinearModel
from flatvpc.control.solver import SolveStatus
from flatvpc.report.atomic import dumps, write_file_atomic
from flatvpc.report.bench import BENCH_SCENARIO, _variant, machine
from flatvpc.report.casadi_reference import CasadiController, CasadiQP, casadi_module
from flatvpc.sim.closed_loop import ClosedLoopLog, run_closed_loop
from flatvpc.sim.process import Process
from flatvpc.sim.scenario import Scenario, load_shipped

#: (label, prediction model, whether it carries its own smoothing of the moves, Np, Nc)
CONFIGURATIONS: tuple[tuple[str, ModelSpec, bool, int, int], ...] = (
    ("flat", FlatModel(), True, 10, 1),
    ("nonlinear", NonlinearModel(), False, 10, 1),
    ("flat", FlatModel(), True, 10, 10),
    ("nonlinear", NonlinearModel(), False, 10, 10),
)
#: The engines of a row, in the order they run.
ENGINES = ("ours", "casadi_qpoases", "casadi_daqp")
#: Largest relative difference of the CasADi criteria from ours that counts as agreement.
CRITERION_RTOL = 0.01
#: Closed-loop steps of the warm-up before each timed run (same controller, same loop).
WARM_UP_STEPS = 5


@dataclass(frozen=True)
class EngineStats:
    """One engine on one configuration: the pooled per-step times and the closed loop."""

    median_ms: float
    p99_ms: float
    max_ms: float
    criterion_px: float  # sqrt(sum |image error|^2) of the run
    not_converged: int  # steps of one run that ended otherwise than CONVERGED
    mean_iterations: float  # QPs per step


@dataclass(frozen=True)
class CasadiBenchRow:
    controller: str
    Np: int
    Nc: int
    steps: int  # closed-loop samples per repetition
    repeats: int  # repetitions pooled into the times
    ours: EngineStats
    casadi_qpoases: EngineStats
    casadi_daqp: EngineStats
    ratio: float  # best CasADi median / ours median (> 1: CasADi slower)
    ratio_best_model: float | None  # Flat Nc = 1: best CasADi median of NL or Flat at Nc = 1 / ours
    criterion_rel_diff: float  # the largest |criterion CasADi - ours| / ours
    criteria_agree: bool  # criterion_rel_diff <= CRITERION_RTOL


def closed_loop(scenario: Scenario, controller: Controller, steps: int) -> ClosedLoopLog:
    """``sim.runner.simulate``'s closed loop (the same process, reference and seed) driven
    by ``controller``, re-seeded at the scenario's start; ``steps`` samples."""
    rng = np.random.default_rng(scenario.spec.seed)
    controller.reset(scenario.model_x0_m_rad)
    process = Process(scenario.true_camera, scenario.x0_m_rad, scenario.config.Te_s,
                      scenario.actuator, scenario.measurement, scenario.delay_steps)
    return run_closed_loop(controller, process, None, scenario.reference, steps, rng)


def _builders(sc: Scenario) -> tuple[Callable[[], Controller], ...]:
    """How each engine builds its controller for the scenario (in ``ENGINES``' order)."""

    def ours() -> Controller:
        return make_controller(sc.config, sc.model_camera, sc.model_x0_m_rad)

    def casadi(qp: CasadiQP) -> Callable[[], Controller]:
        return lambda: CasadiController(sc.config, sc.model_camera, sc.model_x0_m_rad, qp=qp)

    return ours, casadi(CasadiQP.QPOASES), casadi(CasadiQP.DAQP)


def _timed_run(sc: Scenario, build: Callable[[], Controller]) -> ClosedLoopLog:
    """A new controller, warmed up on the loop, then the timed run from the start again."""
    controller = build()
    closed_loop(sc, controller, WARM_UP_STEPS)
    return closed_loop(sc, controller, sc.steps)


def _stats(log: ClosedLoopLog, runs: list[np.ndarray]) -> EngineStats:
    ms = np.concatenate(runs)
    return EngineStats(float(np.median(ms)), float(np.percentile(ms, 99)), float(ms.max()),
                       round(log.criterion_px, 3),
                       sum(r.solver_status is not SolveStatus.CONVERGED for r in log.results),
                       float(np.mean([r.iterations for r in log.results])))


def run_against_casadi(steps: int = 300, repeats: int = 3,
                       configurations: tuple[tuple[str, ModelSpec, bool, int, int], ...]
                       = CONFIGURATIONS) -> list[CasadiBenchRow]:
    """Every configuration by every engine, interleaved ``repeats`` times (module docstring)."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    casadi_module()  # the bench extra, before anything runs
    base = load_shipped(BENCH_SCENARIO)
    scenarios = [_variant(base, steps, Np, Nc, model, smooths, {"method": SolverKind.SQP})
                 for _, model, smooths, Np, Nc in configurations]
    builders = [_builders(sc) for sc in scenarios]
    times: list[list[list[np.ndarray]]] = [[[] for _ in ENGINES] for _ in scenarios]
    logs: list[list[ClosedLoopLog]] = [[] for _ in scenarios]
    for rep in range(repeats):
        for i, sc in enumerate(scenarios):
            for j, build in enumerate(builders[i]):
                log = _timed_run(sc, build)
                times[i][j].append(log.solve_ms)
                if rep == 0:
                    logs[i].append(log)
    stats = [[_stats(log, runs) for log, runs in zip(logs[i], times[i], strict=True)]
             for i in range(len(scenarios))]
    return _rows(configurations, stats, steps, repeats)


def _rows(configurations: tuple[tuple[str, ModelSpec, bool, int, int], ...],
          stats: list[list[EngineStats]], steps: int, repeats: int) -> list[CasadiBenchRow]:
    """The rows, with the ratios and the agreement of the criteria."""
    best = {(label, Np, Nc): min(s[1].median_ms, s[2].median_ms)
            for (label, _, _, Np, Nc), s in zip(configurations, stats, strict=True)}
    rows = []
    for (label, _, _, Np, Nc), (ours, qpoases, daqp) in zip(configurations, stats, strict=True):
        ratio_best = None
        if label == "flat" and Nc == 1 and ("nonlinear", Np, 1) in best:
            ratio_best = min(best[(label, Np, 1)], best[("nonlinear", Np, 1)]) / ours.median_ms
        diff = max(abs(c.criterion_px - ours.criterion_px) for c in (qpoases, daqp)) / max(
            ours.criterion_px, 1e-12)
        rows.append(CasadiBenchRow(label, Np, Nc, steps, repeats, ours, qpoases, daqp,
                                   best[(label, Np, Nc)] / ours.median_ms, ratio_best, diff,
                                   bool(diff <= CRITERION_RTOL)))
    return rows


def _times(s: EngineStats) -> str:
    return f"{s.median_ms:.3f} / {s.p99_ms:.3f} / {s.max_ms:.2f}"


def table(rows: list[CasadiBenchRow]) -> str:
    """The rows as a Markdown table, then the Flat Nc = 1 ratio against the best CasADi
    model and a flag for every configuration whose criteria disagree."""
    head = ("| controller | Np | Nc | ours median / p99 / max (ms) | CasADi+qpOASES (ms) | "
            "CasADi+DAQP (ms) | best CasADi / ours | criterion ours / qpOASES / DAQP (px) | "
            "rel. diff | not converged ours / qpOASES / DAQP |")
    lines = [head, "|" + "---|" * 10]
    notes = []
    for r in rows:
        o, q, d = r.ours, r.casadi_qpoases, r.casadi_daqp
        lines.append(
            f"| {r.controller} | {r.Np} | {r.Nc} | {_times(o)} | {_times(q)} | {_times(d)} | "
            f"{r.ratio:.2f} | {o.criterion_px:.1f} / {q.criterion_px:.1f} / {d.criterion_px:.1f} | "
            f"{100 * r.criterion_rel_diff:.2f} % | {o.not_converged} / {q.not_converged} / "
            f"{d.not_converged} |")
        if r.ratio_best_model is not None:
            notes.append(f"{r.controller} Np={r.Np} Nc={r.Nc}: best CasADi median at Nc = 1 "
                         f"(NL-MPC or Flat-MPC) / ours: {r.ratio_best_model:.2f}")
        if not r.criteria_agree:
            notes.append(f"FLAG: {r.controller} Np={r.Np} Nc={r.Nc}: the CasADi criteria differ "
                         f"from ours by {100 * r.criterion_rel_diff:.2f} % (more than "
                         f"{100 * CRITERION_RTOL:g} %)")
    return "\n".join([*lines, *notes])


def describe_machine() -> str:
    return f"{machine()}; casadi {casadi_module().__version__}"


def write_json(rows: list[CasadiBenchRow], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_file_atomic(path, dumps({"rows": [asdict(r) for r in rows],
                                   "criterion_rtol": CRITERION_RTOL,
                                   "machine": describe_machine()}))
