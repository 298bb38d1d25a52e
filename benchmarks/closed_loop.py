"""Cost of the closed loop outside the controller: exp1 (400 steps) through ``run_closed_loop``.

Run: ``python benchmarks/closed_loop.py [--scenario exp1] [--reps 15] [--json PATH]``.

Each repetition builds the controller and the process as ``simulate`` does (not timed), then
times ``run_closed_loop`` as a whole (reference, measurement, controller, process, log; no
report) and, by wrapping ``controller.step``, the time spent inside the controller's steps.
The rest, loop minus controller, is the cost of the simulation around the controller (issue
10: the whole loop of exp1 within 0.05 s). It also times ``simulate`` end to end (with the
builds). Medians over the repetitions are printed, per run and per step.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from flatvpc.control.controllers import Controller, make_controller
from flatvpc.control.vpc import FailurePolicy, StepResult
from flatvpc.sim import scenario as S
from flatvpc.sim.closed_loop import run_closed_loop
from flatvpc.sim.process import Process
from flatvpc.sim.runner import simulate

TARGET_LOOP_S = 0.05


class TimedController:
    """A ``Controller`` that forwards to ``inner`` and adds up the seconds of its steps."""

    def __init__(self, inner: Controller) -> None:
        self.inner = inner
        self.config = inner.config
        self.camera = inner.camera
        self.step_s = 0.0

    @property
    def model_state(self) -> Any:
        return self.inner.model_state

    @property
    def last_command(self) -> Any:
        return self.inner.last_command

    def reset(self, x0_m_rad: ArrayLike, u_prev: ArrayLike = (0.0, 0.0)) -> None:
        self.inner.reset(x0_m_rad, u_prev)

    def step(self, y_measured_px: ArrayLike | None, reference_px: ArrayLike,
             u_applied_prev: ArrayLike | None = None, lead_s: float = 0.0,
             on_failure: FailurePolicy = FailurePolicy.APPLY_BEST) -> StepResult:
        t0 = time.perf_counter()
        try:
            return self.inner.step(y_measured_px, reference_px, u_applied_prev, lead_s,
                                   on_failure)
        finally:
            self.step_s += time.perf_counter() - t0


def one_run(sc: S.Scenario) -> tuple[float, float, int]:
    """(loop seconds, controller seconds, steps) of one ``run_closed_loop`` of ``sc``."""
    rng = np.random.default_rng(sc.spec.seed)
    controller = TimedController(make_controller(sc.config, sc.model_camera,
                                                 sc.model_x0_m_rad))
    process = Process(sc.true_camera, sc.x0_m_rad, sc.config.Te_s, sc.actuator,
                      sc.measurement, sc.delay_steps)
    t0 = time.perf_counter()
    log = run_closed_loop(controller, process, None, sc.reference, sc.steps, rng)
    loop_s = time.perf_counter() - t0
    return loop_s, controller.step_s, len(log.t_s)


def measure(name: str, reps: int) -> dict[str, Any]:
    sc = S.load_shipped(name)
    one_run(sc)  # warm-up (imports, caches)
    runs = [one_run(sc) for _ in range(reps)]
    steps = runs[0][2]
    loop = [r[0] for r in runs]
    ctl = [r[1] for r in runs]
    rest = [r[0] - r[1] for r in runs]
    sim = []
    for _ in range(reps):
        t0 = time.perf_counter()
        simulate(sc)
        sim.append(time.perf_counter() - t0)
    med = statistics.median
    return {"scenario": name, "steps": steps, "reps": reps,
            "loop_s": med(loop), "controller_s": med(ctl), "outside_controller_s": med(rest),
            "outside_controller_us_per_step": med(rest) / steps * 1e6,
            "controller_us_per_step": med(ctl) / steps * 1e6,
            "controller_share": med(c / lp for c, lp in zip(ctl, loop, strict=True)),
            "simulate_s": med(sim), "target_loop_s": TARGET_LOOP_S}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--scenario", default="exp1", help="shipped scenario (default exp1)")
    parser.add_argument("--reps", type=int, default=15, help="repetitions (default 15)")
    parser.add_argument("--json", type=Path, help="also write the numbers to this file")
    args = parser.parse_args()
    r = measure(args.scenario, max(1, args.reps))
    print(f"{r['scenario']}: {r['steps']} steps, median of {r['reps']} runs")
    print(f"  run_closed_loop      {r['loop_s'] * 1e3:8.2f} ms "
          f"(target {TARGET_LOOP_S * 1e3:.0f} ms for the whole loop)")
    print(f"  inside controller    {r['controller_s'] * 1e3:8.2f} ms "
          f"({r['controller_us_per_step']:.1f} us/step, {r['controller_share']:.0%} of the loop)")
    print(f"  outside controller   {r['outside_controller_s'] * 1e3:8.2f} ms "
          f"({r['outside_controller_us_per_step']:.1f} us/step)")
    print(f"  simulate (builds too){r['simulate_s'] * 1e3:8.2f} ms")
    if args.json is not None:
        args.json.write_text(json.dumps(r, indent=2) + "\n")


if __name__ == "__main__":
    main()
