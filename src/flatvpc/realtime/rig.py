"""Software-in-the-loop rig: the same loop as on a bench, with a simulated world.

The world is a Khepera II emulator on a pseudo-terminal (the robot and its serial port)
and a synthetic camera that renders what the *true* camera sees. Each period the robot
moves by Te (exact integration of the wheel speeds it last received), a frame is rendered,
the ArUco detector finds the marker, the controller runs, and the Khepera driver writes the
speed command to the pty, where the emulator reads it: every code path of a real bench
except the physics and the optics.

Faults for tests: the marker hidden over a time window, the serial link dropped over
another (in simulated seconds).

The marker's height: the world's marker is drawn at the scenario's ``[plant]
marker_height_m`` when it sets one (> 0), as ``flatvpc run`` measures it (parallax), else at
the detector's ``MarkerSpec.height_m``. The detector compensates the height it is given
(``run_sil``'s ``marker``, ``realtime --marker-height``): the same height, no parallax left;
``--marker-height 0``, the image point of the marker itself, as in ``flatvpc run``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flatvpc.control.config import VPCConfig, horizon_at
from flatvpc.control.controllers import Controller, make_controller
from flatvpc.realtime.drivers import KheperaDriver, SerialSettings
from flatvpc.realtime.emulator import KheperaEmulator
from flatvpc.realtime.loop import LoopConfig, LoopResult, PeriodRecord, RealtimeLoop
from flatvpc.realtime.signals import SignalGuard
from flatvpc.realtime.vision import ArucoDetector, Frame, MarkerSpec, SyntheticRenderer
from flatvpc.types import Posture, Px2

if TYPE_CHECKING:  # the rig runs a scenario of the simulation layer, passed in
    from flatvpc.sim.scenario import Scenario


@dataclass(frozen=True)
class Faults:
    """Fault windows in simulated seconds: ``(start_s, duration_s)`` or None."""

    hide_marker: tuple[float, float] | None = None
    drop_link: tuple[float, float] | None = None
    stall_camera: tuple[float, float] | None = None  # the read blocks over the whole window


def _inside(window: tuple[float, float] | None, t: float) -> bool:
    return window is not None and window[0] <= t < window[0] + window[1]


class SyntheticSource:
    """Renders the emulator's robot as the true camera sees it, hiding the marker on demand;
    ``stall_wall_s``: the next read blocks this long first (an IP camera that stops sending),
    then renders the robot where it is by then."""

    def __init__(self, renderer: SyntheticRenderer, emulator: KheperaEmulator) -> None:
        self.renderer = renderer
        self.emulator = emulator
        self.hidden = False
        self.stall_wall_s = 0.0

    def grab(self) -> Frame:
        import time

        if self.stall_wall_s > 0.0:
            stall, self.stall_wall_s = self.stall_wall_s, 0.0
            time.sleep(stall)
        return Frame(self.renderer.render(self.emulator.state, hide_marker=self.hidden),
                     time.monotonic())

    def close(self) -> None:
        pass


#: The rig's marker when the caller gives none (its height: the world's, see ``world_marker``).
DEFAULT_MARKER = MarkerSpec(size_m=0.05, height_m=0.03, offset_m=(0.0, 0.0))


def world_marker(scenario: Scenario, marker: MarkerSpec) -> MarkerSpec:
    """The marker as the world has it: ``marker`` at the scenario's ``[plant]
    marker_height_m`` when that is set (> 0), else ``marker`` itself."""
    plant = scenario.plant
    if plant is None or plant.marker_height_m == 0.0:
        return marker
    return replace(marker, height_m=plant.marker_height_m)


def run_sil(scenario: Scenario, out_log: Path, duration_s: float, speedup: float = 1.0,
            Te_s: float | None = None, faults: Faults = Faults(), max_lost_steps: int = 5,
            marker: MarkerSpec | None = None, noise_std: float = 2.0,
            rng: np.random.Generator | None = None, compensate_delay: bool = False,
            guard: SignalGuard | None = None,
            on_period: Callable[[PeriodRecord], None] | None = None,
            stall_limit_s: float = 1.0) -> LoopResult:
    """Run the scenario's controller in the software-in-the-loop rig.

    ``guard``: the caller's signal guard; signals during the start-up are deferred to the
    loop, which then stops the robot at once (the stop is acknowledged like any other).
    ``marker``: the detector's marker (its height is the one compensated); the world draws
    it at the ``[plant]`` marker height if the scenario sets one (``world_marker``). Without
    it, the detector is given the world's marker (no parallax left).
    """
    if guard is None:
        with SignalGuard() as own:
            return run_sil(scenario, out_log, duration_s, speedup, Te_s, faults, max_lost_steps,
                           marker, noise_std, rng, compensate_delay, own, on_period,
                           stall_limit_s)
    with guard.defer():
        config = scenario.config if Te_s is None else replace(
            scenario.config, horizon=horizon_at(scenario.config.horizon, Te_s,
                                                scenario.spec.controller.Tp_s))
        loop_cfg = LoopConfig(Te_s=config.Te_s, duration_s=duration_s, speedup=speedup,
                              max_lost_steps=max_lost_steps, compensate_delay=compensate_delay,
                              stall_limit_s=stall_limit_s)
        seen = world_marker(scenario, marker or DEFAULT_MARKER)
        marker = marker or seen
        rng = rng if rng is not None else np.random.default_rng(scenario.spec.seed)
        renderer = SyntheticRenderer(scenario.true_camera, seen, noise_std=noise_std, rng=rng)
        K = scenario.true_camera.intrinsics.K  # the detector knows the lens (calibration)
        detector = ArucoDetector(K, None, marker, floor=scenario.true_camera)
        controller = make_controller(config, scenario.model_camera, scenario.model_x0_m_rad)
        emulator = KheperaEmulator(scenario.x0_m_rad, scenario.actuator, scenario.plant)
    with emulator:
        with guard.defer():
            driver = KheperaDriver(SerialSettings(port=emulator.port, timeout_s=0.05),
                                   scenario.actuator)
        try:
            loop = _sil_loop(scenario, config, loop_cfg, faults, speedup, renderer, detector,
                             controller, emulator, driver, out_log, on_period)
            return loop.run(guard)
        finally:
            with guard.defer():
                driver.close()


def _sil_loop(scenario: Scenario, config: VPCConfig, loop_cfg: LoopConfig, faults: Faults,
              speedup: float, renderer: SyntheticRenderer, detector: ArucoDetector,
              controller: Controller, emulator: KheperaEmulator,
              driver: KheperaDriver, out_log: Path,
              on_period: Callable[[PeriodRecord], None] | None = None) -> RealtimeLoop:
    """The loop over the emulated world: the robot moves one period per tick, faults applied."""
    source = SyntheticSource(renderer, emulator)
    dropped = False  # the link is dropped once, at the window's start
    stalled = False  # the camera stalls once, at the window's start

    def world_tick(k: int) -> None:
        nonlocal dropped, stalled
        t = k * config.Te_s
        if k > 0:
            emulator.advance(config.Te_s)
        source.hidden = _inside(faults.hide_marker, t)
        if faults.drop_link is not None and not dropped and t >= faults.drop_link[0]:
            emulator.drop_link(faults.drop_link[1] / speedup)
            dropped = True
        if faults.stall_camera is not None and not stalled and t >= faults.stall_camera[0]:
            source.stall_wall_s = faults.stall_camera[1] / speedup
            stalled = True

    def truth() -> tuple[Px2, Posture]:
        x = emulator.state
        return scenario.true_camera.project(x[:2]), x

    i = scenario.true_camera.intrinsics
    return RealtimeLoop(controller, source, detector, driver, scenario.reference, loop_cfg,
                        out_log, world_tick=world_tick, truth=truth, on_period=on_period,
                        frame_size_px=(i.width_px, i.height_px))
