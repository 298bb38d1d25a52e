"""Per-step time of this tree against another checkout, interleaved: the ratio that
docs/solver.md and the closing notes report.

    git worktree add /tmp/before 977f381
    python benchmarks/step_ratio.py /tmp/before --pairs 8

Each pair runs exp1 (300 steps after a warm-up) with Flat-MPC and NL-MPC in a fresh
process of the other checkout, then of this one; the median step of each run is compared,
and the median of the ratios printed with the criteria (which must be equal).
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

#: Runs in the checkout given by PYTHONPATH; it knows both the old and the new model API.
PROBE = """
import json
from dataclasses import replace
import numpy as np
from flatvpc.sim.scenario import load_shipped
from flatvpc.sim.runner import simulate
out = {}
for model in ("flat", "nonlinear"):
    try:
        from flatvpc.control.config import PredictionModel
        sc = load_shipped("exp1").with_model(PredictionModel(model))
    except ImportError:
        sc = load_shipped("exp1").with_model(model)
    simulate(replace(sc, spec=sc.spec.model_copy(update={"duration_s": 0.5})))
    log = simulate(replace(sc, spec=sc.spec.model_copy(update={"duration_s": 30.0})))
    out[model] = [float(np.median(log.solve_ms)), float(log.criterion_px)]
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
    runs: dict[str, list[dict[str, list[float]]]] = {"other": [], "this": []}
    for _ in range(args.pairs):
        runs["other"].append(_probe(args.other.resolve()))
        runs["this"].append(_probe(HERE))
    for model in ("flat", "nonlinear"):
        old = [r[model][0] for r in runs["other"]]
        new = [r[model][0] for r in runs["this"]]
        ratios = [n / o for o, n in zip(old, new, strict=True)]
        same = runs["other"][0][model][1] == runs["this"][0][model][1]
        print(f"{model}: median step {statistics.median(new):.3f} ms (this) against "
              f"{statistics.median(old):.3f} ms (other); median ratio this/other "
              f"{statistics.median(ratios):.3f} over {args.pairs} pairs "
              f"(range {min(ratios):.3f}-{max(ratios):.3f}); criterion equal: {same}")


if __name__ == "__main__":
    main()
