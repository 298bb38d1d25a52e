"""The estimator's cost per step, against the step without it, interleaved in one process.

    python benchmarks/estimator_cost.py [--repeats 7] [--steps 300]

exp1 (Flat-MPC, Np = 10, Nc = 1, and NL-MPC) closed on its own process, once with the
paper's IMC and once with the EKF (``[controller] estimator``), compiled and pure Python;
the blocks alternate, and each block's median step is kept. Prints the median of those
medians, the ratio EKF / IMC and the estimator's cost (EKF - IMC) for each.

The compiled kernels (the step's and the EKF's) are loaded, or compiled, first
(``compile_foreground``), and each run's step is checked to be the one its line names.
"""

from __future__ import annotations

import argparse
import statistics
from dataclasses import replace

import numpy as np

from flatvpc.control.compiled import compile_foreground
from flatvpc.control.controllers import STEP_COMPILED, STEP_PYTHON
from flatvpc.control.options import EstimatorKind
from flatvpc.sim.runner import simulate
from flatvpc.sim.scenario import Scenario, load_shipped


def _variant(sc: Scenario, estimator: EstimatorKind, compiled: bool, steps: int) -> Scenario:
    cfg = sc.config
    cfg = replace(cfg, imc=replace(cfg.imc, estimator=estimator),
                  solver=replace(cfg.solver, compiled=compiled))
    spec = sc.spec.model_copy(update={"duration_s": steps * cfg.Te_s})
    return replace(sc, config=cfg, spec=spec)


def _median_step_ms(sc: Scenario) -> float:
    log = simulate(sc)
    expected = STEP_COMPILED if sc.config.solver.compiled else STEP_PYTHON
    if log.step != expected:  # e.g. the compiled step fell back to Python
        raise SystemExit(f"the run's step is {log.step!r}, not {expected!r}")
    return float(np.median(log.solve_ms))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    compile_foreground()
    base = load_shipped("exp1")
    for model in ("flat", "nonlinear"):
        for compiled in (True, False):
            sc = base.with_model(model)
            pair = {k: _variant(sc, k, compiled, args.steps)
                    for k in (EstimatorKind.NONE, EstimatorKind.EKF)}
            for v in pair.values():  # warm-up: the compiled step loaded, caches filled
                _median_step_ms(replace(v, spec=v.spec.model_copy(update={"duration_s": 1.0})))
            times: dict[EstimatorKind, list[float]] = {k: [] for k in pair}
            for _ in range(args.repeats):
                for kind, v in pair.items():
                    times[kind].append(_median_step_ms(v))
            imc, est = (statistics.median(times[k]) for k in pair)
            step = "compiled" if compiled else "pure Python"
            print(f"{model:9s} {step:11s} IMC {imc:.4f} ms, EKF {est:.4f} ms, "
                  f"ratio {est / imc:.2f}, EKF cost {1e3 * (est - imc):.1f} us "
                  f"(median of {args.repeats} interleaved blocks)", flush=True)


if __name__ == "__main__":
    main()
