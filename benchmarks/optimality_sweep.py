"""The optimality sweep of docs/solver.md: the SQP against SLSQP on 12 samples of 210
instances (tests/control/test_solver.py's sampler), with the solver's options and the flat
model's V smoothing chosen on the command line.

    python benchmarks/optimality_sweep.py                      # the defaults
    python benchmarks/optimality_sweep.py --plain 1e-9 1e-3    # plain Gauss-Newton, two RV

Prints one line per RV: instances compared, those short of SLSQP, the iterations of the
flat Nc >= 2 instances, and the SLSQP-infeasible ones where SQP violates the actuators more.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import tests.control.test_solver as sweep

from flatvpc.control import Globalization, HessianApprox

SEEDS = (2024, *range(1, 12))


def _plain_config(base: Any) -> Any:
    """``config`` of the sampler with plain Gauss-Newton and a monotone search."""
    def config(*args: Any, solver: Any = None, **kwargs: Any) -> Any:
        if solver is not None:
            solver = replace(solver, hessian_approx=HessianApprox.GAUSS_NEWTON,
                             globalization=Globalization.MERIT_BACKTRACKING)
        return base(*args, solver=solver, **kwargs)
    return config


def run(rv: float) -> str:
    sweep.RV = rv
    compared = short = worse = 0
    iters: list[int] = []
    for seed in SEEDS:
        recs = sweep.sample(seed)
        kept = [r for r in recs if r.compared]
        compared += len(kept)
        short += len(sweep._bad(kept))
        iters += [r.sqp.iterations for r in recs if r.model == "flat" and r.Nc > 1]
        worse += sum(not r.feasible and r.sqp.lin.hard_violation > r.slsqp_hard + sweep.FEAS
                     for r in recs if not r.compared)
    return (f"RV {rv:g}: compared {compared}, short of SLSQP {short}; flat Nc >= 2 iterations "
            f"median {np.median(iters):.0f}, p95 {np.percentile(iters, 95):.0f}; "
            f"SLSQP-infeasible where SQP violates the actuators more: {worse}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rv", nargs="*", type=float, default=[sweep.RV])
    parser.add_argument("--plain", action="store_true",
                        help="plain Gauss-Newton with a monotone search")
    args = parser.parse_args()
    if args.plain:
        sweep.config = _plain_config(sweep.config)
    for rv in args.rv:
        print(run(rv), flush=True)


if __name__ == "__main__":
    main()
