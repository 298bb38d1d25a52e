"""The V smoothing of Flat-MPC (``FlatModel.RV``) chosen by closed-loop tracking (issue 19
point 4): Flat-MPC closed loops for each RV x Nc on two references x four plant rows x two
estimators, scored after the transient; docs/solver.md, "Choosing the V smoothing across
the mismatch matrix".

    python benchmarks/rv_study.py --json /tmp/rv_study.json          # run and print
    python benchmarks/rv_study.py --from-json /tmp/rv_study.json     # print again
    python benchmarks/rv_study.py --rv 1e-5 1e-3 --nc 2 --detail     # a part, every run
    python benchmarks/rv_study.py --te 0.02 --rows perfect --estimators none  # Te 0.02 s

The plant rows follow the robustness campaign (``flatvpc/campaigns/robustness.toml``):
exp1 with a noiseless camera, then one mismatch at a time. The agreement with SLSQP per
RV is the optimality sweep's: ``python benchmarks/optimality_sweep.py 1e-5 ... 1e-3``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from flatvpc.report.metrics import metrics
from flatvpc.sim.runner import simulate
from flatvpc.sim.scenario import build, shipped_text

RVS = (1e-5, 3e-5, 1e-4, 3e-4, 1e-3)
NCS = (2, 3, 4, 5)
#: reference name -> [reference] keys replaced in exp1's
REFERENCES: dict[str, dict[str, Any]] = {
    "ellipse": {},
    # 300 x 150 px about exp1's centre (320, 260): u 170..470, v 185..335 px, in the image
    "eight": {"kind": "lemniscate", "half_width_px": 150.0},
}
#: plant row -> (table, key, value) set on exp1 with a noiseless camera
ROWS: dict[str, tuple[tuple[str, str, Any], ...]] = {
    "perfect": (),
    "slip": (("plant", "slip_left", 0.02), ("plant", "slip_right", 0.04)),
    "intr20": (("model_error", "intrinsics_rel", [0.2, 0.2, 0.2, 0.2]),),
    "noise1": (("measurement", "noise_px", 1.0),),
}
ESTIMATORS = ("ekf", "none")
#: the change of w per period is measured after this (s)
SETTLED_S = 5.0
#: a run whose max error after the transient exceeds this (px) has left the path
LOST_PX = 50.0


def scenario_data(rv: float | None, nc: int, reference: str, row: str, estimator: str,
                  te_s: float | None = None) -> dict:
    """exp1's table with the study's changes (noise 0 but in the noise row); ``rv`` None:
    the model's default (Nc = 1 has no smoothing rows); ``te_s``: another period, with
    exp1's one-second horizon (``Tp_s``)."""
    data = tomllib.loads(shipped_text("exp1"))
    data["measurement"]["noise_px"] = 0.0
    data["reference"].update(REFERENCES[reference])
    for table, key, value in ROWS[row]:
        data.setdefault(table, {})[key] = value
    data["controller"].update({"model": "flat", "Nc": nc, "estimator": estimator})
    if rv is not None:
        data["controller"]["RV"] = rv
    if te_s is not None:
        del data["controller"]["Np"]
        data["controller"].update({"Te_s": te_s, "Tp_s": 1.0})
    data["name"] = f"rv-{rv or 0:g}-nc{nc}-{reference}-{row}-{estimator}"
    return data


def run_one(rv: float | None, nc: int, reference: str, row: str, estimator: str,
            te_s: float | None = None) -> dict[str, Any]:
    data = scenario_data(rv, nc, reference, row, estimator, te_s)
    sc = build(data, data["name"])
    t0 = time.perf_counter()
    log = simulate(sc)
    m = metrics(log, sc.config, data["name"], "flat", sc.spec.transient_s,
                sc.spec.measurement.noise_px)
    settled = round(SETTLED_S / sc.config.Te_s)
    dw = np.diff(log.u[settled:, 1])
    return {"rv": rv, "nc": nc, "reference": reference, "row": row, "estimator": estimator,
            "rms": m["rms_px_after_transient"], "max": m["max_px_after_transient"],
            "max_settled": float(log.error_px[settled:].max()),
            "dw_rms": float(np.sqrt(np.mean(dw ** 2))), "ending": m["ending"],
            "not_converged": m["not_converged_steps"], "iterations": m["mean_iterations"],
            "step": log.step,
            "wall_s": time.perf_counter() - t0}


def _fmt(x: float) -> str:
    return f"{x:.2f}" if np.isfinite(x) else "nan"


def _worst_median(values: list[float]) -> str:
    return f"{_fmt(max(values))} / {_fmt(float(np.median(values)))}"


def lost_cases(records: list[dict[str, Any]]) -> set[tuple[str, str, str]]:
    """The (reference, row, estimator) cases off the path (max > LOST_PX) at Nc = 1, where
    there is no smoothing: what loses them is the plant or the estimator, not RV."""
    return {(r["reference"], r["row"], r["estimator"]) for r in records
            if r["nc"] == 1 and r["max"] > LOST_PX}


def table(records: list[dict[str, Any]]) -> str:
    """One row per RV over the cases tracked (not ``lost_cases``): per Nc, the worst /
    median max and the median rms (px); over every Nc the same, the worst and median ratio
    of a run's max to the best max of its case and Nc over RV, the worst / median max after
    SETTLED_S (the approach from rest left out), the median rms change of w per period
    after SETTLED_S (rad/s) over all and over the noise row, the steps not converged and the
    runs of those cases that end off the path (> LOST_PX)."""
    lost = lost_cases(records)
    kept = [r for r in records if r["nc"] > 1
            and (r["reference"], r["row"], r["estimator"]) not in lost]
    rvs = sorted({r["rv"] for r in kept})
    ncs = sorted({r["nc"] for r in kept})
    best: dict[tuple, float] = {}
    for r in kept:
        key = (r["nc"], r["reference"], r["row"], r["estimator"])
        best[key] = min(best.get(key, np.inf), r["max"])
    head = ["RV"] + [f"Nc={n}: max worst / med, rms med" for n in ncs] + \
        ["Nc 2-5: max worst / med", "rms med / worst", "max / best RV's: worst / med",
         "max after 5 s: worst / med", "dw rms med: all / noise row", "steps not converged", "runs > 50 px"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for rv in rvs:
        rs = [r for r in kept if r["rv"] == rv]
        cells = [f"{rv:g}"]
        for n in ncs:
            sub = [r for r in rs if r["nc"] == n]
            mx = np.array([r["max"] for r in sub])
            rms = np.array([r["rms"] for r in sub])
            cells.append(f"{_fmt(mx.max())} / {_fmt(np.median(mx))}, {_fmt(np.median(rms))}")
        mx = np.array([r["max"] for r in rs])
        rms = np.array([r["rms"] for r in rs])
        ratio = np.array([r["max"] / best[(r["nc"], r["reference"], r["row"], r["estimator"])]
                          for r in rs])
        dw = np.median([r["dw_rms"] for r in rs])
        dw_noise = np.median([r["dw_rms"] for r in rs if r["row"] == "noise1"] or [np.nan])
        cells += [f"{_fmt(mx.max())} / {_fmt(np.median(mx))}",
                  f"{_fmt(np.median(rms))} / {_fmt(rms.max())}",
                  f"{_fmt(ratio.max())} / {_fmt(np.median(ratio))}",
                  _worst_median([r["max_settled"] for r in rs]),
                  f"{dw:.2f} / {dw_noise:.2f}",
                  f"{sum(r['not_converged'] for r in rs)}",
                  f"{sum(r['max'] > LOST_PX for r in rs)}"]
        lines.append("| " + " | ".join(cells) + " |")
    base = [r for r in records if r["nc"] == 1 and
            (r["reference"], r["row"], r["estimator"]) not in lost]
    if base:
        mx = np.array([r["max"] for r in base])
        rms = np.array([r["rms"] for r in base])
        dw = np.median([r["dw_rms"] for r in base])
        dw_noise = np.median([r["dw_rms"] for r in base if r["row"] == "noise1"] or [np.nan])
        cells = ["Nc = 1 (no rows)"] + ["-"] * len(ncs) + [
            f"{_fmt(mx.max())} / {_fmt(np.median(mx))}",
            f"{_fmt(np.median(rms))} / {_fmt(rms.max())}", "-",
            _worst_median([r["max_settled"] for r in base]), f"{dw:.2f} / {dw_noise:.2f}",
            f"{sum(r['not_converged'] for r in base)}", f"{sum(r['max'] > LOST_PX for r in base)}"]
        lines.append("| " + " | ".join(cells) + " |")
    runs = len(kept) // max(len(rvs), 1)
    lines.append("")
    lines.append(f"({runs} runs per RV, {len(base)} at Nc = 1; left out, lost at Nc = 1 "
                 "already: " + (", ".join("/".join(c) for c in sorted(lost)) or "none") + ")")
    return "\n".join(lines)


def by_case(records: list[dict[str, Any]], what: str = "max") -> str:
    """``what`` per (reference, row, estimator): at Nc = 1, then per RV the worst over Nc."""
    rvs = sorted({r["rv"] for r in records if r["nc"] > 1})
    cases = sorted({(r["reference"], r["row"], r["estimator"]) for r in records})
    base = any(r["nc"] == 1 for r in records)
    head = ["reference", "row", "estimator"] + (["Nc = 1"] if base else []) + \
        [f"RV {rv:g}" for rv in rvs]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cases:
        mine = [r for r in records if (r["reference"], r["row"], r["estimator"]) == c]
        cells = list(c)
        if base:
            cells.append(_fmt(max([r[what] for r in mine if r["nc"] == 1] or [np.nan])))
        for rv in rvs:
            cells.append(_fmt(max(r[what] for r in mine if r["nc"] > 1 and r["rv"] == rv)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rv", nargs="+", type=float, default=list(RVS))
    parser.add_argument("--nc", nargs="+", type=int, default=list(NCS))
    parser.add_argument("--te", type=float, default=None,
                        help="another period (s), with a one-second horizon")
    parser.add_argument("--references", nargs="+", choices=list(REFERENCES),
                        default=list(REFERENCES))
    parser.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    parser.add_argument("--estimators", nargs="+", choices=ESTIMATORS, default=list(ESTIMATORS))
    parser.add_argument("--json", type=Path, default=None, help="write every run here")
    parser.add_argument("--from-json", type=Path, default=None,
                        help="print the tables of an earlier --json instead of running")
    parser.add_argument("--detail", action="store_true", help="also print every run")
    args = parser.parse_args(argv)
    if args.from_json is not None:
        records = json.loads(args.from_json.read_text())
    else:
        records = []
        t0 = time.perf_counter()
        cases = list(product(args.references, args.rows, args.estimators))
        grid = [(None, 1, *case) for case in cases]
        grid += [(rv, nc, *case) for rv, nc, case in product(args.rv, args.nc, cases)]
        for rv, nc, ref, row, est in grid:
            rec = run_one(rv, nc, ref, row, est, args.te)
            records.append(rec)
            if args.detail:
                print(json.dumps(rec), flush=True)
        print(f"{len(records)} runs in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        if args.json is not None:
            args.json.write_text(json.dumps(records, indent=1))
    print(table(records))
    print()
    print("Worst max after the transient (px) over Nc, per case:\n")
    print(by_case(records, "max"))
    print()
    print("Worst rms after the transient (px) over Nc, per case:\n")
    print(by_case(records, "rms"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
