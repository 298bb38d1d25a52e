"""The baselines beside the VPC controllers on the paper's three experiments (issue 13).

Runs exp1, exp2 and exp3 with Flat-MPC (``flat``), NL-MPC (``nonlinear``), classical IBVS
(``ibvs``) and the flatness-based linearising feedback (``flat_feedback``), each with its
default options and the scenario's seed, through the same harness as ``flatvpc run``
(``report.outputs.run_scenario`` and ``report``). Prints a markdown table of the criterion,
the rms and max image error after the transient, the violations (actuator, rate, image
bounds, forbidden area — exp3's is the point: the baselines do not avoid it) and the mean
step time; writes every run's ``metrics.json``/``log.csv`` under ``OUT/<scenario>/<model>/``
and the figures of the exp3 runs (``OUT/exp3/<model>/image_plane.png`` among them).

Run: ``python benchmarks/baselines.py OUT``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import flatvpc.control.controllers  # noqa: F401  (registers the baselines)
from flatvpc.report.outputs import report, run_scenario
from flatvpc.sim.scenario import load_shipped

SCENARIOS = ("exp1", "exp2", "exp3")
CONTROLLERS = ("flat", "nonlinear", "ibvs", "flat_feedback")
#: The runs whose figures are written (the forbidden area that the baselines cross).
FIGURES = ("exp3",)


def run_all(out: Path) -> list[dict[str, Any]]:
    rows = []
    for name in SCENARIOS:
        sc = load_shipped(name)
        for model in CONTROLLERS:
            s2, log = run_scenario(sc, model, progress=False)
            m = report(s2, log, out / name / model, figures=name in FIGURES)
            rows.append(m)
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| scenario | controller | criterion (px) | rms after transient (px) | "
             "max after transient (px) | violations: actuator / rate / image / forbidden | "
             "min clearance (px) | mean step (ms) |",
             "|---|---|---|---|---|---|---|---|"]
    for m in rows:
        v = m["violations"]
        clear = m.get("min_clearance_px")
        lines.append(
            f"| {m['scenario']} | {m['controller']} | {m['criterion_px']:.1f} | "
            f"{m['rms_px_after_transient']:.2f} | {m['max_px_after_transient']:.2f} | "
            f"{v['actuator']} / {v['rate']} / {v['image_bounds']} / {v['forbidden']} | "
            f"{'-' if clear is None else f'{clear:.1f}'} | {m['solve_ms']['mean']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path, help="folder for the runs' outputs and figures")
    args = parser.parse_args(argv)
    rows = run_all(args.out)
    print(table(rows))
    print()
    for model in CONTROLLERS:
        for name in FIGURES:
            print(f"figure: {args.out / name / model / 'image_plane.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
