"""Campaign throughput: N runs of exp1's length (40 s, 400 steps) through the process pool.

Run: ``python benchmarks/campaign.py [--runs 1000] [--workers 2] [--controller flat]
[--json PATH]``.

What it measures, in this order:

1. the campaign's load: parsing, and building every planned run's scenario once (the
   validation ``load_campaign`` does before anything runs);
2. a profile of ``execute``'s pieces in this process, on ``--profile`` runs: the scenario
   build, the closed loop (of which the controller's steps: ``solve_ms`` is measured
   around each whole step) and the metrics;
3. the start of a fresh pool of ``--workers`` processes (a trivial task on each);
4. the campaign itself, end to end through ``run_campaign`` (as ``flatvpc campaign
   --workers N`` runs it: pool start, runs, results flushed every 200 runs, the summary and
   its figures), then the summary alone again, and one write of the whole results table.

It reports runs/s and runs/s per core, the 10^4-run time extrapolated linearly from the N
runs measured (it says so; it measures 10^4 only with ``--runs 10000``), and how the
workers' core-seconds (wall time x workers) divide: the controller's steps, the rest of
``execute`` (scenario build, the simulated process and the log, the metrics), and what is
outside ``execute`` (process start, sending runs and rows, writing the results and the
summary, workers idle at the end).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq  # type: ignore[import-untyped]

from flatvpc.report.campaign.command import run_campaign
from flatvpc.report.campaign.executors import PoolExecutor
from flatvpc.report.campaign.results import read_results
from flatvpc.report.campaign.runs import identity, plan
from flatvpc.report.campaign.spec import Campaign, from_data
from flatvpc.report.campaign.summary import write_summary
from flatvpc.report.metrics import metrics
from flatvpc.sim import scenario as S
from flatvpc.sim.runner import simulate

TARGET_RUNS = 10_000
TARGET_S = 600.0


def bench_campaign(runs: int, controller: str) -> dict[str, Any]:
    """exp1 as it ships (40 s, 0.3 px noise), the start heading drawn in [30, 60] deg."""
    return {"name": "bench-throughput", "base": "exp1", "samples": runs, "seed": 1,
            "controllers": [controller],
            "vary": [{"key": "robot.theta0_deg", "uniform": [30.0, 60.0]}]}


def profile_execute(campaign: Campaign, count: int) -> dict[str, float]:
    """Mean seconds per run of ``execute``'s pieces, measured here on ``count`` runs."""
    t = {"build_s": 0.0, "loop_s": 0.0, "controller_s": 0.0, "metrics_s": 0.0, "steps": 0.0}
    chosen = plan(campaign)[:count]
    for run in chosen:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            t0 = time.perf_counter()
            scenario = S.build(run.scenario, run.source)
            t1 = time.perf_counter()
            log = simulate(scenario, run.seed)
            t2 = time.perf_counter()
            metrics(log, scenario.config, scenario.spec.name, scenario.config.model.name,
                    scenario.spec.transient_s, scenario.spec.measurement.noise_px,
                    scenario.forbidden)
            t3 = time.perf_counter()
        t["build_s"] += t1 - t0
        t["loop_s"] += t2 - t1
        t["controller_s"] += float(np.sum(log.solve_ms)) / 1e3
        t["metrics_s"] += t3 - t2
        t["steps"] += len(log.t_s)
    return {k: v / len(chosen) for k, v in t.items()}


def pool_start_s(campaign: Campaign, workers: int) -> float:
    """Seconds for a fresh pool to return a trivial task from each of its workers."""
    pool = PoolExecutor(workers)
    try:
        t0 = time.perf_counter()
        list(pool.map_unordered(identity, plan(campaign)[:workers]))
        return time.perf_counter() - t0
    finally:
        pool.close()


def measure(runs: int, workers: int, controller: str, profile: int) -> dict[str, Any]:
    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    campaign = from_data(bench_campaign(runs, controller), "benchmark")
    load_s = time.perf_counter() - t0
    prof = profile_execute(campaign, min(profile, runs))
    start_s = pool_start_s(campaign, workers)
    with tempfile.TemporaryDirectory(prefix="flatvpc-bench-campaign-") as tmp:
        out = Path(tmp) / "out"
        t0 = time.perf_counter()
        done = run_campaign(campaign, out, workers=workers, progress=False)
        wall_s = time.perf_counter() - t0
        if done.ran != runs or done.summary is None:
            raise SystemExit(f"benchmark: {done.ran} of {runs} runs ran, summary {done.summary}")
        table = read_results(out)
        t0 = time.perf_counter()
        write_summary(table, campaign, Path(tmp) / "summary-again")
        summary_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        pq.write_table(table, Path(tmp) / "again.parquet")
        write_s = time.perf_counter() - t0
    load_after = os.getloadavg()[0]
    d = table.to_pydict()
    statuses = d["status"]
    steps = np.array([s or 0 for s in d["steps"]], dtype=float)
    mean_ms = np.array([math.nan if v is None else v for v in d["solve_ms_mean"]], dtype=float)
    controller_s = float(np.nansum(mean_ms * steps) / 1e3)
    execute_s = float(np.sum(d["wall_s"]))
    core_s = wall_s * workers
    rate = runs / wall_s
    per_run_s = wall_s / runs
    cores = min(workers, os.cpu_count() or workers)
    return {
        "runs": runs, "workers": workers, "cores": cores, "cpu_count": os.cpu_count(),
        "controller": controller, "steps_per_run": float(np.mean(steps)),
        "completed": statuses.count("completed"), "fault": statuses.count("fault"),
        "failed": statuses.count("failed"),
        "load_s": load_s, "campaign_wall_s": wall_s, "runs_per_s": rate,
        "runs_per_s_per_core": rate / cores,
        "extrapolated_1e4_s": TARGET_RUNS * per_run_s,
        "extrapolated_1e4_load_s": load_s * TARGET_RUNS / runs,
        "extrapolated": runs != TARGET_RUNS,
        "core_s": core_s, "execute_s": execute_s, "controller_s": controller_s,
        "share_controller": controller_s / core_s,
        "share_execute_other": (execute_s - controller_s) / core_s,
        "share_outside_execute": (core_s - execute_s) / core_s,
        "share_outside_controller": 1.0 - controller_s / core_s,
        "pool_start_s": start_s, "summary_s": summary_s, "results_write_s": write_s,
        "profile_runs": min(profile, runs), "profile": prof,
        "step_ms_mean": 1e3 * controller_s / float(np.sum(steps)) if steps.sum() else math.nan,
        "loadavg_1min_before": load_before, "loadavg_1min_after": load_after,
    }


def report(r: dict[str, Any]) -> str:
    p = r["profile"]
    per_run_ms = 1e3 * r["campaign_wall_s"] * r["cores"] / r["runs"]
    prof_total = p["build_s"] + p["loop_s"] + p["metrics_s"]
    lines = [
        f"campaign throughput: {r['runs']} runs of exp1's length ({r['steps_per_run']:.0f} steps, "
        f"controller {r['controller']}), --workers {r['workers']} on {r['cpu_count']} cores",
        f"  statuses: {r['completed']} completed, {r['fault']} fault, {r['failed']} failed",
        f"  load (parse + build every run's scenario once): {r['load_s']:.2f} s",
        f"  campaign, end to end: {r['campaign_wall_s']:.2f} s -> {r['runs_per_s']:.2f} runs/s, "
        f"{r['runs_per_s_per_core']:.2f} runs/s per core ({per_run_ms:.0f} ms per run per core)",
        f"  10^4 runs: {r['extrapolated_1e4_s']:.0f} s ({r['extrapolated_1e4_s'] / 60:.1f} min) + "
        f"{r['extrapolated_1e4_load_s']:.0f} s load"
        + (f", EXTRAPOLATED linearly from {r['runs']} runs" if r["extrapolated"] else ", measured")
        + f"; target {TARGET_RUNS} runs in {TARGET_S / 60:.0f} min: "
        + ("met" if r["extrapolated_1e4_s"] + r["extrapolated_1e4_load_s"] <= TARGET_S
           else f"missed by x{(r['extrapolated_1e4_s'] + r['extrapolated_1e4_load_s']) / TARGET_S:.2f}"),
        f"  workers' core-seconds ({r['workers']} x wall = {r['core_s']:.1f} s):",
        f"    controller steps (solve_ms_mean x steps): {100 * r['share_controller']:5.1f} % "
        f"({r['step_ms_mean']:.2f} ms per step)",
        f"    rest of execute (scenario build, process, log, metrics): "
        f"{100 * r['share_execute_other']:5.1f} %",
        f"    outside execute (process start, sending runs/rows, results, summary, idle): "
        f"{100 * r['share_outside_execute']:5.1f} %",
        f"    -> outside the controller: {100 * r['share_outside_controller']:.1f} %",
        f"  execute's pieces, in this process on {r['profile_runs']} runs (mean per run): "
        f"build {1e3 * p['build_s']:.1f} ms, closed loop {1e3 * p['loop_s']:.0f} ms (controller "
        f"{1e3 * p['controller_s']:.0f} ms, process + log {1e3 * (p['loop_s'] - p['controller_s']):.0f}"
        f" ms), metrics {1e3 * p['metrics_s']:.1f} ms; controller share "
        f"{100 * p['controller_s'] / prof_total:.1f} %",
        f"  step time in the pool {r['step_ms_mean']:.2f} ms against "
        f"{1e3 * p['controller_s'] / max(p['steps'], 1):.2f} ms in this process alone; 1-min load "
        f"average {r['loadavg_1min_before']:.2f} before, {r['loadavg_1min_after']:.2f} after "
        f"(above {r['cpu_count']}: other processes shared the cores, the rates are low)",
        f"  one-off costs: pool start {r['pool_start_s']:.2f} s, summary + figures "
        f"{r['summary_s']:.2f} s, one write of the whole results.parquet "
        f"{1e3 * r['results_write_s']:.0f} ms",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000, help="runs timed (default 1000)")
    ap.add_argument("--workers", type=int, default=2, help="pool processes (default 2)")
    ap.add_argument("--controller", default="flat", help="the registered model run (default flat)")
    ap.add_argument("--profile", type=int, default=20,
                    help="runs profiled piece by piece in this process (default 20)")
    ap.add_argument("--json", type=Path, help="also write the numbers to this JSON file")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.workers < 1 or args.profile < 1:
        ap.error("--runs, --workers and --profile must be >= 1")
    r = measure(args.runs, args.workers, args.controller, args.profile)
    print(report(r))
    if args.json is not None:
        args.json.write_text(json.dumps(r, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
