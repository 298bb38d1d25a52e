"""Median step time of the compiled NL-MPC and Flat-MPC against the horizons: Np = 5, 10,
20, 40 and Nc = 1, 2, 5, Np, on the bench's closed loop (exp1, the rows of
``flatvpc bench``: NL-MPC with a rate penalty at Nc > 1). The table and figure of
``docs/solver.md``, "Scaling".

    python benchmarks/scaling.py --steps 200 --figure docs/figures/solver-scaling.png

Each configuration runs after a warm-up, ``--repeats`` times interleaved with the others;
the per-step times are pooled. ``--python`` times the pure-Python reference instead.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from flatvpc.control.predictors import FlatModel, NonlinearModel
from flatvpc.control.solver import SolveStatus
from flatvpc.report.bench import _variant
from flatvpc.sim.runner import simulate
from flatvpc.sim.scenario import load_shipped

NP = (5, 10, 20, 40)


def _plan() -> list[tuple[str, int, int]]:
    return [(model, Np, Nc) for model in ("flat", "nonlinear") for Np in NP
            for Nc in sorted({1, 2, 5, Np})]


def run(steps: int, repeats: int, python: bool) -> list[dict[str, object]]:
    base = load_shipped("exp1")
    solver = {"compiled": not python}
    plan = _plan()
    scenarios = [_variant(base, steps, Np, Nc, FlatModel() if m == "flat" else NonlinearModel(),
                          m == "flat", solver) for m, Np, Nc in plan]
    times: list[list[np.ndarray]] = [[] for _ in plan]
    unconverged = [0] * len(plan)
    for _ in range(repeats):
        for i, sc in enumerate(scenarios):
            simulate(replace(sc, spec=sc.spec.model_copy(update={"duration_s": 0.5})))
            log = simulate(sc)
            times[i].append(log.solve_ms)
            unconverged[i] = sum(r.solver_status is not SolveStatus.CONVERGED for r in log.results)
    return [{"model": m, "Np": Np, "Nc": Nc, "median_ms": float(np.median(np.concatenate(t))),
             "p99_ms": float(np.percentile(np.concatenate(t), 99)), "not_converged": nc}
            for (m, Np, Nc), t, nc in zip(plan, times, unconverged, strict=True)]


def table(rows: list[dict[str, object]]) -> str:
    lines = ["| model | Np | Nc=1 | Nc=2 | Nc=5 | Nc=Np |", "|---|---|---|---|---|---|"]
    for m in ("flat", "nonlinear"):
        for Np in NP:
            cells = {int(str(r["Nc"])): r for r in rows if r["model"] == m and r["Np"] == Np}
            out = []
            for Nc in (1, 2, 5, Np):
                r = cells.get(Nc)
                out.append("-" if r is None else f"{float(str(r['median_ms'])):.3f}")
            lines.append(f"| {m} | {Np} | " + " | ".join(out) + " |")
    return "\n".join(lines)


def figure(rows: list[dict[str, object]], path: Path) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, m in zip(axes, ("flat", "nonlinear"), strict=True):
        for label, pick in (("Nc = 1", lambda Np: 1), ("Nc = 2", lambda Np: 2),
                            ("Nc = 5", lambda Np: 5), ("Nc = Np", lambda Np: Np)):
            pts = [(Np, float(str(r["median_ms"]))) for Np in NP for r in rows
                   if r["model"] == m and r["Np"] == Np and r["Nc"] == pick(Np)]
            ax.plot(*zip(*pts, strict=True), marker="o", label=label)
        ax.set_title("Flat-MPC" if m == "flat" else "NL-MPC")
        ax.set_xlabel("prediction horizon Np")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks(NP, [str(Np) for Np in NP])
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("median step time (ms)")
    axes[1].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--python", action="store_true", help="the pure-Python reference")
    parser.add_argument("--figure", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    rows = run(args.steps, args.repeats, args.python)
    print(table(rows))
    for r in rows:
        if r["not_converged"]:
            print(f"{r['model']} Np={r['Np']} Nc={r['Nc']}: {r['not_converged']} steps not converged")
    if args.figure is not None:
        figure(rows, args.figure)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
