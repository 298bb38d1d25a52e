"""The loop's frame watchdog and frame checks, with fakes: a camera whose read blocks (an IP
camera that stops sending), a stall longer than the limit, frames of the wrong size, Ctrl-Z.

Before the watchdog (05ff40c) the loop called ``source.grab()`` with no deadline: a read
that blocked left the robot on its last command for as long as it blocked."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatvpc.control import FlatModel, VisualPredictiveController, VPCConfig
from flatvpc.realtime import loop as loop_module
from flatvpc.realtime import signals
from flatvpc.realtime.grabber import STALLED, FrameGrabber
from flatvpc.realtime.loop import Ending, LoopConfig, Mode, RealtimeLoop, loop_metrics
from flatvpc.realtime.signals import SignalGuard
from flatvpc.sim.references import floor_circle
from tests.realtime.test_loop import CAM, X0, FakeClock, FakeDetection, FakeFrame, World

TE = 0.1


class StallingWorld(World):
    """The fake world, with a camera whose read blocks from period ``stall_at`` until the
    robot has been sent ``release_after`` commands during the stall (never, if None)."""

    def __init__(self, stall_at: int, release_after: int | None, size_px=(320, 240)) -> None:
        super().__init__()
        self.stall_at, self.release_after = stall_at, release_after
        self.released = threading.Event()
        self.during_stall: list[np.ndarray] = []
        self.sent_at: list[float] = []  # wall clock of each command during the stall
        self.stall_began = float("nan")
        self.size_px = size_px

    def grab(self) -> FakeFrame:
        if self.k == self.stall_at:
            self.stall_began = time.monotonic()
            self.released.wait(30.0)
        return FakeFrame(np.zeros((self.size_px[1], self.size_px[0], 3), np.uint8), 0.0)

    def detect(self, image: np.ndarray) -> FakeDetection:
        return FakeDetection(CAM.project(self.x[:2]), True)

    def send(self, v: float, w: float) -> np.ndarray:
        u = super().send(v, w)
        if self.k >= self.stall_at and not self.released.is_set():
            self.during_stall.append(u)
            self.sent_at.append(time.monotonic())
            if self.release_after is not None and len(self.during_stall) >= self.release_after:
                self.released.set()
        return u


def _loop(tmp_path, world: World, steps: int, size_px=(320, 240), **cfg) -> RealtimeLoop:
    clock = FakeClock()
    controller = VisualPredictiveController(VPCConfig(model=FlatModel()), CAM, X0)
    ref = floor_circle(CAM, (0.0, 0.5), 0.3, 0.15, start_rad=0.0)
    return RealtimeLoop(controller, world, world, world, ref,
                        LoopConfig(Te_s=TE, duration_s=steps * TE, **cfg), tmp_path / "log.csv",
                        world_tick=world.tick, clock=clock, sleep=clock.sleep,
                        frame_size_px=size_px)


def test_a_stalled_camera_stops_the_robot_every_period_then_tracking_resumes(tmp_path):
    # before: the loop waited inside grab(): no command at all while the camera stalled
    world = StallingWorld(stall_at=10, release_after=3)
    result = _loop(tmp_path, world, steps=30).run()
    rows = result.rows
    assert result.ending is Ending.COMPLETED and len(rows) == 30
    stalled = [r["k"] for r in rows if r["mode"] == Mode.STALLED.value]
    assert stalled == [10, 11, 12]  # one row, and one stop, per period of the stall
    assert all(np.array_equal(u, [0.0, 0.0]) for u in world.during_stall)
    assert len(world.during_stall) == 3
    assert "frame_stall" in rows[10]["events"] and "safe_stop" in rows[10]["events"]
    # the stop went out one frame deadline (1 period) after the read began: within 2 periods
    # of the last frame
    assert 0.09 <= world.sent_at[0] - world.stall_began <= 2 * TE
    assert rows[13]["mode"] == Mode.TRACKING.value and rows[13]["found"] == 1
    m = loop_metrics(result)
    assert m["stalled_periods"] == 3 and m["safe_stops"] == 1
    assert any("camera stall" in d for d in m["degraded"])


def test_a_stall_longer_than_its_limit_is_a_fault_with_the_robot_stopped(tmp_path):
    world = StallingWorld(stall_at=5, release_after=None)
    try:
        result = _loop(tmp_path, world, steps=100, stall_limit_s=0.35).run()
    finally:
        world.released.set()
    assert result.ending is Ending.FAULT and result.exit_code == 1
    assert "no frame for" in result.error and result.stop_acknowledged
    assert result.read_outstanding  # the caller must not release the device under the read
    assert world.stops == 1 and np.array_equal(world.u, [0.0, 0.0])
    assert 3 <= len(world.during_stall) <= 5 and not np.any(world.during_stall)
    assert [r["mode"] for r in result.rows][5:] == [Mode.STALLED.value] * len(world.during_stall)


@pytest.mark.parametrize("size_px", [(640, 480), (320, 200), (240, 320)])
def test_a_frame_of_another_size_than_the_calibration_is_refused_before_any_command(tmp_path,
                                                                                     size_px):
    # before: 1280x960 frames against 640x480 intrinsics drove the robot on pixels at twice
    # the scale
    world = StallingWorld(stall_at=-1, release_after=None, size_px=size_px)
    result = _loop(tmp_path, world, steps=10).run()
    assert result.ending is Ending.FAULT and result.exit_code == 1
    assert f"{size_px[0]}x{size_px[1]} px" in result.error and "320x240" in result.error
    assert world.sent == [] and world.stops == 1


def test_ctrl_z_stops_the_robot_before_suspending_and_resumes_without_a_burst(tmp_path,
                                                                               monkeypatch):
    # before: SIGTSTP suspended the process with the robot on its last command, and after
    # fg the missed periods were sent back to back
    world = StallingWorld(stall_at=-1, release_after=None)
    clock = FakeClock()
    seen: list[np.ndarray] = []

    def suspended() -> None:  # the process is "suspended" for 3 s of the loop's clock
        seen.append(world.u.copy())
        clock.t += 3.0

    monkeypatch.setattr(loop_module, "suspend_now", suspended)
    monkeypatch.setattr(signals, "suspend_now", lambda: pytest.fail("suspended while driving"))
    controller = VisualPredictiveController(VPCConfig(model=FlatModel()), CAM, X0)
    ref = floor_circle(CAM, (0.0, 0.5), 0.3, 0.15, start_rad=0.0)
    guard = SignalGuard()

    def tick(k: int) -> None:
        world.tick(k)
        if k == 8:
            os.kill(os.getpid(), signal.SIGTSTP)

    loop = RealtimeLoop(controller, world, world, world, ref, LoopConfig(Te_s=TE, duration_s=2.0),
                        tmp_path / "log.csv", world_tick=tick, clock=clock, sleep=clock.sleep)
    with guard:
        result = loop.run(guard)
    rows = result.rows
    assert result.ending is Ending.COMPLETED and result.suspensions == 1
    assert len(seen) == 1 and np.array_equal(seen[0], [0.0, 0.0])  # stopped, then suspended
    assert world.stops == 2  # the suspension's stop and the final one
    assert "suspended" in rows[9]["events"]
    # a fresh clock: no period after the suspension starts late (no burst of the missed ones)
    assert max(abs(r["lateness_ms"]) for r in rows[9:]) < 1.0
    assert any("Ctrl-Z" in d for d in loop_metrics(result)["degraded"])


class _Slow:
    def __init__(self, delay_s: float) -> None:
        self.delay_s, self.reads = delay_s, 0

    def grab(self) -> int:
        time.sleep(self.delay_s)
        self.reads += 1
        return self.reads


@settings(max_examples=10, deadline=None)
@given(st.floats(0.0, 0.03), st.integers(1, 4))
def test_the_grabber_never_has_two_reads_outstanding(delay_s, waits):
    """However the deadlines fall, each frame is returned once, in order, and a read is
    never started while another is under way."""
    source = _Slow(delay_s)
    grabber = FrameGrabber(source)
    got = []
    for _ in range(waits):
        frame = grabber.grab(0.001)
        if frame is not STALLED:
            got.append(frame)
    while grabber.outstanding:
        frame = grabber.grab(1.0)
        if frame is not STALLED:
            got.append(frame)
    grabber.close()
    assert got == list(range(1, len(got) + 1)) and source.reads == len(got)


class _BrokenDetector(World):
    def __init__(self, uv) -> None:
        super().__init__()
        self.uv = uv

    def detect(self, image: np.ndarray) -> FakeDetection:
        return FakeDetection(self.uv, True)


@pytest.mark.parametrize("uv", [None, [1.0, 2.0, 3.0], [np.nan, 2.0], "ab", [[1.0, 2.0]]])
def test_a_broken_detector_is_named_and_the_robot_stopped(tmp_path, uv):
    # issue 23 case 25, before: a bad detection was reported as the controller's
    # "y_measured_px must be 2 numbers", which the caller never passed
    world = _BrokenDetector(uv)
    result = _loop(tmp_path, world, steps=5, size_px=None).run()
    assert result.ending is Ending.FAULT and "_BrokenDetector.detect(...).uv_px" in result.error
    assert "y_measured_px" not in result.error
    assert world.sent == [] and world.stops == 1


class _EndingWorld(World):
    """A camera whose reads return nothing from period ``end_at`` on (a stream that ended,
    a device unplugged): ``grab`` gives None at once."""

    def __init__(self, end_at: int) -> None:
        super().__init__()
        self.end_at = end_at

    def grab(self):
        return None if self.k >= self.end_at else super().grab()


def test_a_camera_that_ends_stops_the_robot_at_once_and_is_a_fault(tmp_path):
    # the audit, before: the loop took the missing frames for a lost marker and drove on
    # its model, blind, for 5 periods, then sat stopped and ended "completed", exit 0
    world = _EndingWorld(end_at=10)
    clock_loop = _loop(tmp_path, world, steps=200, size_px=None, stall_limit_s=0.3)
    clock_loop.sleep = time.sleep  # real periods: the stall limit is wall time
    clock_loop.clock = time.monotonic
    result = clock_loop.run()
    assert result.ending is Ending.FAULT and result.exit_code == 1
    assert "stream ended or the device is gone" in result.error
    sent = dict(world.sent)
    assert all(not np.any(sent[k]) for k in sent if k >= 10)  # a stop from the first one
    assert 10 in sent and result.stop_acknowledged
    rows = result.rows
    assert rows[10]["mode"] == Mode.STALLED.value and "frame_stall" in rows[10]["events"]
