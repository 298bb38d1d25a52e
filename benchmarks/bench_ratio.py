"""The bench's four target rows (Flat-MPC and NL-MPC at Np = 10, Nc = 1 and 10) in this
tree against another checkout, interleaved: the ratios ``docs/solver.md`` reports for a
change of the compiled step.

    git worktree add /tmp/before <commit>
    python benchmarks/bench_ratio.py /tmp/before --pairs 8

Each pair runs the rows (exp1, 300 steps after a 5-step warm-up) in a fresh process of the
other checkout, then of this one (each compiles or loads its own compiled step first); the
median step of each run is compared, and the median ratio printed with the range, the
medians, the p99s and whether the criteria are equal.
"""

from __future__ import annotations

import statistics

from step_ratio import paired_runs  # the script's own folder is on sys.path

PROBE = """
import json
from dataclasses import replace
import numpy as np
from flatvpc.control.compiled import compile_now
from flatvpc.control.options import SolverKind
from flatvpc.report.bench import BENCH_SCENARIO, CONTROLLERS, _variant
from flatvpc.sim.runner import simulate
from flatvpc.sim.scenario import load_shipped
compile_now()
base = load_shipped(BENCH_SCENARIO)
out = {}
for Np, Nc in ((10, 1), (10, 10)):
    for label, model, smooths, opts in CONTROLLERS[:2]:
        sc = _variant(base, 300, Np, Nc, model, smooths, {"method": SolverKind.SQP, **opts})
        simulate(replace(sc, spec=sc.spec.model_copy(update={"duration_s": 5 * sc.config.Te_s})))
        log = simulate(sc)
        ms = np.asarray(log.solve_ms)
        out[f"{label} {Np}/{Nc}"] = [float(np.median(ms)), float(np.percentile(ms, 99)),
                                     float(log.criterion_px)]
print(json.dumps(out))
"""


def main() -> None:
    _, other, this = paired_runs(__doc__ or "", PROBE)
    for row in this[0]:
        old, new = [r[row][0] for r in other], [r[row][0] for r in this]
        ratios = [n / o for o, n in zip(old, new, strict=True)]
        print(f"{row}: median ratio this/other {statistics.median(ratios):.3f} "
              f"(range {min(ratios):.3f}-{max(ratios):.3f}); medians "
              f"{statistics.median(new):.4f} against {statistics.median(old):.4f} ms; p99 "
              f"{statistics.median(r[row][1] for r in this):.4f} against "
              f"{statistics.median(r[row][1] for r in other):.4f} ms; criteria equal: "
              f"{this[0][row][2] == other[0][row][2]}")


if __name__ == "__main__":
    main()
