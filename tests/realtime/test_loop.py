"""The fixed-rate loop with fakes: a fake clock, a frame source, a detector and a driver."""

from __future__ import annotations

import csv
from dataclasses import dataclass

import numpy as np
import pytest

from flatvpc.control import FlatModel, VisualPredictiveController, VPCConfig
from flatvpc.models import unicycle
from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.realtime.loop import LOG_COLUMNS, Ending, LoopConfig, Mode, RealtimeLoop, loop_metrics
from flatvpc.sim.references import floor_circle

CAM = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 0.5])
X0 = np.array([0.3, 0.5, np.pi / 2])


class FakeClock:
    """Time advances only when the loop sleeps or when work is 'done' (cost per call)."""

    def __init__(self, work_s: float = 0.0) -> None:
        self.t, self.work_s = 0.0, work_s

    def __call__(self) -> float:
        self.t += self.work_s
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


@dataclass
class FakeFrame:
    image: np.ndarray
    t_s: float


@dataclass
class FakeDetection:
    uv_px: np.ndarray | None
    found: bool


class World:
    """A robot integrated exactly; the 'image' is its true posture; faults by period."""

    def __init__(self, hide: range = range(0), drop: range = range(0), crash_at: int | None = None):
        self.x = X0.copy()
        self.u = np.zeros(2)
        self.k = 0
        self.hide, self.drop, self.crash_at = hide, drop, crash_at
        self.sent: list[tuple[int, np.ndarray]] = []
        self.stops = 0

    def tick(self, k: int) -> None:
        if k > 0:
            self.x = unicycle.step_exact(self.x, self.u, 0.1)
        self.k = k
        if self.crash_at is not None and k == self.crash_at:
            raise RuntimeError("camera unplugged")

    def grab(self) -> FakeFrame:
        return FakeFrame(self.x.copy(), 0.0)

    def detect(self, image: np.ndarray) -> FakeDetection:
        if self.k in self.hide:
            return FakeDetection(None, False)
        return FakeDetection(CAM.project(image[:2]), True)

    def send(self, v: float, w: float) -> np.ndarray:
        if self.k in self.drop:
            raise RuntimeError("no reply from the Khepera")  # the driver's DriverError
        self.u = np.array([v, w])
        self.sent.append((self.k, self.u.copy()))
        return self.u.copy()

    def stop(self) -> None:
        self.stops += 1
        self.u = np.zeros(2)


def run(tmp_path, world: World, steps: int = 100, work_s: float = 0.0, **cfg):
    clock = FakeClock(work_s)
    controller = VisualPredictiveController(VPCConfig(model=FlatModel()), CAM, X0)
    ref = floor_circle(CAM, (0.0, 0.5), 0.3, 0.15, start_rad=0.0)
    loop = RealtimeLoop(controller, world, world, world, ref,
                        LoopConfig(Te_s=0.1, duration_s=steps * 0.1, **cfg), tmp_path / "log.csv",
                        world_tick=world.tick, truth=lambda: (CAM.project(world.x[:2]), world.x.copy()),
                        clock=clock, sleep=clock.sleep)
    return loop.run(), clock


def test_absolute_deadlines_no_drift_and_one_row_per_period(tmp_path):
    world = World()
    result, _ = run(tmp_path, world, steps=50, work_s=0.001)
    assert result.ending is Ending.COMPLETED and result.exit_code == 0
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert len(rows) == 50 and [int(r["k"]) for r in rows] == list(range(50))
    assert tuple(rows[0]) == LOG_COLUMNS
    late = np.array([float(r["lateness_ms"]) for r in rows])
    # every period starts on its absolute deadline, up to the cost of the clock reads (1 ms
    # each here), and the error does not accumulate (no drift)
    assert np.all(late <= 2.0 + 1e-9) and abs(late[-1] - late[1]) < 1e-9
    assert result.overruns == 0
    m = loop_metrics(result)
    assert m["overruns"] == 0 and m["latency_ms"]["median"] > 0
    assert m["max_px_after_transient"] < 1.0  # the fake camera is exact


def test_overrun_is_counted_the_command_still_sent_and_the_schedule_kept(tmp_path):
    world = World()
    # each clock read costs 30 ms: a period's work (~8 reads) overruns the 100 ms period
    result, _ = run(tmp_path, world, steps=20, work_s=0.03)
    assert result.overruns > 0
    assert len(world.sent) == 20  # every late command was sent
    assert len(result.rows) == 20  # no period skipped
    starts = [r["lateness_ms"] for r in result.rows]
    assert starts[-1] > starts[0]  # the late loop runs behind its deadlines, never reschedules


def test_marker_lost_coasts_then_stops_then_resumes(tmp_path):
    world = World(hide=range(30, 50))  # 2 s without the marker
    result, _ = run(tmp_path, world, steps=100, max_lost_steps=5)
    modes = [r["mode"] for r in result.rows]
    assert modes[30:35] == [Mode.COASTING.value] * 5
    assert set(modes[35:50]) == {Mode.STOPPED.value}
    assert modes[55] == Mode.TRACKING.value
    sent = dict(world.sent)
    assert all(np.array_equal(sent[k], [0.0, 0.0]) for k in range(35, 50))  # stopped within 5
    assert result.safe_stops == 1 and result.lost_frames == 20
    events = [r["events"] for r in result.rows]
    assert "marker_lost" in events[30] and "safe_stop" in events[35] and "resumed" in events[50]
    # after the stop the reference has moved on: the robot catches up and tracks again
    err = [np.hypot(r["ref_u_px"] - r["true_u_px"], r["ref_v_px"] - r["true_v_px"]) for r in result.rows]
    assert max(err[-20:]) < 5.0


def test_dropped_link_stops_and_recovers_with_a_complete_log(tmp_path):
    world = World(drop=range(40, 50))  # 1 s without the serial link
    result, _ = run(tmp_path, world, steps=100)
    modes = [r["mode"] for r in result.rows]
    assert set(modes[40:50]) == {Mode.LINK_DOWN.value}
    sent = dict(world.sent)
    assert np.array_equal(sent[50], [0.0, 0.0])  # the first command through is a stop
    assert modes[51] == Mode.TRACKING.value
    assert len(result.rows) == 100 and result.safe_stops == 1
    assert "link_lost" in result.rows[40]["events"] and "link_restored" in result.rows[50]["events"]


def test_an_exception_stops_the_robot_and_keeps_the_log(tmp_path):
    world = World(crash_at=25)
    result, _ = run(tmp_path, world, steps=100)
    assert result.ending is Ending.FAULT and result.exit_code == 1
    assert "camera unplugged" in result.error
    assert world.stops == 1 and np.array_equal(world.u, [0.0, 0.0])
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert len(rows) == 25  # every finished period is on disk


def test_ctrl_c_is_an_interruption_not_a_fault(tmp_path):
    world = World()

    def tick(k):
        if k == 10:
            raise KeyboardInterrupt
        World.tick(world, k)

    world.tick = tick  # type: ignore[method-assign]
    result, _ = run(tmp_path, world, steps=50)
    assert result.ending is Ending.INTERRUPTED and result.exit_code == 130
    assert world.stops == 1 and len(result.rows) == 10


def test_bad_loop_settings_rejected():
    with pytest.raises(ValueError, match="Te_s"):
        LoopConfig(Te_s=0.0)
    with pytest.raises(ValueError, match="speedup"):
        LoopConfig(speedup=0.0)


def test_delay_compensation_runs_with_the_measured_latency(tmp_path):
    world = World()
    result, _ = run(tmp_path, world, steps=60, work_s=0.002, compensate_delay=True)
    assert result.ending is Ending.COMPLETED and len(result.rows) == 60
    lat = np.median([r["latency_ms"] for r in result.rows])
    assert lat > 5.0  # the fake work gives a latency that the loop feeds forward
    assert loop_metrics(result)["max_px_after_transient"] < 5.0


def test_sigterm_handler_is_restored_when_the_log_cannot_be_opened(tmp_path):
    import signal

    before = signal.getsignal(signal.SIGTERM)
    world = World()
    controller = VisualPredictiveController(VPCConfig(model=FlatModel()), CAM, X0)
    (tmp_path / "log.csv").mkdir()  # a folder where the log should go
    loop = RealtimeLoop(controller, world, world, world, floor_circle(CAM, (0.0, 0.5), 0.3, 0.15),
                        LoopConfig(duration_s=1.0), tmp_path / "log.csv")
    result = loop.run()
    assert result.ending is Ending.FAULT and "IsADirectoryError" in result.error
    assert result.stop_acknowledged and world.stops == 1  # the robot is stopped all the same
    assert signal.getsignal(signal.SIGTERM) == before


def test_an_error_caused_by_a_signal_counts_as_the_interruption():
    """A signal that lands while a C extension initialises comes back as an ImportError
    ("initialization failed") caused by the Interrupted: the CLI must end with 128+n and
    its one line, not an internal error (seen once under load, SIGINT 0.5 s after start)."""
    import signal as _signal

    from flatvpc.realtime.signals import Interrupted, interruption

    sig = Interrupted(_signal.SIGTERM)
    try:
        try:
            raise sig
        except Interrupted as inner:
            raise ImportError("initialization failed") from inner
    except ImportError as exc:
        caught = exc
    it = interruption(caught)
    assert it is sig and it.exit_code == 128 + _signal.SIGTERM
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError("during the clean-up") from None
    except RuntimeError as exc:
        assert interruption(exc) is None  # "from None": not caused by it
    assert interruption(ValueError("x")) is None



# ----------------------------------------------------------------------------- heading
@dataclass
class HeadingDetection:
    uv_px: np.ndarray | None
    found: bool
    heading_rad: float | None


class HeadingWorld(World):
    """A detector that also measures the heading (``vision.Detection.heading_rad``)."""

    def detect(self, image: np.ndarray) -> HeadingDetection:
        if self.k in self.hide:
            return HeadingDetection(None, False, 1.0)  # a heading with no detection: unused
        return HeadingDetection(CAM.project(image[:2]), True, float(image[2]))


class Wrapped:
    """A controller around the VPC that records what ``step`` is given; with ``estimator``
    set it is an estimating one and accepts ``heading_rad``."""

    def __init__(self, estimator: object | None = None) -> None:
        self.inner = VisualPredictiveController(VPCConfig(model=FlatModel()), CAM, X0)
        self.config, self.camera = self.inner.config, self.inner.camera
        if estimator is not None:
            self.estimator = estimator
        self.headings: list[float | None] = []

    @property
    def model_state(self) -> np.ndarray:
        return self.inner.model_state

    @property
    def last_command(self) -> np.ndarray:
        return self.inner.last_command

    def reset(self, x0_m_rad, u_prev=(0.0, 0.0)) -> None:
        self.inner.reset(x0_m_rad, u_prev)

    def step(self, y, ref, u_applied_prev=None, lead_s=0.0, **kw):
        if not hasattr(self, "estimator"):
            assert not kw, f"a controller without an estimator was given {kw}"
        self.headings.append(kw.get("heading_rad"))
        return self.inner.step(y, ref, u_applied_prev, lead_s)


def run_with(tmp_path, world: World, controller, steps: int = 30):
    clock = FakeClock()
    ref = floor_circle(CAM, (0.0, 0.5), 0.3, 0.15, start_rad=0.0)
    loop = RealtimeLoop(controller, world, world, world, ref,
                        LoopConfig(Te_s=0.1, duration_s=steps * 0.1), tmp_path / "log.csv",
                        world_tick=world.tick, clock=clock, sleep=clock.sleep)
    return loop.run()


def test_the_measured_heading_goes_to_an_estimating_controller_only(tmp_path):
    world = HeadingWorld(hide=range(10, 13))
    estimating = Wrapped(estimator=object())
    assert run_with(tmp_path, world, estimating).ending is Ending.COMPLETED
    assert len(estimating.headings) == 30
    assert estimating.headings[10:13] == [None] * 3  # not found: no heading
    seen = [h for k, h in enumerate(estimating.headings) if k not in range(10, 13)]
    assert all(isinstance(h, float) for h in seen)
    plain = Wrapped()  # raises if given any keyword beyond lead_s
    assert run_with(tmp_path, HeadingWorld(), plain).ending is Ending.COMPLETED
    assert plain.headings == [None] * 30
    # a detector without heading_rad (the fakes above): an estimating controller gets none
    other = Wrapped(estimator=object())
    assert run_with(tmp_path, World(), other).ending is Ending.COMPLETED
    assert other.headings == [None] * 30


def test_detected_heading_is_a_finite_float_or_none():
    from flatvpc.realtime.loop import detected_heading, takes_heading

    assert detected_heading(np.float64(0.5)) == 0.5 and detected_heading(1) == 1.0
    for bad in (None, float("nan"), float("inf"), True, "0.5", np.array([0.1, 0.2]), 1j):
        assert detected_heading(bad) is None
    assert takes_heading(Wrapped(estimator=object())) and not takes_heading(Wrapped())


def test_an_estimating_controller_takes_the_heading_keyword(tmp_path):
    """The real ``EstimatingController``: the measured headings reach its filter, which
    corrects a 20 deg heading error with them (the first period already: the robot starts
    at rest, where the image point alone says nothing of the heading)."""
    from flatvpc.control.estimators import EstimatingController
    from flatvpc.control.estimators.ekf import EKF

    wrong = X0 + np.array([0.0, 0.0, np.radians(20.0)])
    inner = VisualPredictiveController(VPCConfig(model=FlatModel()), CAM, wrong)
    controller = EstimatingController(inner, EKF(CAM, wrong))
    errors_deg: list[float] = []
    world = HeadingWorld()
    period = controller.estimator.period

    def spy(u, dt_s, y, heading_rad, compiled=False):
        out = period(u, dt_s, y, heading_rad, compiled)
        assert heading_rad is not None  # every detection here measures one
        errors_deg.append(abs(np.degrees(controller.estimator.z[2] - world.x[2])))
        return out

    controller.estimator.period = spy  # type: ignore[method-assign]
    result = run_with(tmp_path, world, controller)
    assert result.ending is Ending.COMPLETED and result.error is None
    assert len(errors_deg) == 30 and errors_deg[0] < 2.0 and max(errors_deg) < 2.0
