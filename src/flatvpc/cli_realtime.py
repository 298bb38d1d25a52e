"""``flatvpc realtime``: the fixed-rate loop, in the software-in-the-loop rig or on a bench.

Order of work, for safety: every option, file and scenario is checked first (nothing is
created, no device opened); then the output goes into a temporary folder, the devices are
opened with signals deferred, the loop runs, the robot is stopped (acknowledged), the
metrics are written, and only then is the folder renamed into place.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import stat
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

from flatvpc.cli_common import (
    UserError,
    check_mcap_profile,
    default_out,
    load_scenario,
    scenario_inputs,
)
from flatvpc.realtime.signals import Interrupted, SignalGuard

if TYPE_CHECKING:  # imported where used: the extras are checked first, start-up stays quick
    from flatvpc.control.config import VPCConfig
    from flatvpc.control.options import Horizon
    from flatvpc.models.camera import Camera
    from flatvpc.realtime.grabber import FrameGrabber
    from flatvpc.realtime.loop import Detector, LogRow, LoopResult, PeriodRecord
    from flatvpc.realtime.vision import Frame, MarkerSpec
    from flatvpc.report.recording import RealtimeRecorder
    from flatvpc.sim.references import ImageReference
    from flatvpc.sim.scenario import Scenario
    from flatvpc.types import FloatArray, Px2

#: Periods waited for the first detection on a bench before giving up.
FIRST_MARKER_FRAMES = 50
#: The longest wait (s) for one of those first frames before the camera is deemed stalled.
FIRST_FRAME_TIMEOUT_S = 5.0
#: The longest fault window (s) of --hide-marker and --drop-link.
MAX_WINDOW_S = 1e6
#: The largest --marker-size (m): a marker is printed on a sheet; a side of 1e300 m made
#: solvePnP's pose non-finite, an error that named the image.
MAX_MARKER_M = 10.0
#: The default folder: ``ROOT/<scenario>-<controller>-<time>``, new for every run.
ROOT = Path("flatvpc-realtime")


def _positive(name: str, value: float | None, minimum: float = 0.0, strict: bool = True) -> None:
    if value is None:
        return
    ok = math.isfinite(value) and (value > minimum if strict else value >= minimum)
    if not ok:
        raise UserError(f"{name} must be a finite number {'>' if strict else '>='} {minimum:g}, "
                        f"got {value:g}")


def check_marker_size(value: float) -> None:
    """``--marker-size`` finite, > 0 and at most ``MAX_MARKER_M``, checked before any file
    is read, so that the error names the option (not the image, nor ``marker_size_m``)."""
    _positive("--marker-size", value)
    if value > MAX_MARKER_M:
        raise UserError(f"--marker-size must be <= {MAX_MARKER_M:g} m, got {value:g}")


def check_marker_height(value: float) -> None:
    """``--marker-height`` finite, >= 0 and at most ``MAX_MARKER_HEIGHT_M``, named."""
    from flatvpc.realtime.vision import check_marker_height_m

    try:
        check_marker_height_m(value, "--marker-height")
    except ValueError as exc:
        raise UserError(str(exc)) from None


def marker_spec(args: argparse.Namespace) -> MarkerSpec:
    """The marker of ``--dictionary``, ``--marker-id`` (and, where given, ``--marker-size``
    and ``--marker-height``); a bad one is a one-line error naming the option."""
    from flatvpc.realtime.vision import MarkerSpec, aruco_dictionary

    try:
        aruco_dictionary(args.dictionary)
    except ValueError as exc:
        raise UserError(f"--dictionary: {exc}") from None
    try:
        spec = MarkerSpec(args.dictionary, args.marker_id)
    except ValueError as exc:
        raise UserError(f"--marker-id: {exc}") from None
    if getattr(args, "marker_height", None) is None:  # a command without --marker-height
        return spec
    return MarkerSpec(args.dictionary, args.marker_id, args.marker_size, args.marker_height)


def check_options(args: argparse.Namespace) -> None:
    """Every numeric option of ``realtime``, before anything is created."""
    if args.te is not None and not (math.isfinite(args.te) and args.te >= 1e-3):
        raise UserError(f"--te must be a finite number >= 0.001 s, got {args.te:g}")
    _positive("--duration", args.duration)
    _positive("--speedup", args.speedup)
    if args.speedup > 1000:
        raise UserError(f"--speedup must be <= 1000, got {args.speedup:g}")
    _positive("--stall-limit", args.stall_limit)
    if args.stall_limit > MAX_WINDOW_S:
        raise UserError(f"--stall-limit must be <= {MAX_WINDOW_S:g} s, got {args.stall_limit:g}")
    check_marker_size(args.marker_size)
    check_marker_height(args.marker_height)
    if not math.isfinite(args.theta0_deg):
        raise UserError(f"--theta0-deg must be finite, got {args.theta0_deg:g}")
    if args.max_lost_steps < 0:
        raise UserError(f"--max-lost-steps must be >= 0, got {args.max_lost_steps}")
    if not 0 <= args.live_port <= 65535:
        raise UserError(f"--live-port must be in [0, 65535], got {args.live_port}")
    if args.baudrate <= 0:
        raise UserError(f"--baudrate must be > 0, got {args.baudrate}")
    if args.sim:
        given = [f"--{n}" for n in ("camera", "robot", "intrinsics", "plane", "trajectory")
                 if getattr(args, n) is not None]
        if given or args.scenario:
            raise UserError(f"{', '.join(given + (['--scenario'] if args.scenario else []))}: "
                            "real-bench options, not used with --sim")
    _check_camera(args.camera)
    for name in ("hide_marker", "drop_link", "stall_camera"):
        window = getattr(args, name)
        option = f"--{name.replace('_', '-')}"
        if window is not None and not args.sim:
            raise UserError(f"{option} is a software-in-the-loop fault: use it with --sim")
        if window is not None and not (0 <= window[0] <= MAX_WINDOW_S and 0 < window[1] <= MAX_WINDOW_S):
            raise UserError(f"{option} needs 0 <= START_S <= {MAX_WINDOW_S:g} and "
                            f"0 < DURATION_S <= {MAX_WINDOW_S:g}, got {window[0]:g} {window[1]:g}")


def check_periods(duration_s: float, Te_s: float, max_steps: int) -> None:
    ratio = duration_s / Te_s
    if ratio < 0.5:
        raise UserError(f"--duration: {duration_s:g} s is shorter than half a period "
                        f"(Te_s = {Te_s:g} s)")
    if not ratio < max_steps + 0.5:
        n = f"{ratio:.0f}" if math.isfinite(ratio) else "infinitely many"
        raise UserError(f"--duration: {n} periods of {Te_s:g} s exceed the limit of {max_steps} "
                        "(raise it with --max-steps)")


def _check_camera(camera: str | None) -> None:
    """A camera path that is a FIFO would block OpenCV forever: refuse it. Device indices,
    device files (/dev/video0) and stream URLs pass."""
    if camera is None or str(camera).isdigit():
        return
    try:
        mode = os.stat(camera).st_mode
    except OSError:
        return  # a URL or a capture pattern (frames/%03d.png): OpenCV tells
    if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode) or stat.S_ISDIR(mode):
        raise UserError(f"--camera: {camera} is not a camera, video or image file")


@dataclass(frozen=True)
class RunInfo:
    """What the metrics say about the run besides the loop's own figures."""

    scenario: str
    controller: str
    Te_s: float
    speedup: float
    transient_s: float
    seed: int | None = None  # the rig's noise (None on a bench: nothing is drawn)
    scenario_text: str | None = None  # the TOML that ran, copied as scenario.toml


def _sil(args: argparse.Namespace) -> tuple[Scenario, RunInfo, float]:
    # the scenario's own duration does not matter when --duration is given: the number of
    # periods is checked below on the duration that will run
    scenario, text = load_scenario(args.sim, sys.maxsize)
    m = scenario.spec.measurement
    if m.outlier_prob > 0 or m.dropout_prob > 0 or m.delay_steps > 0:
        print(f"flatvpc: warning: {args.sim}: measurement: outliers, dropouts and delay are not "
              "simulated by the software-in-the-loop rig (use --hide-marker for lost frames)",
              file=sys.stderr)
    Te_s = args.te or scenario.config.Te_s
    _horizon_at(scenario, Te_s)  # the horizon at --te, checked before the rig starts
    duration = args.duration if args.duration is not None else scenario.spec.duration_s
    info = RunInfo(scenario.spec.name, scenario.config.model.name, Te_s, args.speedup,
                   scenario.spec.transient_s, scenario.spec.seed, text)
    return scenario, info, duration


def _horizon_at(scenario: Scenario, Te_s: float) -> Horizon:
    """The scenario's horizon at the period ``--te`` gives (``control.config.horizon_at``);
    one that cannot be is a one-line error naming ``--te``."""
    from flatvpc.control.config import horizon_at

    try:
        return horizon_at(scenario.config.horizon, Te_s, scenario.spec.controller.Tp_s)
    except ValueError as exc:
        raise UserError(f"--te {Te_s:g}: {exc}") from None


def _run_sil(args: argparse.Namespace, scenario: Scenario, duration_s: float, log: Path,
             guard: SignalGuard, status: Callable[[PeriodRecord], None]) -> LoopResult:
    from flatvpc.realtime.rig import Faults, run_sil

    faults = Faults(
        hide_marker=None if args.hide_marker is None else tuple(args.hide_marker),
        drop_link=None if args.drop_link is None else tuple(args.drop_link),
        stall_camera=None if args.stall_camera is None else tuple(args.stall_camera))
    return run_sil(scenario, log, duration_s, args.speedup, args.te, faults,
                   args.max_lost_steps, marker_spec(args),
                   compensate_delay=args.compensate_delay, guard=guard, on_period=status,
                   stall_limit_s=args.stall_limit)


@dataclass(frozen=True)
class BenchFiles:
    """A real bench's calibration and trajectory, read and checked (no device opened)."""

    camera: Camera
    K: FloatArray
    dist: FloatArray
    reference: ImageReference
    config: VPCConfig | None = None  # --scenario: its controller (else the defaults)


def _bench_files(args: argparse.Namespace) -> tuple[BenchFiles, RunInfo, float]:
    from flatvpc.realtime.calibration import camera_from_files, read_intrinsics
    from flatvpc.sim.references import check_reference_in_image, from_csv

    needed = ("camera", "robot", "intrinsics", "plane") + (() if args.scenario else ("trajectory",))
    missing = [name for name in needed if getattr(args, name) is None]
    if missing:
        raise UserError("a real bench needs --" + ", --".join(missing) + " (or use --sim SCENARIO)")
    if args.scenario and (args.trajectory or args.controller):
        raise UserError("--scenario gives the reference and the controller: not with "
                        "--trajectory or --controller")
    camera = camera_from_files(args.intrinsics, args.plane)
    K, dist, _, _ = read_intrinsics(args.intrinsics)
    if args.scenario:
        return _bench_scenario(args, camera, K, dist)
    reference = from_csv(args.trajectory)
    Te_s = args.te or 0.1
    duration = args.duration if args.duration is not None else reference.duration_s
    # the whole horizon of the last period must be seen too
    check_reference_in_image(reference, camera, duration + 10 * Te_s, str(args.trajectory))
    controller = args.controller or "flat"
    from flatvpc.control.predictors import model_names

    if controller not in model_names():  # checked before anything is opened
        raise UserError(f"--controller: unknown model '{controller}' "
                        f"(known: {', '.join(model_names())})")
    info = RunInfo("bench", controller, Te_s, 1.0, 2.0)
    return BenchFiles(camera, K, dist, reference), info, duration


def _bench_scenario(args: argparse.Namespace, camera: Camera, K: FloatArray,
                    dist: FloatArray) -> tuple[BenchFiles, RunInfo, float]:
    """A real bench set up from a scenario file: its controller (model, horizons, bounds,
    rate limits, forbidden areas, solver) and its reference (of any kind: a floor path is
    drawn through the bench's camera), the image bounds on the bench camera's image; the
    file's simulated camera and process are not used."""
    from dataclasses import replace

    from flatvpc.control.options import ImageBounds
    from flatvpc.sim.references import check_reference_in_image
    from flatvpc.sim.scenario import build_reference

    sc, text = load_scenario(args.scenario, sys.maxsize)
    # the reference of any kind, a floor path too, as the bench's camera sees it (a CSV
    # path is relative to the scenario file, as for 'run')
    path = Path(args.scenario)
    reference = build_reference(sc.spec.reference, camera,
                                path.parent if path.is_file() else None)
    Te_s = args.te or sc.config.Te_s
    i = camera.intrinsics
    limits = sc.config.limits
    if limits.image_bounds is not None:
        margin = float(limits.image_bounds.u_min_px)  # the scenario's margin, on this image
        limits = replace(limits, image_bounds=ImageBounds.image(i.width_px, i.height_px, margin))
    config = replace(sc.config, limits=limits, horizon=_horizon_at(sc, Te_s))
    duration = args.duration if args.duration is not None else sc.spec.duration_s
    check_reference_in_image(reference, camera, duration + config.horizon.Np * Te_s,
                             str(args.scenario))
    info = RunInfo(sc.spec.name, sc.config.model.name, Te_s, 1.0, sc.spec.transient_s,
                   scenario_text=text)
    return BenchFiles(camera, K, dist, reference, config), info, duration


class NoStartError(RuntimeError):
    """The bench could not start (no marker, no frame): a fault, exit 1, robot stopped."""


def _first_marker(grabber: FrameGrabber[Frame], detector: Detector, guard: SignalGuard,
                  size_px: tuple[int, int]) -> Px2 | None:
    """The marker's image point in one of the first frames; None when a signal came first.
    Each frame is waited for at most ``FIRST_FRAME_TIMEOUT_S`` (a stalled camera is a fault,
    and a signal, deferred here, is acted on within a slice); a frame of another size than
    the intrinsics' is refused before any command."""
    from flatvpc.realtime.grabber import Stalled
    from flatvpc.realtime.loop import FrameSizeError, check_frame_size

    for _ in range(FIRST_MARKER_FRAMES):
        frame = grabber.grab_until(FIRST_FRAME_TIMEOUT_S, lambda: guard.first is not None)
        if guard.first is not None:
            return None
        if isinstance(frame, Stalled):
            raise NoStartError(f"--camera: no frame came in {FIRST_FRAME_TIMEOUT_S:g} s")
        if frame is None:
            continue
        try:
            check_frame_size(frame.image, size_px)
        except FrameSizeError as exc:
            raise UserError(f"--camera, --intrinsics: {exc}") from None
        det = detector.detect(frame.image)
        if det is not None and det.found:
            return det.uv_px
    raise NoStartError(f"the marker was not seen in the first {FIRST_MARKER_FRAMES} frames")


class StopWitness:
    """The robot's driver as the loop sees it (``send``, ``stop``), recording whether the
    last command was a stop the robot acknowledged. A log the loop cannot write (a full
    disk) ends its run with that error once the robot is stopped, and the loop's result,
    which says whether the stop was acknowledged, is lost with it; this still tells."""

    def __init__(self) -> None:
        self.driver: Any = None
        self.stopped = False  # the last command was a stop, acknowledged

    def wrap(self, driver: Any) -> StopWitness:
        self.driver = driver
        return self

    def send(self, v_mps: float, w_radps: float) -> Any:
        self.stopped = False
        return self.driver.send(v_mps, w_radps)

    def stop(self) -> None:
        self.stopped = False
        self.driver.stop()
        self.stopped = True


def _run_bench(args: argparse.Namespace, files: BenchFiles, info: RunInfo, duration_s: float,
               log: Path, guard: SignalGuard, status: Callable[[PeriodRecord], None],
               witness: StopWitness) -> Any:
    """The loop on a real bench: camera, Khepera on a serial port, calibration files."""
    from flatvpc.control.config import VPCConfig
    from flatvpc.control.controllers import make_controller
    from flatvpc.control.options import Horizon, ImageBounds, Limits
    from flatvpc.control.predictors import build_model
    from flatvpc.realtime.drivers import DriverError, KheperaDriver, SerialSettings
    from flatvpc.realtime.grabber import FrameGrabber
    from flatvpc.realtime.loop import LoopConfig, RealtimeLoop, stopped_before_start
    from flatvpc.realtime.vision import ArucoDetector, VideoSource

    i = files.camera.intrinsics
    config = files.config or VPCConfig(
        horizon=Horizon(Te_s=info.Te_s), model=build_model(info.controller),
        limits=Limits(image_bounds=ImageBounds.image(i.width_px, i.height_px)))
    loop_config = LoopConfig(Te_s=info.Te_s, duration_s=duration_s,
                             max_lost_steps=args.max_lost_steps,
                             compensate_delay=args.compensate_delay,
                             stall_limit_s=args.stall_limit)
    detector = ArucoDetector(files.K, files.dist, marker_spec(args), floor=files.camera)
    with guard.defer():
        source = VideoSource(int(args.camera) if str(args.camera).isdigit() else args.camera)
    driver = None
    grabber = FrameGrabber(source)
    size_px = (i.width_px, i.height_px)
    try:
        with guard.defer():
            try:
                driver = KheperaDriver(SerialSettings(port=args.robot, baudrate=args.baudrate))
            except DriverError as exc:  # the port cannot be opened
                raise UserError(str(exc)) from None
        with guard.defer():
            try:
                first = _first_marker(grabber, detector, guard, size_px)
            except NoStartError as exc:  # a fault, the robot stopped and the stop acknowledged
                return stopped_before_start(driver, log, guard, loop_config.stop_deadline_s,
                                            fault=str(exc))
        if first is None:  # interrupted while waiting for the marker
            return stopped_before_start(driver, log, guard, loop_config.stop_deadline_s)
        # the internal model starts where the marker is first seen, with the given heading
        xy = files.camera.back_project(first)
        controller = make_controller(config, files.camera,
                                     [xy[0], xy[1], math.radians(args.theta0_deg)])
        return RealtimeLoop(controller, grabber, detector, witness.wrap(driver), files.reference,
                            loop_config,
                            log, on_period=status, frame_size_px=size_px).run(guard)
    finally:
        with guard.defer():
            if driver is not None:
                driver.close()
            if not grabber.outstanding:  # a read that never returned: OpenCV must not be
                source.close()           # released under it (the process exit releases it)
            grabber.close()


class LiveStatus:
    """One live line on a terminal's stderr while the loop runs (at most 4 updates a
    second): the period, the image error, the latency, the overruns and the link's state.
    Nothing when stderr is not a terminal, or with ``--quiet``."""

    def __init__(self, total: int, enabled: bool) -> None:
        from rich.console import Console

        self.total, self.overruns, self._last = total, 0, 0.0
        console = Console(stderr=True)
        self._live: Any = None
        if enabled and console.is_terminal:
            from rich.live import Live

            self._live = Live("", console=console, transient=True, refresh_per_second=4)
            self._live.start()

    @staticmethod
    def line(row: LogRow, total: int, overruns: int) -> str:
        """The status of the period ``row``."""
        k = row["k"] + 1
        err = math.hypot(row["ref_u_px"] - row["meas_u_px"], row["ref_v_px"] - row["meas_v_px"])
        error = f"{err:.1f} px" if math.isfinite(err) else "marker lost"
        link = "link ok" if math.isfinite(row["v_exec_mps"]) else "LINK DOWN"
        return (f"period {k}/{total}  error {error}  latency {row['latency_ms']:.1f} ms  "
                f"overruns {overruns} ({100 * overruns / k:.1f} %)  {row['mode']}  {link}")

    def __call__(self, record: PeriodRecord) -> None:
        row = record.row
        self.overruns += row["overrun"]
        now = time.monotonic()
        if self._live is not None and now - self._last >= 0.25:
            self._last = now
            self._live.update(self.line(row, self.total, self.overruns))

    def close(self) -> None:
        if self._live is not None:
            self._live.stop()


def _ms(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def summary(m: dict[str, Any]) -> str:
    """One line: how it ended (DEGRADED, and why, when periods overran, frames were lost
    or the robot was stopped for safety), timing, overruns (count and share), faults."""
    lat = m["latency_ms"]
    share = m["overrun_share"]
    track = (f"; tracking after {m['transient_s']:g} s max {_ms(m['max_px_after_transient'])} px"
             if "max_px_after_transient" in m else "")
    over = f"overruns {m['overruns']}" + (f" ({100 * share:.1f} %)" if share else "")
    stop = "stop acknowledged" if m["stop_acknowledged"] else "STOP NOT ACKNOWLEDGED"
    ending = m["ending"] + (f", DEGRADED ({'; '.join(m['degraded'])})" if m.get("degraded")
                            else "")
    step = (m.get("provenance") or {}).get("step")
    return (f"{ending}: {m['steps']} periods, latency{f' ({step} step)' if step else ''} "
            f"median {_ms(lat['median'])} ms "
            f"p99 {_ms(lat['p99'])} ms max {_ms(lat['max'])} ms, jitter p99 "
            f"{_ms(m['jitter_ms']['p99'])} ms, {over}, lost frames {m['lost_frames']}, "
            f"safe stops {m['safe_stops']}, {stop}{track}")


def interrupted_before_connecting(log: Path, exc: Interrupted) -> LoopResult:
    """The result of a signal that came before the robot's port was open: no command was
    sent, so there is no stop to send; the log is empty and the metrics say so."""
    from flatvpc.realtime.loop import LOG_COLUMNS, Ending, LoopResult

    log.write_text(",".join(LOG_COLUMNS) + "\n")
    return LoopResult(Ending.INTERRUPTED, f"interrupted by {exc.name} during the start-up, "
                      "before the robot was connected (no command was sent)", log,
                      signal_name=exc.name, signal_code=exc.exit_code)


def _late_signal(result: LoopResult, guard: SignalGuard) -> None:
    """A signal that came during the shutdown, after the last period: the exit code says so."""
    from flatvpc.realtime.loop import Ending

    first = guard.first
    if first is not None and result.ending is Ending.COMPLETED:
        result.ending = Ending.INTERRUPTED
        result.error = f"interrupted by {first.name} during the shutdown (every period done)"
        result.signal_name, result.signal_code = first.name, first.exit_code


def _check_video_size(args: argparse.Namespace, camera: Camera) -> None:
    """``--video`` of a camera whose frames are too big to encode or hold: refused before
    anything is opened, in one line naming the option."""
    if args.video:
        from flatvpc.report.video import check_frame_size

        i = camera.intrinsics
        check_frame_size((i.width_px, i.height_px), "--video", "the camera's frame")


def _recorder(args: argparse.Namespace, out: Path, Te_s: float,
              camera: Camera) -> RealtimeRecorder | None:
    """The recording the options ask for (``--video``, ``--mcap``, ``--live``), or None;
    ``camera``'s model and pose are recorded with it."""
    if not (args.video or args.mcap or args.live):
        return None
    from flatvpc.report.recording import RealtimeRecorder

    recorder = RealtimeRecorder(out, Te_s, args.video, args.mcap, args.live, args.live_port,
                                camera=camera, mcap_profile=args.mcap_profile)
    if recorder.live_address is not None:
        print(f"live view: {recorder.live_address} (the Foxglove app: open a connection, "
              "Foxglove WebSocket)", flush=True)
    return recorder


def _figure(log: Path, info: RunInfo, out: Path, step: str | None) -> None:
    """``realtime.png``: latency, jitter, error and mode of the periods logged; the title
    names the step whose latency it is."""
    from flatvpc.realtime.loop import read_log
    from flatvpc.report.figures import realtime_figure

    rows = read_log(log) if log.exists() else []
    if rows:
        fig = realtime_figure(rows, info.Te_s, info.speedup,
                              f"{info.scenario} ({info.controller}"
                              f"{f', {step} step' if step else ''}): realtime")
        fig.savefig(out / "realtime.png", dpi=120, bbox_inches="tight", pad_inches=0.1)


def _stop_said(bench: bool, acknowledged: bool) -> str:
    """What a full disk's line says of the robot: a bench's stop, acknowledged or not (the
    rig's robot is simulated: nothing)."""
    if not bench:
        return ""
    return ("the robot was stopped and its stop acknowledged; " if acknowledged
            else "THE ROBOT'S STOP WAS NOT ACKNOWLEDGED; ")


@contextlib.contextmanager
def _writing(out: Path, name: str, stop: Callable[[], str]) -> Iterator[None]:
    """A full disk while ``name`` is written: one line naming ``--out`` and the file, and
    what became of the robot (``stop()``); a fault, the folder left as it was."""
    from flatvpc.report.atomic import DISK_FULL, disk_full

    try:
        yield
    except OSError as exc:
        if exc.errno not in DISK_FULL:
            raise
        raise disk_full("--out", out, name, exc, f"{stop()}nothing was written") from None


def realtime(args: argparse.Namespace, guard: SignalGuard) -> int:
    import flatvpc.realtime.rig  # noqa: F401  the extras, checked before anything is created
    from flatvpc.realtime.loop import loop_metrics
    from flatvpc.report.atomic import atomic_dir, check_out, write_json
    from flatvpc.report.provenance import provenance

    check_options(args)
    if args.mcap or args.live:
        import foxglove  # noqa: F401  the viewer extra, before anything is created
    check_mcap_profile(args.mcap_profile, args.mcap)
    if args.mcap and args.mcap_profile == "ros2":
        import rosbags  # noqa: F401  the viewer extra too, before anything is created
    if args.video:
        import av  # noqa: F401  the realtime extra (it encodes the MP4), before anything is created
    if args.out is not None:
        check_out(args.out, args.overwrite)
    if args.sim:
        scenario, info, duration = _sil(args)
        inputs = scenario_inputs(args.sim, scenario)
    else:
        files, info, duration = _bench_files(args)
        inputs = tuple(Path(p) for p in (args.intrinsics, args.plane, args.trajectory,
                                         args.scenario)
                       if p is not None and Path(p).is_file())
    check_periods(duration, info.Te_s, args.max_steps)
    _check_video_size(args, scenario.true_camera if args.sim else files.camera)
    out = check_out(args.out if args.out is not None
                    else default_out(ROOT, (info.scenario, info.controller)),
                    args.overwrite, inputs=inputs)
    with atomic_dir(out, args.overwrite, guard, inputs) as tmp:
        log = tmp / "log.csv"
        status = LiveStatus(round(duration / info.Te_s), not args.quiet)
        recorder = _recorder(args, tmp, info.Te_s,
                             scenario.true_camera if args.sim else files.camera)

        def on_period(record: PeriodRecord) -> None:
            status(record)
            if recorder is not None:
                recorder(record)

        witness = StopWitness()
        try:
            with _writing(out, log.name, lambda: _stop_said(not args.sim, witness.stopped)):
                result = (_run_sil(args, scenario, duration, log, guard, on_period) if args.sim
                          else _run_bench(args, files, info, duration, log, guard, on_period,
                                          witness))
        except Interrupted as exc:  # before the robot was connected: nothing was ever sent
            result = interrupted_before_connecting(log, exc)
        finally:
            status.close()
            if recorder is not None:  # a stalled viewer never holds the end, nor a signal
                recorder.close(lambda: guard.first is not None)
        _late_signal(result, guard)
        failures = recorder.failures if recorder is not None else []
        m = {"scenario": info.scenario, "controller": info.controller, "Te_s": info.Te_s,
             "speedup": info.speedup, **loop_metrics(result, info.transient_s),
             "recording_errors": failures, "provenance": provenance(info.seed, result.step)}
        stop = partial(_stop_said, not args.sim, result.stop_acknowledged)
        with _writing(out, log.name, stop):  # the log's own last write, said first
            if result.log_error is not None:
                raise result.log_error
        with _writing(out, "metrics.json", stop):
            write_json(tmp / "metrics.json", m)
        if info.scenario_text is not None:
            with _writing(out, "scenario.toml", stop):
                (tmp / "scenario.toml").write_text(info.scenario_text)
        with _writing(out, "realtime.png", stop):
            _figure(log, info, tmp, result.step)
    print(summary(m))
    if result.error:
        print(f"flatvpc: {result.ending.value}: {result.error}", file=sys.stderr)
    print(f"wrote {out}/log.csv, metrics.json" + "".join(
        f", {name}" for name in ("scenario.toml", "realtime.png", "video.mp4", "run.mcap")
        if (out / name).exists()))
    for line in failures:  # the log and the metrics are whole: a fault, exit 1
        print(f"flatvpc: fault: {line}", file=sys.stderr)
    return int(result.exit_code) or (1 if failures else 0)
