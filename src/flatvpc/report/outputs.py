"""What ``flatvpc run``, ``flatvpc table1`` and ``flatvpc demo`` write."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeRemainingColumn

from flatvpc.report.atomic import write_json
from flatvpc.report.figures import table1_figure, write_figures
from flatvpc.report.metrics import metrics, write_log, write_metrics, write_timing
from flatvpc.report.provenance import provenance
from flatvpc.sim.closed_loop import ClosedLoopLog
from flatvpc.sim.runner import simulate
from flatvpc.sim.scenario import Scenario, load, shipped_text

#: Steps timed at the start of a run to tell early whether it can run in real time.
EARLY_STEPS = 5


class Table1Row(TypedDict):
    """One row of ``table1.json``: a simulation run by one controller."""

    simulation: str
    controller: str
    criterion_px: float
    mean_ms: float
    median_ms: float
    p95_ms: float
    max_ms: float
    not_converged_steps: int
    step: str | None  # the step whose times these are: "compiled" or "pure Python"


@dataclass
class _ProgressState:
    """The progress of a run: when it began, its length, and the bar once shown."""

    total: int
    t0: float = field(default_factory=time.monotonic)
    t_first_step: float = 0.0  # when step 0 ended (building the controller excluded)
    bar: Progress | None = None
    task: TaskID | None = None


def _early_warning(state: _ProgressState, k: int, Te_s: float, label: str) -> None:
    """After the first steps: a controller slower than its period is said at once, with the
    time the whole run will take, rather than after hours. Timed from the end of the first
    step: building the controller (loading the compiled step) is not a step."""
    if k == 0:
        state.t_first_step = time.monotonic()
    if k != EARLY_STEPS:
        return
    per_step_s = (time.monotonic() - state.t_first_step) / EARLY_STEPS
    if per_step_s > Te_s:
        total_s = per_step_s * state.total
        print(f"flatvpc: warning: {label}: a step takes about {1e3 * per_step_s:.0f} ms, longer "
              f"than Te_s = {1e3 * Te_s:g} ms (not real-time); the run will take about "
              f"{total_s / 60:.1f} min", file=sys.stderr)


@contextmanager
def progress_bar(total: int, label: str, enabled: bool,
              Te_s: float = float("inf")) -> Iterator[Callable[[int], None]]:
    """A rich progress bar of ``total`` steps (the callback takes the index of the step
    done) that only appears once the work has taken more than a second; with a finite
    ``Te_s``, the early warning of a run slower than real time."""
    state = _ProgressState(total)

    def on_step(k: int) -> None:
        _early_warning(state, k, Te_s, label)
        if not enabled:
            return
        if state.bar is None and time.monotonic() - state.t0 > 1.0:
            bar = Progress(TextColumn(label), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                           TimeRemainingColumn(), transient=True)
            bar.start()
            state.bar, state.task = bar, bar.add_task(label, total=total)
        if state.bar is not None and state.task is not None:
            state.bar.update(state.task, completed=k + 1)

    try:
        yield on_step
    finally:
        if state.bar is not None:
            state.bar.stop()


def run_scenario(scenario: Scenario, controller: str | None = None,
                 seed: int | None = None, progress: bool = True) -> tuple[Scenario, ClosedLoopLog]:
    if controller is not None:
        scenario = scenario.with_model(controller)
    with progress_bar(scenario.steps, f"{scenario.spec.name} ({scenario.config.model.name})",
                   progress, scenario.config.Te_s) as on_step:
        log = simulate(scenario, seed, on_step)
    return scenario, log


def report(scenario: Scenario, log: ClosedLoopLog, out: Path, pdf: bool = False,
           figures: bool = True, seed: int | None = None,
           scenario_text: str | None = None) -> dict[str, Any]:
    """Write metrics.json (its ``provenance``: ``seed``, default the scenario's, and the
    step that ran), log.csv, the figures of a run and, given its ``scenario_text``,
    ``scenario.toml`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    # the log first: metrics and figures are derived from it
    write_log(log, out / "log.csv")
    write_timing(log, out / "timing.csv")
    if scenario_text is not None:
        (out / "scenario.toml").write_text(scenario_text)
    m = metrics(log, scenario.config, scenario.spec.name, scenario.config.model.name,
                scenario.spec.transient_s, scenario.spec.measurement.noise_px, scenario.forbidden)
    m["provenance"] = provenance(scenario.spec.seed if seed is None else seed, log.step)
    write_metrics(m, out / "metrics.json")
    if figures:
        write_figures(log, scenario.config, scenario.true_camera, scenario.forbidden,
                      scenario.spec.transient_s, out,
                      f"{scenario.spec.name} ({scenario.config.model.name})", pdf,
                      model_label(scenario), m["forbidden_tolerance_px"])
    return m


def model_label(scenario: Scenario) -> str:
    """The internal model's legend: why it is off the robot when the scenario says (its
    camera's calibration error), e.g. ``internal model (its camera: alpha_u +20 %, alpha_v
    +20 %)``."""
    e = scenario.spec.model_error
    names = ("alpha_u", "alpha_v", "u0", "v0")  # eq. (2)
    parts = [f"{n} {r:+.0%}".replace("%", " %") for n, r in zip(names, e.intrinsics_rel,
                                                                strict=True) if r != 0.0]
    moved = float(np.linalg.norm(e.position_m))
    if moved > 0:
        parts.append(f"centre {1e3 * moved:.0f} mm off")
    if any(e.look_at_m):
        parts.append(f"aim {1e3 * float(np.linalg.norm(e.look_at_m)):.0f} mm off")
    if e.roll_deg:
        parts.append(f"roll {e.roll_deg:+g}°")
    return (f"internal model\n(its camera: {', '.join(parts)})" if parts
            else "internal model")


TABLE1 = ("table1-sim1", "table1-sim2", "table1-sim3")
#: The paper's two controllers (not every registered model).
TABLE1_MODELS = ("nonlinear", "flat")


def table1(out: Path, progress: bool = True) -> list[Table1Row]:
    """The three Table 1 simulations with both controllers and the same solver."""
    rows: list[Table1Row] = []
    with progress_bar(len(TABLE1) * len(TABLE1_MODELS), "table1", progress) as done:
        for name in TABLE1:
            sc = load(name)
            for model in TABLE1_MODELS:
                rows.append(_table1_row(name, model, sc, out, progress=False))
                done(len(rows) - 1)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "table1.json", {"rows": rows})
    (out / "table1.md").write_text(table1_markdown(rows) + "\n")
    fig = table1_figure([dict(r) for r in rows])
    fig.savefig(out / "table1.png", dpi=120, bbox_inches="tight", pad_inches=0.1)
    return rows


def _table1_row(name: str, model: str, sc: Scenario, out: Path, progress: bool) -> Table1Row:
    """One simulation of Table 1 by one controller, its report written."""
    s2, log = run_scenario(sc, model, progress=progress)
    m = report(s2, log, out / name / model, figures=False, scenario_text=shipped_text(name))
    return {"simulation": name, "controller": model, "criterion_px": m["criterion_px"],
            "mean_ms": m["solve_ms"]["mean"], "median_ms": m["solve_ms"]["median"],
            "p95_ms": m["solve_ms"]["p95"], "max_ms": m["solve_ms"]["max"],
            "not_converged_steps": m["not_converged_steps"], "step": log.step}


def table1_step(rows: list[Table1Row]) -> str:
    """The step the times of Table 1 are of, for its title: ``" (times: compiled step)"``,
    ``" (times: pure Python step)"``, or each where the runs differ."""
    steps = sorted({r["step"] for r in rows if r["step"]})
    return f" (times: {' and '.join(steps)} step{'s' if len(steps) > 1 else ''})" if steps else ""


def table1_markdown(rows: list[Table1Row]) -> str:
    """Table 1: criterion and median time per step, the statistic ``table1.png`` draws
    (a median: one slow step, a first call or a preempted one, does not move it)."""
    by = {(r["simulation"], r["controller"]): r for r in rows}
    lines = ["| Comparison | NL-MPC: criterion / median time per step | Flat-MPC: criterion / "
             "median time per step | Flat/NL criterion | NL/Flat median time |",
             "|---|---|---|---|---|"]
    for name in dict.fromkeys(r["simulation"] for r in rows):
        nl, fl = by[(name, "nonlinear")], by[(name, "flat")]
        lines.append(f"| {name} | {nl['criterion_px']:.1f} px / {nl['median_ms']:.2f} ms | "
                     f"{fl['criterion_px']:.1f} px / {fl['median_ms']:.2f} ms | "
                     f"{fl['criterion_px'] / nl['criterion_px']:.2f} | "
                     f"{nl['median_ms'] / fl['median_ms']:.2f} |")
    return "\n".join(lines)
