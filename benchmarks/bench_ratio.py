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

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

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


def _probe(tree: Path) -> dict[str, list[float]]:
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    done = subprocess.run([sys.executable, "-c", PROBE], env=env, cwd=tree, check=True,
                          capture_output=True, text=True)
    result: dict[str, list[float]] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("other", type=Path, help="the other checkout (its src/ is used)")
    parser.add_argument("--pairs", type=int, default=8)
    args = parser.parse_args()
    other: list[dict[str, list[float]]] = []
    this: list[dict[str, list[float]]] = []
    for _ in range(args.pairs):
        other.append(_probe(args.other.resolve()))
        this.append(_probe(HERE))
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
