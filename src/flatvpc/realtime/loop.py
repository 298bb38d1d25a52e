"""The fixed-rate control loop: grab frame -> detect -> controller step -> send command -> log.

Timing: one step per period ``Te / speedup`` of wall-clock time on a monotonic clock, with
absolute deadlines ``t0 + k * period`` (no drift). Overrun policy: a command computed late
is still sent; the next deadline is kept, so a late step is followed at once by the next
one and the loop catches up; no period is ever skipped, so the log has exactly one row per
period.

Safety:

* marker lost (no detection): the controller goes on with its internal model (the
  measurement is NaN, the last disturbance estimate is kept) for ``max_lost_steps``
  periods, then the robot is commanded to stop; tracking resumes when the marker is seen
  again;
* serial link lost (the driver raises ``DriverError``): the loop keeps commanding a stop
  every period until the robot answers again, and resumes tracking only after
  ``resume_after_steps`` good periods; the internal model is told what the robot really
  executes (the last command it acknowledged);
* SIGINT (Ctrl-C), SIGTERM, SIGHUP, SIGQUIT or any exception: the robot is sent a stop,
  retried until it is acknowledged or ``stop_deadline_s`` passes; a second signal cannot
  break that stop (``realtime/signals.py``); the log is flushed (each row is flushed as it
  is written) and ``LoopResult.exit_code`` says how the loop ended (128 + signal);
* a run in which the robot never acknowledged a command, whose final stop was not
  acknowledged, or whose marker was never seen ends as a fault, never "completed";
* an internal model that went behind the camera is re-seeded where the marker is seen;
* a camera that stops sending (the frame watchdog): frames are read in a worker thread
  (``realtime/grabber.py``) and waited for at most ``frame_deadline_periods`` periods, so a
  read that blocks never holds up the loop or a signal. A period whose frame did not come
  commands a stop at once (event ``frame_stall``, mode ``stalled``): the robot's last command
  is a stop within two periods of the last frame, and every period of the stall sends one;
  a stall longer than ``stall_limit_s`` is a fault (exit 1); frames coming back resume the
  tracking like a marker found again;
* a frame whose size is not the calibration's (``frame_size_px``) is refused: the run ends as
  a fault before the command of that period (on the first frame: before any command);
* Ctrl-Z (SIGTSTP): between two periods the robot is stopped, the stop acknowledged, and
  only then the process suspends; after SIGCONT the loop starts again on a fresh clock (no
  burst of the missed periods), event ``suspended`` on the first period after it.

The loop keeps no per-period rows in memory: ``log.csv`` is the record, and the metrics
are computed from it.
"""

from __future__ import annotations

import contextlib
import csv
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum, StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, NotRequired, Protocol, TextIO, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.control.controllers import Controller, step_kind
from flatvpc.control.vpc import ModelLeftImageError, StepResult
from flatvpc.models.checks import check_int, check_real
from flatvpc.realtime.grabber import FrameGrabber, Stalled
from flatvpc.realtime.signals import SignalGuard, interruption, suspend_now
from flatvpc.types import Command, FloatArray, Posture, Px2, PxN2

if TYPE_CHECKING:  # the loop itself never touches OpenCV: the source and detector do
    from flatvpc.realtime.vision import Image


class Mode(Enum):
    TRACKING = "tracking"
    COASTING = "coasting"  # marker lost: the internal model carries on
    STOPPED = "stopped"  # marker lost for too long: robot commanded to stop
    LINK_DOWN = "link_down"  # the driver cannot reach the robot
    STALLED = "stalled"  # no frame came within its deadline: robot commanded to stop


class Ending(Enum):
    COMPLETED = "completed"
    INTERRUPTED = "interrupted"  # Ctrl-C or SIGTERM
    FAULT = "fault"  # an exception


EXIT_CODES = {Ending.COMPLETED: 0, Ending.INTERRUPTED: 130, Ending.FAULT: 1}


class Event(StrEnum):
    """What happened in a period, in the log's ``events`` column (``;``-separated)."""

    MARKER_LOST = "marker_lost"
    MARKER_FOUND = "marker_found"
    RESUMED = "resumed"  # tracking again after a safe stop for the marker
    SAFE_STOP = "safe_stop"  # the robot commanded to stop (marker lost too long, link lost)
    LINK_LOST = "link_lost"
    LINK_RESTORED = "link_restored"
    MODEL_RESET = "model_reset"  # the internal model re-seeded where the marker is seen
    OVERRUN = "overrun"
    FRAME_STALL = "frame_stall"  # the period's frame did not come within its deadline
    CONTINUED = "continued"  # a SIGCONT after a stop no handler saw (SIGSTOP): a fresh clock
    SUSPENDED = "suspended"  # Ctrl-Z: the robot was stopped and the process suspended before


class FrameLike(Protocol):
    """A camera frame: the image and its capture time (``vision.Frame``)."""

    @property
    def image(self) -> Image: ...

    @property
    def t_s(self) -> float: ...


class DetectionLike(Protocol):
    """What a detector found in a frame (``vision.Detection``): ``uv_px`` is given when
    ``found``. A detection may also carry ``heading_rad`` (the robot's heading on the floor,
    the posture's theta; None: not measured), read with ``getattr``: detectors without it
    still fit."""

    @property
    def found(self) -> bool: ...

    @property
    def uv_px(self) -> Px2 | None: ...


def detected_heading(heading_rad: object) -> float | None:
    """A detection's heading as a finite float (rad), or None (not measured, not a finite
    number: a detector's heading is optional information, never a fault)."""
    number = int | float | np.floating | np.integer
    if isinstance(heading_rad, bool) or not isinstance(heading_rad, number):
        return None
    h = float(heading_rad)
    return h if np.isfinite(h) else None


def takes_heading(controller: object) -> bool:
    """Whether the loop gives ``controller.step`` the measured heading (``heading_rad=``):
    an estimating controller, one with an ``estimator`` (``EstimatingController``)."""
    return getattr(controller, "estimator", None) is not None


class Source(Protocol):
    def grab(self) -> FrameLike | None: ...


class FrameStalledError(RuntimeError):
    """The camera sent no frame for longer than the loop's ``stall_limit_s``: a fault."""


class FrameSizeError(ValueError):
    """A frame's size is not the calibration's: its pixels would be misread."""


def check_frame_size(image: Image, size_px: tuple[int, int] | None) -> None:
    """Refuse an image whose (width, height) is not ``size_px`` (None: not checked)."""
    if size_px is None:
        return
    h, w = image.shape[:2]
    if (w, h) != tuple(size_px):
        raise FrameSizeError(f"the camera's frames are {w}x{h} px but the intrinsics are for "
                             f"{size_px[0]}x{size_px[1]} px")


class Detector(Protocol):
    def detect(self, image: Image) -> DetectionLike | None: ...


class Driver(Protocol):
    def send(self, v_mps: float, w_radps: float) -> Command: ...
    def stop(self) -> None: ...


@dataclass(frozen=True)
class LoopConfig:
    """Timing and safety settings of the loop."""

    Te_s: float = 0.1
    duration_s: float = 60.0
    speedup: float = 1.0  # wall period = Te / speedup (software-in-the-loop tests)
    max_lost_steps: int = 5  # periods on the internal model before a stop
    resume_after_steps: int = 1  # good periods on the link before tracking resumes
    compensate_delay: bool = False  # plan from the instant the command takes effect
    stop_deadline_s: float = 2.0  # the final stop is retried this long for its acknowledgement
    # a frame is waited for this many periods (Te_s, not scaled by speedup: a sped-up
    # software-in-the-loop run on a loaded machine is not a stall), then the robot stopped
    frame_deadline_periods: float = 1.0
    stall_limit_s: float = 1.0  # wall time without a frame after which the run is a fault

    def __post_init__(self) -> None:
        # every field checked by type and range here, so that a bad value fails at once,
        # naming itself, and never halfway through a run
        for name, low, strict in (("Te_s", 1e-3, False), ("duration_s", 0.0, True),
                                  ("speedup", 0.0, True), ("stop_deadline_s", 0.0, True),
                                  ("frame_deadline_periods", 0.0, True),
                                  ("stall_limit_s", 0.0, True)):
            object.__setattr__(self, name, check_real(name, getattr(self, name), low,
                                                      strict_min=strict))
        object.__setattr__(self, "max_lost_steps", check_int("max_lost_steps", self.max_lost_steps, 0))
        object.__setattr__(self, "resume_after_steps",
                           check_int("resume_after_steps", self.resume_after_steps, 1))
        if not isinstance(self.compensate_delay, bool):
            raise TypeError(f"compensate_delay must be a bool, got {self.compensate_delay!r}")

    @property
    def period_s(self) -> float:
        return self.Te_s / self.speedup

    @property
    def steps(self) -> int:
        return max(1, round(self.duration_s / self.Te_s))

    @property
    def frame_timeout_s(self) -> float:
        return self.frame_deadline_periods * self.Te_s


class LogRow(TypedDict):
    """One period of ``log.csv`` (``LOG_COLUMNS``, in that order); the true image point and
    posture only when the loop is given ``truth`` (software in the loop)."""

    k: int
    t_s: float
    lateness_ms: float  # how late the period started after its deadline
    grab_ms: float
    detect_ms: float
    control_ms: float
    send_ms: float
    latency_ms: float  # from the grab to the command acknowledged
    overrun: int  # 1 when the command went out after the next deadline
    found: int  # 1 when the marker was detected
    meas_u_px: float  # NaN when not found
    meas_v_px: float
    ref_u_px: float
    ref_v_px: float
    model_u_px: float
    model_v_px: float
    v_cmd_mps: float
    w_cmd_radps: float
    v_exec_mps: float  # what the robot acknowledged it executes; NaN when the link failed
    w_exec_radps: float
    mode: str  # a Mode's value
    status: str  # the controller step's StepStatus value
    events: str  # ";"-separated
    predicted_px: str  # the predicted horizon, "u v" pairs (px) ";"-separated, k+1..k+Np
    true_u_px: NotRequired[float]
    true_v_px: NotRequired[float]
    x_m: NotRequired[float]
    y_m: NotRequired[float]
    theta_rad: NotRequired[float]


LOG_COLUMNS = ("k", "t_s", "lateness_ms", "grab_ms", "detect_ms", "control_ms", "send_ms",
               "latency_ms", "overrun", "found", "meas_u_px", "meas_v_px", "ref_u_px", "ref_v_px",
               "model_u_px", "model_v_px", "v_cmd_mps", "w_cmd_radps", "v_exec_mps", "w_exec_radps",
               "mode", "status", "events", "predicted_px", "true_u_px", "true_v_px", "x_m",
               "y_m", "theta_rad")


@dataclass
class LoopResult:
    """How the loop ended and its counters; the periods themselves are in ``log_path``
    (streamed as they happen, never held in memory: a 30-minute run stays small)."""

    ending: Ending
    error: str | None
    log_path: Path
    steps: int = 0
    safe_stops: int = 0
    lost_frames: int = 0
    overruns: int = 0
    acknowledged: int = 0  # commands the robot acknowledged
    marker_seen: int = 0  # periods with a detection
    stop_acknowledged: bool = False  # the final stop reached the robot
    signal_name: str | None = None  # the terminating signal, when interrupted
    signal_code: int = 130
    stalled_periods: int = 0  # periods whose frame did not come in time (a stop sent)
    suspensions: int = 0  # Ctrl-Z: times the robot was stopped and the process suspended
    read_outstanding: bool = False  # a frame read never returned (the source must not be closed)
    log_error: OSError | None = None  # the log could not be written whole (a full disk)
    step: str | None = None  # the controller's step, "compiled" or "pure Python" (None: none ran)

    @property
    def exit_code(self) -> int:
        if self.ending is Ending.INTERRUPTED:
            return self.signal_code
        return EXIT_CODES[self.ending]

    @property
    def rows(self) -> list[dict[str, Any]]:
        """The log read back, numbers parsed (for tests and analysis)."""
        return read_log(self.log_path)


_TEXT_COLUMNS = frozenset({"mode", "status", "events", "predicted_px"})
_INT_COLUMNS = frozenset({"k", "overrun", "found"})


def read_log(path: Path) -> list[dict[str, Any]]:
    """``log.csv`` as dicts: ints, floats and text as the loop wrote them. A last row cut
    short (a full disk while it was written) is left out: its numbers are not whole."""
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        rows = [row for row in reader if None not in row.values()]
        return [{key: (v if key in _TEXT_COLUMNS else int(v) if key in _INT_COLUMNS
                       else float(v) if v != "" else float("nan"))
                 for key, v in row.items()}
                for row in rows if _whole(row)]


def _whole(row: dict[str, str]) -> bool:
    """A row whose integer columns parse (a row cut inside a number has fewer fields)."""
    try:
        return all(int(row[key]) is not None for key in _INT_COLUMNS if key in row)
    except (KeyError, ValueError):
        return False


def stop_acknowledged(driver: Driver, deadline_s: float, clock: Callable[[], float] = time.monotonic,
                      sleep: Callable[[float], None] = time.sleep) -> tuple[bool, str | None]:
    """Send a stop until the robot acknowledges it or ``deadline_s`` passes (the driver's own
    timeout bounds each try); returns (acknowledged, last error)."""
    end = clock() + deadline_s
    error: str | None = None
    while True:
        try:
            driver.stop()
            return True, None
        except Exception as exc:  # the link may be down: retry until the deadline
            error = f"{type(exc).__name__}: {exc}"
        if clock() >= end:
            return False, error
        sleep(0.02)


def stopped_before_start(driver: Driver, log_path: Path, guard: SignalGuard,
                         deadline_s: float = 2.0, fault: str | None = None) -> LoopResult:
    """The result of a run interrupted during its start-up, before the loop could be built
    (or, with ``fault``, one that could not start: a fault, exit 1): an empty log, the stop
    sent until acknowledged."""
    with log_path.open("w", newline="") as fh:
        csv.DictWriter(fh, fieldnames=LOG_COLUMNS).writeheader()
    result = LoopResult(Ending.INTERRUPTED, None, log_path)
    first = guard.first
    if fault is not None and first is None:
        result.ending, result.error = Ending.FAULT, fault
    elif first is not None:
        result.error = f"interrupted by {first.name} during the start-up"
        result.signal_name, result.signal_code = first.name, first.exit_code
    ok, error = stop_acknowledged(driver, deadline_s)
    result.stop_acknowledged = ok
    if not ok:
        result.ending = Ending.FAULT
        result.error = f"the final stop was not acknowledged ({error}); {result.error}"
    return result


def _fmt(x: object) -> object:
    if isinstance(x, float | np.floating):
        return repr(float(x))
    return x


@dataclass
class _LoopState:
    """What one period hands on to the next."""

    link_good: int  # periods in a row the robot answered (it starts trusted)
    lost: int = 0  # periods in a row without a detection
    u_robot: Command = field(default_factory=lambda: np.zeros(2))  # last acknowledged command
    lead_s: float = 0.0  # smoothed latency in robot time: the delay compensation's lead
    acked: int = 0  # commands the robot acknowledged
    safe_stops: int = 0
    link_error: str | None = None  # the last link error
    stalled_since_s: float | None = None  # wall clock when the current frame stall began
    stalled_for_s: float = 0.0  # how long the current stall has lasted (wall time)
    stalled_periods: int = 0
    stall_ended: bool = False  # the last stalled read returned none (rather than blocking)
    resumed_from_suspend: bool = False  # the next row says so
    continued: bool = False  # a SIGCONT came (a SIGSTOP): the next row says so

    def note_stall(self, sensed: _Sensed, events: list[Event]) -> None:
        """A period without its frame: an event, a safe stop when the stall begins, and its
        length in wall time (the frame deadline is wall time too)."""
        if not sensed.stalled:
            self.stalled_since_s, self.stalled_for_s = None, 0.0
            return
        now = time.monotonic()
        events.append(Event.FRAME_STALL)
        self.stalled_periods += 1
        self.stall_ended = sensed.ended
        if self.stalled_since_s is None:
            self.stalled_since_s = now - sensed.waited_s
            events.append(Event.SAFE_STOP)
            self.safe_stops += 1
        self.stalled_for_s = now - self.stalled_since_s

    def note_marker(self, found: bool, max_lost_steps: int, events: list[Event]) -> None:
        """Count the periods without the marker; its loss, its return and the tracking
        resumed after a safe stop are events."""
        if found:
            if self.lost > max_lost_steps:
                events.append(Event.RESUMED)
            if self.lost > 0:
                events.append(Event.MARKER_FOUND)
            self.lost = 0
        else:
            if self.lost == 0:
                events.append(Event.MARKER_LOST)
            self.lost += 1


@dataclass(frozen=True)
class _Sensed:
    """The frame's detection, and the clock before the grab, after it and after detecting."""

    found: bool
    uv_px: Px2  # NaN when not found
    t_begin: float
    t_grab: float
    t_detect: float
    image: NDArray[np.uint8] | None = None  # the frame grabbed (None: none came)
    stalled: bool = False  # no frame: none within the deadline, or the read gave none
    waited_s: float = 0.0  # wall time the read was waited for
    ended: bool = False  # the read returned no frame (rather than blocking)
    heading_rad: float | None = None  # the detection's heading (None: none measured)


@dataclass(frozen=True)
class _Acted:
    """The command sent, what the robot executes, the mode the loop is in, the clock after."""

    u_cmd: Command
    executed: Command  # NaN when the link failed: the robot keeps its last command
    mode: Mode
    t_sent: float


@dataclass(frozen=True)
class _Period:
    """Everything one period did, for its log row."""

    k: int
    t_s: float
    deadline: float
    t_start: float
    sensed: _Sensed
    result: StepResult
    t_control: float
    acted: _Acted
    events: list[Event]

    @property
    def latency_s(self) -> float:
        """From the grab to the command acknowledged (or refused)."""
        return self.acted.t_sent - self.sensed.t_begin


def _mode(link_good: int, link_trusted: bool, stop_for_marker: bool, found: bool,
          stalled: bool = False) -> Mode:
    """The loop's mode after the command went out."""
    if link_good == 0 or not link_trusted:  # down, or not trusted yet
        return Mode.LINK_DOWN
    if stalled:
        return Mode.STALLED
    if stop_for_marker:
        return Mode.STOPPED
    if not found:
        return Mode.COASTING
    return Mode.TRACKING


class PeriodRecord(NamedTuple):
    """What ``RealtimeLoop``'s ``on_period`` sees of a period: its log row, the frame it
    grabbed (None when none came) and the process points its step predicted (Np, 2)."""

    row: LogRow
    image: NDArray[np.uint8] | None
    predicted_uv_px: PxN2


class RealtimeLoop:
    """Runs one controller against a frame source, a detector and a robot driver.

    ``world_tick(k)`` (software-in-the-loop only) is called at the start of each period,
    before the frame is grabbed: there the simulated robot moves by one period.
    ``truth()`` (optional) returns the true image point and posture for the log.
    ``on_period(record)`` (optional) sees each period's ``PeriodRecord`` once its row is
    written (a live status, a recording); whatever it raises ends the run like any fault,
    with the robot stopped. ``source`` may be a ``FrameGrabber`` already reading it (the
    caller waited for a first frame through it); else the loop makes one.
    ``frame_size_px`` (width, height): the calibration's image size, every frame checked.
    """

    def __init__(self, controller: Controller, source: Source | FrameGrabber[Any],
                 detector: Detector,
                 driver: Driver, reference: Callable[[ArrayLike], PxN2], config: LoopConfig,
                 log_path: Path, world_tick: Callable[[int], None] | None = None,
                 truth: Callable[[], tuple[Px2, Posture]] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 on_period: Callable[[PeriodRecord], None] | None = None,
                 frame_size_px: tuple[int, int] | None = None) -> None:
        if abs(controller.config.Te_s - config.Te_s) > 1e-12:
            raise ValueError(f"controller Te_s {controller.config.Te_s} != loop Te_s {config.Te_s}")
        self.controller = controller
        self.source = source
        self.grabber: FrameGrabber[Any] = (
            source if isinstance(source, FrameGrabber) else FrameGrabber(source))
        self.frame_size_px = frame_size_px
        self.detector = detector
        self.driver = driver
        self.reference = reference
        self.config = config
        self.log_path = log_path
        self.world_tick = world_tick
        self.truth = truth
        self.clock = clock
        self.sleep = sleep
        self.on_period = on_period  # e.g. a live status line; after each period is logged
        self._last: tuple[NDArray[np.uint8] | None, PxN2] = (None, np.zeros((0, 2)))

    # ------------------------------------------------------------------ one period
    def _control(self, uv: Px2 | None, ref_h: PxN2, u_robot: Command, lead: float,
                 events: list[Event], heading_rad: float | None = None) -> StepResult:
        """The controller step; a measured heading goes to an estimating controller (one
        with an ``estimator``) as ``heading_rad``, other controllers are called without it.
        An internal model that left the image (behind the camera) is re-seeded where the
        marker is seen, with the measured heading, else its last one. Without a detection
        there is nothing to re-seed from: the error ends the run (and the robot is stopped)."""
        try:
            return self._step(uv, ref_h, u_robot, lead, heading_rad)
        except ModelLeftImageError:
            if uv is None:
                raise
        xy = self.controller.camera.back_project(uv)
        theta = self.controller.model_state[2] if heading_rad is None else heading_rad
        self.controller.reset([xy[0], xy[1], theta], u_robot)
        events.append(Event.MODEL_RESET)
        return self._step(uv, ref_h, None, lead, heading_rad)

    def _step(self, uv: Px2 | None, ref_h: PxN2, u_robot: Command | None, lead: float,
              heading_rad: float | None) -> StepResult:
        """``controller.step``, with ``heading_rad=`` only for an estimating controller
        given a heading (``takes_heading``)."""
        if heading_rad is not None and takes_heading(self.controller):
            step: Callable[..., StepResult] = self.controller.step
            return step(uv, ref_h, u_robot, lead_s=lead, heading_rad=heading_rad)
        return self.controller.step(uv, ref_h, u_robot, lead_s=lead)

    def _tick(self, k: int, deadline: float, state: _LoopState) -> LogRow:
        """One period: the world moves (software in the loop), then sense, plan, act, log."""
        t_start = self.clock()
        events: list[Event] = []
        if self.world_tick is not None:
            self.world_tick(k)
        if state.resumed_from_suspend:
            events.append(Event.SUSPENDED)
            state.resumed_from_suspend = False
        if state.continued:
            events.append(Event.CONTINUED)
            state.continued = False
        sensed = self._sense()
        state.note_marker(sensed.found, self.config.max_lost_steps, events)
        state.note_stall(sensed, events)
        result = self._plan(k, sensed, state, events)
        t_control = self.clock()
        acted = self._act(k, result, sensed.found, state, events)
        period = _Period(k, k * self.config.Te_s, deadline, t_start, sensed, result, t_control,
                         acted, events)
        overrun = self._account(period, state)
        self._last = (sensed.image, result.predicted_uv_px)
        return self._log_row(period, overrun)

    def _sense(self) -> _Sensed:
        """Grab a frame (waited for at most the frame deadline) and detect the marker in
        it, timed; a frame of another size than the calibration's is refused."""
        t_begin = self.clock()
        wall = time.monotonic()
        frame = self.grabber.grab(self.config.frame_timeout_s)
        t_grab = self.clock()
        if isinstance(frame, Stalled) or frame is None:
            # no frame: the read blocked past its deadline, or returned none at once (a
            # stream that ended, a device unplugged): the robot is stopped in both cases
            return _Sensed(False, np.full(2, np.nan), t_begin, t_grab, t_grab, None, True,
                           time.monotonic() - wall, ended=frame is None)
        check_frame_size(frame.image, self.frame_size_px)
        det = self.detector.detect(frame.image)
        t_detect = self.clock()
        image = None if frame is None else frame.image
        if det is None or not det.found:
            return _Sensed(False, np.full(2, np.nan), t_begin, t_grab, t_detect, image)
        return _Sensed(True, self._detected_point(det.uv_px), t_begin, t_grab, t_detect, image,
                       heading_rad=detected_heading(getattr(det, "heading_rad", None)))

    def _detected_point(self, uv_px: object) -> Px2:
        """A detection's image point, checked here so that a broken detector is named (not
        the controller's ``y_measured_px``); the run then ends as a fault, the robot stopped."""
        name = f"{type(self.detector).__name__}.detect(...).uv_px"
        if uv_px is None:
            raise ValueError(f"{name}: the marker was found but no image point was given")
        try:
            uv = np.asarray(uv_px, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be 2 finite numbers, got {uv_px!r}") from None
        if uv.shape != (2,) or not np.all(np.isfinite(uv)):
            raise ValueError(f"{name} must be 2 finite numbers, got {uv_px!r}")
        return uv

    def _plan(self, k: int, sensed: _Sensed, state: _LoopState, events: list[Event]) -> StepResult:
        """The controller's step towards the reference over its horizon; with the delay
        compensation, from the instant the command takes effect (about one latency after
        the frame)."""
        cfg = self.config
        lead = min(state.lead_s, 0.9 * cfg.Te_s) if cfg.compensate_delay else 0.0
        t = k * cfg.Te_s
        Np = self.controller.config.horizon.Np
        ref_h = self.reference(t + lead + cfg.Te_s * np.arange(1, Np + 1))
        uv = sensed.uv_px if sensed.found else None
        heading = sensed.heading_rad if sensed.found else None
        return self._control(uv, ref_h, state.u_robot, lead, events, heading)

    def _act(self, k: int, result: StepResult, found: bool, state: _LoopState,
             events: list[Event]) -> _Acted:
        """Send the controller's command, or a stop while the marker has been lost too long
        or the link is not trusted yet (a safe stop is counted when the marker's begins)."""
        cfg = self.config
        stop_for_marker = state.lost > cfg.max_lost_steps
        stalled = state.stalled_since_s is not None  # its safe stop is counted by note_stall
        if stop_for_marker and state.lost == cfg.max_lost_steps + 1 and not stalled:
            events.append(Event.SAFE_STOP)
            state.safe_stops += 1
        link_trusted = state.link_good >= cfg.resume_after_steps
        drive = not stop_for_marker and link_trusted and not stalled
        u_cmd = result.u if drive else np.zeros(2)
        executed = self._send(k, u_cmd, state, events)
        t_sent = self.clock()
        return _Acted(u_cmd, executed,
                      _mode(state.link_good, link_trusted, stop_for_marker, found, stalled), t_sent)

    def _send(self, k: int, u_cmd: Command, state: _LoopState, events: list[Event]) -> Command:
        """``u_cmd`` to the robot: what it executes, once acknowledged. A link that fails
        (a safe stop when it was up, or on the first period) gives NaN: unknown, the robot
        keeps its last command."""
        try:
            executed = np.asarray(self.driver.send(float(u_cmd[0]), float(u_cmd[1])),
                                  dtype=np.float64)
        except (RuntimeError, OSError) as exc:  # the driver's DriverError, or the port's error
            if state.link_good > 0 or k == 0:
                events.append(Event.LINK_LOST)
                state.safe_stops += 1
                events.append(Event.SAFE_STOP)
            state.link_good = 0
            state.link_error = str(exc)
            return np.full(2, np.nan)
        if state.link_good == 0:
            events.append(Event.LINK_RESTORED)
        state.link_good += 1
        state.acked += 1
        state.u_robot = executed
        return executed

    def _account(self, period: _Period, state: _LoopState) -> bool:
        """The latency into the delay compensation's lead; True (an event) when the command
        went out after the next deadline."""
        cfg = self.config
        state.lead_s = 0.9 * state.lead_s + 0.1 * period.latency_s * cfg.speedup
        overrun = period.acted.t_sent > period.deadline + cfg.period_s
        if overrun:
            period.events.append(Event.OVERRUN)
        return overrun

    def _log_row(self, period: _Period, overrun: bool) -> LogRow:
        """The period's row of ``log.csv`` (times in ms)."""
        p, sensed, acted, res = period, period.sensed, period.acted, period.result
        ref_now = self.reference(p.t_s)
        row: LogRow = {
            "k": p.k, "t_s": p.t_s, "lateness_ms": (p.t_start - p.deadline) * 1e3,
            "grab_ms": (sensed.t_grab - sensed.t_begin) * 1e3,
            "detect_ms": (sensed.t_detect - sensed.t_grab) * 1e3,
            "control_ms": (p.t_control - sensed.t_detect) * 1e3,
            "send_ms": (acted.t_sent - p.t_control) * 1e3,
            "latency_ms": p.latency_s * 1e3, "overrun": int(overrun), "found": int(sensed.found),
            "meas_u_px": sensed.uv_px[0], "meas_v_px": sensed.uv_px[1],
            "ref_u_px": float(ref_now[0]), "ref_v_px": float(ref_now[1]),
            "model_u_px": res.model_uv_px[0], "model_v_px": res.model_uv_px[1],
            "v_cmd_mps": acted.u_cmd[0], "w_cmd_radps": acted.u_cmd[1],
            "v_exec_mps": acted.executed[0], "w_exec_radps": acted.executed[1],
            "mode": acted.mode.value, "status": res.status.value, "events": ";".join(p.events),
            "predicted_px": ";".join(f"{u!r} {v!r}" for u, v in res.predicted_uv_px.tolist()),
        }
        if self.truth is not None:
            true_uv, x = self.truth()
            row.update({"true_u_px": true_uv[0], "true_v_px": true_uv[1], "x_m": x[0], "y_m": x[1],
                        "theta_rad": x[2]})
        return row

    # ------------------------------------------------------------------ the run
    def _suspend(self, state: _LoopState) -> None:
        """Ctrl-Z: the robot stopped and the stop acknowledged, then the process suspended;
        a robot that does not acknowledge the stop is a fault (the run ends, never
        suspended with a robot that may still drive)."""
        ok, error = stop_acknowledged(self.driver, self.config.stop_deadline_s, self.clock,
                                      self.sleep)
        if not ok:
            raise RuntimeError(f"SIGTSTP: the stop before suspending was not acknowledged "
                               f"({error})")
        state.u_robot = np.zeros(2)
        state.resumed_from_suspend = True
        suspend_now()

    def _restart(self, k: int, state: _LoopState, result: LoopResult,
                 guard: SignalGuard) -> float | None:
        """After Ctrl-Z (the robot stopped, then the process suspended) or after a SIGCONT
        (a SIGSTOP, which nothing can catch, stopped the process): the loop's new start,
        a fresh clock on which period ``k`` starts now, so that the missed periods are not
        sent in a burst; None when neither happened."""
        if guard.take_suspend():
            self._suspend(state)
            result.suspensions += 1
            guard.take_continued()  # the SIGCONT of this very suspension
        elif guard.take_continued():
            state.continued = True
        else:
            return None
        return self.clock() - k * self.config.period_s

    def _schedule(self, k: int, start: float, state: _LoopState, result: LoopResult,
                  guard: SignalGuard) -> tuple[float, float]:
        """Period ``k``'s clock start and deadline, slept until; a suspension before or
        during the sleep restarts the clock (``_restart``)."""
        period = self.config.period_s
        restarted = self._restart(k, state, result, guard)
        start = start if restarted is None else restarted
        wait = start + k * period - self.clock()
        if wait > 0:
            self.sleep(wait)
            restarted = self._restart(k, state, result, guard)
            start = start if restarted is None else restarted
        return start, start + k * period

    def _periods(self, writer: csv.DictWriter[str], fh: TextIO, result: LoopResult,
                 state: _LoopState, guard: SignalGuard) -> None:
        cfg = self.config
        start = self.clock()
        for k in range(cfg.steps):
            start, deadline = self._schedule(k, start, state, result, guard)
            row = self._tick(k, deadline, state)
            writer.writerow({key: _fmt(v) for key, v in row.items()})
            fh.flush()
            result.steps += 1
            result.overruns += row["overrun"]
            result.lost_frames += 1 - row["found"]
            result.marker_seen += row["found"]
            if self.on_period is not None:
                self.on_period(PeriodRecord(row, *self._last))
            if state.stalled_for_s > cfg.stall_limit_s:
                how = ("its reads returned nothing: the stream ended or the device is gone"
                       if state.stall_ended else "its read blocked")
                raise FrameStalledError(f"the camera sent no frame for {state.stalled_for_s:.1f} s "
                                        f"({how}; the stall limit is {cfg.stall_limit_s:g} s)")

    def _end(self, result: LoopResult, exc: BaseException | None, guard: SignalGuard) -> None:
        """How the loop ended: a signal, a fault, or the last period done."""
        it = interruption(exc) if exc is not None else guard.first
        if it is not None:
            result.ending, result.error = Ending.INTERRUPTED, f"interrupted by {it.name}"
            result.signal_name, result.signal_code = it.name, it.exit_code
        elif exc is not None:
            result.ending, result.error = Ending.FAULT, f"{type(exc).__name__}: {exc}"

    def _final_stop(self, result: LoopResult) -> None:
        """The stop, acknowledged, whatever ended the loop; a stop that did not get through,
        or a robot that never answered, makes the run a fault."""
        ok, error = stop_acknowledged(self.driver, self.config.stop_deadline_s, self.clock, self.sleep)
        result.stop_acknowledged = ok
        problems = []
        if result.steps > 0 and result.acknowledged == 0:
            problems.append("the robot never acknowledged a command")
        if not ok:
            problems.append(f"the final stop was not acknowledged ({error})")
        if result.steps > 0 and result.marker_seen == 0:
            problems.append("the marker was never seen")
        if problems and result.ending is not Ending.FAULT:
            before = f"; {result.error}" if result.error else ""
            result.ending, result.error = Ending.FAULT, "; ".join(problems) + before
        elif problems:
            result.error = "; ".join([result.error or "", *problems]).lstrip("; ")

    def run(self, guard: SignalGuard | None = None) -> LoopResult:
        """Run every period; always ends with the stop sent (and its acknowledgement checked).

        ``guard``: the caller's signal guard (the CLI installs one before start-up); without
        one the loop installs its own for its duration.
        """
        own = guard is None
        guard = guard if guard is not None else SignalGuard()
        with contextlib.ExitStack() as stack:
            if own:
                stack.enter_context(guard)
            # Ctrl-Z is the loop's to act on until its final stop is acknowledged
            stack.enter_context(guard.accept_suspend())
            return self._run_guarded(guard)
        raise AssertionError("unreachable")  # pragma: no cover - the with block returns

    def _run_guarded(self, guard: SignalGuard) -> LoopResult:
        cfg = self.config
        result = LoopResult(Ending.COMPLETED, None, self.log_path,
                            step=step_kind(self.controller))
        state = _LoopState(link_good=cfg.resume_after_steps)
        fh = None
        try:
            try:
                fh = self.log_path.open("w", newline="")
                writer = csv.DictWriter(fh, fieldnames=LOG_COLUMNS, extrasaction="ignore")
                writer.writeheader()
                fh.flush()
                started = guard.first is None  # else a signal deferred during the start-up
                if started:
                    self._periods(writer, fh, result, state, guard)
                self._end(result, None, guard)
                if not started:
                    result.error = f"{result.error} during the start-up"
            except BaseException as exc:  # a signal, Ctrl-C or a fault: the robot is stopped below
                guard.hold()
                guard.record(exc)
                self._end(result, exc, guard)
        except BaseException as late:  # a signal while the first cause was being recorded
            guard.hold()
            self._end(result, late, guard)
        finally:
            guard.hold()  # nothing may break the stop
            result.safe_stops = state.safe_stops
            result.acknowledged = state.acked
            result.stalled_periods = state.stalled_periods
            self._final_stop(result)
            result.read_outstanding = self.grabber.outstanding
            self.grabber.close()
            if guard.take_suspend():  # Ctrl-Z during the last period or the final stop:
                suspend_now()  # the robot is stopped now
            if fh is not None:
                _close_log(fh, result)
        return result


def _close_log(fh: TextIO, result: LoopResult) -> None:
    """Close the log; a close that fails (a full disk flushing its last row) makes the run
    a fault, never loses the result (the robot's stop and its acknowledgement)."""
    try:
        fh.close()
    except OSError as exc:
        result.log_error = exc
        before = f"; {result.error}" if result.error else ""
        result.ending = Ending.FAULT if result.ending is Ending.COMPLETED else result.ending
        result.error = f"{result.log_path.name} could not be written ({exc}){before}"


def _column(rows: list[dict[str, Any]], key: str) -> FloatArray:
    return np.array([r[key] for r in rows], dtype=float)


def _stat(x: FloatArray, fn: Callable[[FloatArray], float]) -> float | None:
    """A statistic, or None (JSON null) when it is undefined (no sample)."""
    x = x[np.isfinite(x)]
    return float(fn(x)) if x.size else None


def _tracking_metrics(rows: list[dict[str, Any]], transient_s: float) -> dict[str, Any]:
    t = _column(rows, "t_s")
    ref = np.column_stack((_column(rows, "ref_u_px"), _column(rows, "ref_v_px")))
    true = np.column_stack((_column(rows, "true_u_px"), _column(rows, "true_v_px")))
    meas = np.column_stack((_column(rows, "meas_u_px"), _column(rows, "meas_v_px")))
    e = np.linalg.norm(ref - true, axis=1)
    after = (t >= transient_s) & np.array([r["mode"] == Mode.TRACKING.value for r in rows])
    em = np.linalg.norm(ref - meas, axis=1)
    return {
        "transient_s": transient_s,
        "criterion_px": float(np.sqrt(np.sum(e**2))),
        "max_px_after_transient": _stat(e[after], np.max),
        "rms_px_after_transient": _stat(e[after], lambda x: np.sqrt(np.mean(x**2))),
        "detector_max_px_after_transient": _stat(em[after], np.max),
        "detection_error_px_max": _stat(np.linalg.norm(meas - true, axis=1), np.max),
    }


def loop_metrics(result: LoopResult, transient_s: float = 2.0) -> dict[str, Any]:
    """The loop's own figures for ``metrics.json``, computed from the log on disk, so that
    they always describe exactly the rows it holds. Undefined statistics are None."""
    rows = read_log(result.log_path) if result.log_path.exists() else []
    lat, late = _column(rows, "latency_ms"), np.abs(_column(rows, "lateness_ms"))
    out: dict[str, Any] = {
        "ending": result.ending.value,
        "error": result.error,
        "signal": result.signal_name,
        "exit_code": result.exit_code,
        "stop_acknowledged": result.stop_acknowledged,
        "acknowledged_commands": result.acknowledged,
        "steps": len(rows),
        "latency_ms": {"median": _stat(lat, np.median), "p99": _stat(lat, lambda x: np.percentile(x, 99)),
                       "max": _stat(lat, np.max)},
        "latency_parts_ms": {part: _stat(_column(rows, f"{part}_ms"), np.median)
                             for part in ("grab", "detect", "control", "send")},
        "jitter_ms": {"p99": _stat(late, lambda x: np.percentile(x, 99)), "max": _stat(late, np.max)},
        "overruns": int(sum(r["overrun"] for r in rows)),
        "overrun_share": (sum(r["overrun"] for r in rows) / len(rows)) if rows else None,
        "lost_frames": int(sum(1 - r["found"] for r in rows)),
        "safe_stops": result.safe_stops,
        # counted by event: a stall while the link is down is in the link's mode
        "stalled_periods": int(sum(Event.FRAME_STALL.value in r.get("events", "").split(";")
                                   for r in rows)),
        "suspensions": result.suspensions,
        "modes": {m.value: sum(r["mode"] == m.value for r in rows) for m in Mode},
    }
    out["degraded"] = degraded(out)
    if rows and "true_u_px" in rows[0] and np.isfinite(rows[0]["true_u_px"]):
        out.update(_tracking_metrics(rows, transient_s))
    return out


def degraded(m: dict[str, Any]) -> list[str]:
    """What made a run worse than its period promised, from its metrics (empty: nothing):
    overrun periods (their count and share), lost frames, safe stops."""
    reasons = []
    if m["overruns"]:
        reasons.append(f"{m['overruns']} of {m['steps']} periods overran "
                       f"({100 * m['overrun_share']:.1f} %)")
    if m["lost_frames"]:
        reasons.append(f"{m['lost_frames']} frames without the marker")
    if m["safe_stops"]:
        reasons.append(f"{m['safe_stops']} safe stops")
    if m.get("stalled_periods"):
        reasons.append(f"{m['stalled_periods']} periods without a frame (camera stall)")
    if m.get("suspensions"):
        n = m["suspensions"]
        reasons.append(f"suspended {n} time{'s' if n != 1 else ''} (Ctrl-Z)")
    return reasons
