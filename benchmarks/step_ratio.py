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


def probe(tree: Path, code: str = PROBE) -> dict[str, list[float]]:
    """``code``'s JSON line, run in a fresh process of the checkout ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=tree, check=True,
                          capture_output=True, text=True)
    result: dict[str, list[float]] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def paired_runs(doc: str, code: str = PROBE
                ) -> tuple[int, list[dict[str, list[float]]], list[dict[str, list[float]]]]:
    """The command line's checkout and pairs (``doc``: the script's docstring), and the
    runs of ``code`` in it and in this tree, alternately: (pairs, other, this)."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("other", type=Path, help="the other checkout (its src/ is used)")
    parser.add_argument("--pairs", type=int, default=8)
    args = parser.parse_args()
    other, this = [], []
    for _ in range(args.pairs):
        other.append(probe(args.other.resolve(), code))
        this.append(probe(HERE, code))
    return args.pairs, other, this


def main() -> None:
    pairs, other, this = paired_runs(__doc__ or "")
    for model in ("flat", "nonlinear"):
        old = [r[model][0] for r in other]
        new = [r[model][0] for r in this]
        ratios = [n / o for o, n in zip(old, new, strict=True)]
        same = other[0][model][1] == this[0][model][1]
        print(f"{model}: median step {statistics.median(new):.3f} ms (this) against "
              f"{statistics.median(old):.3f} ms (other); median ratio this/other "
              f"{statistics.median(ratios):.3f} over {pairs} pairs "
              f"(range {min(ratios):.3f}-{max(ratios):.3f}); criterion equal: {same}")


if __name__ == "__main__":
    main()
