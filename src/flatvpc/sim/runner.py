"""Run a scenario: build the controller and the process, then the closed loop."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from flatvpc.control.controllers import make_controller
from flatvpc.sim.closed_loop import ClosedLoopLog, run_closed_loop
from flatvpc.sim.process import Process
from flatvpc.sim.scenario import Scenario


def simulate(scenario: Scenario, seed: int | None = None,
             on_step: Callable[[int], None] | None = None) -> ClosedLoopLog:
    """Simulate the scenario; deterministic for a given seed (default: the scenario's)."""
    rng = np.random.default_rng(scenario.spec.seed if seed is None else seed)
    controller = make_controller(scenario.config, scenario.model_camera, scenario.model_x0_m_rad)
    process = Process(scenario.true_camera, scenario.x0_m_rad, scenario.config.Te_s,
                      scenario.actuator, scenario.measurement, scenario.delay_steps,
                      scenario.plant, scenario.detector)
    return run_closed_loop(controller, process, None,
                           scenario.reference, scenario.steps, rng, on_step)
