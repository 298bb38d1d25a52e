"""Command-line interface: ``flatvpc --help``.

Every ending is one line and an exit code, never a traceback:

* a user error (a bad scenario, option or file): ``flatvpc: error: ...``, exit 2;
* a missing optional dependency: the extra to install, exit 2;
* a terminating signal (SIGINT, SIGTERM, SIGHUP, SIGQUIT): exit 128 + its number
  (130, 143, 129, 131); the command's outputs are then left as they were;
* a recording (``--video``, ``--gif``, ``--mcap``) that could not be made, a full disk
  say: ``flatvpc: fault: OPTION: ...``, exit 1; the run's other outputs are written whole;
* a bug: ``flatvpc: internal error: ...``, exit 1 (``FLATVPC_DEBUG=1`` shows the traceback).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn, TextIO, cast

from flatvpc import __version__
from flatvpc.cli_common import (
    UserError,
    check_mcap_profile,
    default_out,
    load_scenario,
    scenario_inputs,
)
from flatvpc.realtime.signals import TERMINATING, SignalGuard, interruption
from flatvpc.report.terminal import print_table

if TYPE_CHECKING:
    from flatvpc.control.compiled import Readiness
    from flatvpc.sim.closed_loop import ClosedLoopLog
    from flatvpc.sim.scenario import Scenario

    #: The ``add_subparsers`` action of ``build_parser``: its ``add_parser`` makes a ``_Parser``.
    _Commands = argparse._SubParsersAction["_Parser"]

#: Modules of the optional extras, and the extra that brings each.
EXTRAS = {"cv2": "realtime", "serial": "realtime", "yaml": "realtime", "av": "realtime",
          "casadi": "bench", "foxglove": "viewer", "mcap": "viewer",
          "rosbags": "viewer"}
#: The most characters of an error's text printed on its one line.
MESSAGE_CHARS = 400
#: The default folders of ``run`` (``RUNS_ROOT/<scenario>-<controller>-<time>``) and of
#: ``table1`` (``TABLE1_ROOT/<time>``): a second run never collides with the first.
RUNS_ROOT = Path("flatvpc-runs")
TABLE1_ROOT = Path("flatvpc-table1")


def _print_model_demo() -> None:
    """The image of a robot path under a tilted, rolled camera, and a flatness check."""
    import numpy as np

    from flatvpc.models import flatness
    from flatvpc.models.camera import Camera, Intrinsics
    from flatvpc.models.global_model import rollout

    camera = Camera.from_look_at(Intrinsics(800.0, 800.0, 320.0, 240.0), [0.2, -1.4, 1.2],
                                 [0.0, 0.4], roll_rad=0.15)
    Te_s, n = 0.1, 40
    U = np.tile([0.2, 0.5], (n, 1))
    pred = rollout(camera, [0.0, 0.0, 0.0], U, Te_s)
    print(f"camera: height {camera.height_m:.3f} m, centre {np.round(camera.center_m, 3).tolist()}")
    print(f"robot: v = {U[0, 0]} m/s, w = {U[0, 1]} rad/s for {n} samples of {Te_s} s")
    print(" k     t_s    x_m     y_m   theta   u_px    v_px")
    for k in range(0, n, 5):
        x = pred.states_m_rad[k + 1]
        uv = pred.uv_px[k]
        print(f"{k + 1:2d} {(k + 1) * Te_s:7.2f} {x[0]:7.3f} {x[1]:7.3f} {x[2]:6.3f} "
              f"{uv[0]:7.2f} {uv[1]:7.2f}")
    z, dz, ddz = flatness.flat_from_state(camera, pred.states_m_rad[-1], U[-1, 0], U[-1, 1], 0.0)
    back = flatness.inputs_from_flat(camera, z, dz, ddz)
    print(f"flatness check at the end: v = {float(back.v_mps):.6f} m/s, "
          f"w = {float(back.w_radps):.6f} rad/s from the image point alone")


def _controller(name: str | None) -> str | None:
    """The registered prediction model ``--controller`` names (None: the scenario's)."""
    from flatvpc.control.predictors import model_names

    if name is not None and name not in model_names():
        raise UserError(f"--controller: unknown model '{name}' (known: {', '.join(model_names())})")
    return name


def _f(x: Any, fmt: str = ".2f") -> str:
    """A number for a summary line; ``n/a`` where it is undefined (None or NaN)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return format(x, fmt)


def _summary(m: dict[str, Any]) -> str:
    """The terminal line of a run; its solve time says which step it is of."""
    from flatvpc.report.provenance import step_label

    v = m["violations"]
    return (f"{m['scenario']} ({m['controller']}): criterion {_f(m['criterion_px'], '.1f')} px, "
            f"after {m['transient_s']:g} s max {_f(m['max_px_after_transient'])} px "
            f"rms {_f(m['rms_px_after_transient'])} px; violations actuator {v['actuator']} "
            f"rate {v['rate']} image {v['image_bounds']} forbidden {v['forbidden']}; "
            f"solve median {_f(m['solve_ms']['median'], '.3f')} ms"
            f"{step_label(m.get('provenance', {}).get('step'))}")


def _warn_slow(m: dict[str, Any]) -> None:
    """A controller slower than its period cannot run on a bench: say so."""
    median_ms = m["solve_ms"]["median"]
    if median_ms is not None and math.isfinite(median_ms) and median_ms > 1e3 * m["Te_s"]:
        print(f"flatvpc: warning: {m['scenario']}: the median control step takes {median_ms:.1f} ms, "
              f"longer than the period Te_s = {1e3 * m['Te_s']:g} ms: it cannot run in real time",
              file=sys.stderr)


def _fault(*runs: dict[str, Any]) -> int:
    """Exit code 1, with one line, when a run ended early (the robot left the view)."""
    for m in runs:
        if m.get("ending", "completed") != "completed":
            print(f"flatvpc: fault: {m['scenario']}: {m['error']} (the outputs hold the "
                  f"{m['steps']} steps before)", file=sys.stderr)
            return 1
    return 0


def _check_seed(seed: int | None) -> None:
    if seed is not None and seed < 0:
        raise UserError(f"--seed must be >= 0, got {seed}")


def _run(args: argparse.Namespace, guard: SignalGuard) -> int:
    from flatvpc.report.atomic import atomic_dir, check_out
    from flatvpc.report.outputs import report, run_scenario

    _check_seed(args.seed)
    if args.video or args.gif:
        import cv2  # noqa: F401  the realtime extra (it draws the frames), before anything runs
    if args.video:
        import av  # noqa: F401  the realtime extra (it encodes the MP4), before anything runs
    if args.mcap or args.live:
        import foxglove  # noqa: F401  the viewer extra, before anything runs
    check_mcap_profile(args.mcap_profile, args.mcap)
    if args.mcap and args.mcap_profile == "ros2":
        import rosbags  # noqa: F401  the viewer extra too, before anything runs
    if not 0 <= args.live_port <= 65535:
        raise UserError(f"--live-port must be in [0, 65535], got {args.live_port}")
    scenario, text = load_scenario(args.scenario, args.max_steps)
    _check_video_sizes(args, scenario)
    inputs = scenario_inputs(args.scenario, scenario)
    controller = _controller(args.controller)
    out = check_out(args.out if args.out is not None else default_out(
        RUNS_ROOT, (scenario.spec.name, controller or scenario.config.model.name)),
        args.overwrite, inputs=inputs)
    live = None
    if args.live:  # the port bound before anything is simulated: a busy one is said first
        from flatvpc.report.mcap_log import start_live

        live = start_live(args.live_port)
    try:
        with atomic_dir(out, args.overwrite, guard, inputs) as tmp:
            sc, log = run_scenario(scenario, controller, args.seed, progress=not args.quiet)
            m = report(sc, log, tmp, pdf=args.pdf, seed=args.seed, scenario_text=text)
            videos, failures = _recordings(args, sc, log, tmp)
        print(_summary(m))
        _warn_slow(m)
        print(f"wrote {out}/metrics.json, log.csv and figures" + "".join(f", {v}" for v in videos))
        for line in failures:  # the run's outputs are whole: a fault, exit 1
            print(f"flatvpc: fault: {line}", file=sys.stderr)
        code = _fault(m) or (1 if failures else 0)
        if live is not None:
            return _replay(log, sc, live, out, guard, args.live_loop) or code
        return code
    finally:
        if live is not None:
            from flatvpc.report.mcap_log import stop_live_server

            stop_live_server(live[1], lambda: guard.first is not None)


def _check_video_sizes(args: argparse.Namespace, scenario: Scenario) -> None:
    """``--video`` and ``--gif`` frames that could not be drawn or held (a huge camera, a
    GIF of a long run) are refused before anything runs, in one line naming the option."""
    from flatvpc.report import video

    size = video.canvas_size(scenario.true_camera)
    for flag, option in ((args.video, "--video"), (args.gif, "--gif")):
        if flag:
            video.check_frame_size(size, option)
    if args.gif:
        video.check_gif_length(scenario.steps, size)


def _replay(log: ClosedLoopLog, sc: Scenario, live: Any, out: Path, guard: SignalGuard,
            loop: bool) -> int | None:
    """``--live``: the written run replayed at real time once a viewer subscribes (in a loop
    with ``--live-loop``); a signal there ends it (its exit code) and says that the folder
    is whole."""
    from flatvpc.report.mcap_log import serve_run

    again = ", in a loop until Ctrl-C" if loop else ""
    try:
        serve_run(log, live, lambda address: print(
            f"live view: {address} (the Foxglove app: open a connection, Foxglove WebSocket); "
            f"waiting for a viewer (Ctrl-C ends the wait), then replaying the run at real "
            f"time, {log.t_s[-1] + sc.config.Te_s:g} s{again}", flush=True),
            camera=sc.true_camera, loop=loop)
    except BaseException as exc:
        it = interruption(exc)
        if it is None:
            raise
        guard.hold()
        guard.record(exc)
        print(f"flatvpc: interrupted by {it.name} during the live view; {out} was written "
              "whole", file=sys.stderr)
        return it.exit_code
    return None


def _recordings(args: argparse.Namespace, scenario: Scenario, log: ClosedLoopLog,
                out: Path) -> tuple[list[str], list[str]]:
    """``--video`` (MP4), ``--gif`` of the run's image plane (a frame per step) and
    ``--mcap``, each written and read back: the names written, and a line for each that
    could not be (its file removed; the run's other outputs are kept)."""
    from flatvpc.report import video
    from flatvpc.report.readback import record

    title = f"{scenario.spec.name} ({scenario.config.model.name})"
    fps = 1.0 / scenario.config.Te_s
    def image_plane(writer: Callable[..., int]) -> Callable[[Path], object]:
        return lambda path: writer(path, video.frames(log, scenario.true_camera,
                                                      scenario.forbidden, title), fps)

    jobs: list[tuple[str, str, Callable[[Path], object]]] = []
    if args.video:
        jobs.append(("--video", "video.mp4", image_plane(video.write_mp4)))
    if args.gif:
        jobs.append(("--gif", "video.gif", image_plane(video.write_gif)))
    if args.mcap:
        from flatvpc.report.mcap_log import write_run_mcap

        jobs.append(("--mcap", "run.mcap", lambda path: write_run_mcap(
            path, log, camera=scenario.true_camera, profile=args.mcap_profile)))
    written, failures = [], []
    for option, name, job in jobs:
        failure = record(option, out / name, partial(job, out / name))
        if failure is None:
            written.append(name)
        else:
            failures.append(failure)
    return written, failures


def _scenarios(_: argparse.Namespace, guard: SignalGuard) -> int:
    from flatvpc.sim.scenario import shipped

    for name, line in shipped().items():
        print(f"{name:14s} {line}")
    return 0


def _scenario_show(args: argparse.Namespace, guard: SignalGuard) -> int:
    from flatvpc.sim.scenario import shipped_text

    print(shipped_text(args.name), end="")
    return 0


def _table1(args: argparse.Namespace, guard: SignalGuard) -> int:
    from flatvpc.report.atomic import atomic_dir, check_out
    from flatvpc.report.outputs import table1, table1_markdown, table1_step

    out = check_out(args.out if args.out is not None else default_out(TABLE1_ROOT, ()),
                    args.overwrite)
    with atomic_dir(out, args.overwrite, guard) as tmp:
        rows = table1(tmp, progress=not args.quiet)
    print_table(table1_markdown(rows), "Table 1" + table1_step(rows))
    print(f"wrote {out}/table1.md, table1.json and table1.png")
    return 0


def _demo(args: argparse.Namespace, guard: SignalGuard) -> int:
    from flatvpc.report.atomic import atomic_dir, check_out
    from flatvpc.report.outputs import progress_bar, report, run_scenario
    from flatvpc.sim.scenario import load, shipped_text

    out = check_out(args.out, args.overwrite)
    _print_model_demo()
    summaries = []
    names = ("exp1", "exp2", "exp3")
    with atomic_dir(out, args.overwrite, guard) as tmp, \
            progress_bar(len(names), "demo: experiments and their reports",
                         not args.quiet) as done:
        for i, name in enumerate(names):
            sc, log = run_scenario(load(name), progress=False)
            m = report(sc, log, tmp / name, pdf=args.pdf, scenario_text=shipped_text(name))
            summaries.append((name, m))
            done(i)
    for name, m in summaries:
        print(_summary(m))
        _warn_slow(m)
        print(f"  figures: {out / name}/image_plane.png, pixel_error.png, commands.png, "
              "cost.png, floor_path.png, solve_time.png")
    return _fault(*(m for _, m in summaries))


def _bench(args: argparse.Namespace, guard: SignalGuard) -> int:
    """Per-step solve times of NL-MPC, Flat-MPC and the tanh variant (a benchmark); with
    ``--against casadi``, beside CasADi's."""
    from flatvpc.report import bench
    from flatvpc.report.atomic import check_out_file

    if args.steps < 10:
        raise UserError(f"--steps must be >= 10, got {args.steps}")
    if args.repeats < 1:
        raise UserError(f"--repeats must be >= 1, got {args.repeats}")
    if args.steps * args.repeats > 10**6:
        raise UserError(f"--steps x --repeats must be <= 1000000, got {args.steps * args.repeats}")
    if args.against == "casadi":
        return _bench_against_casadi(args)
    path = None if args.json is None else check_out_file(args.json, args.overwrite, "--json")
    _compile_step()  # a benchmark times the compiled step: never the fallback meanwhile
    from flatvpc.report.outputs import progress_bar

    before = bench.cpu_times()
    runs = args.repeats * bench.row_count(not args.no_reference)
    if not args.no_reference:  # expected, not a fault: a note (-v), not a warning every time
        logging.getLogger("flatvpc.bench").info(bench.REFERENCE_NOTE)
    with progress_bar(runs, "bench", not args.quiet) as on_run:
        rows = bench.run_bench(steps=args.steps, reference_solver=not args.no_reference,
                               repeats=args.repeats, on_run=on_run)
    steal = bench.steal_share(before, bench.cpu_times())
    print_table(bench.table(rows), "bench: time per control step")
    print(f"machine: {bench.describe_run(steal)}")
    if path is not None:
        bench.write_json(rows, path, steal)
        print(f"wrote {path}")
    return 0


def _compile_step(force: bool = False, done_line: bool = True) -> Readiness | None:
    """Compile (a cold cache: once per machine, said before and timed) or load the compiled
    control step in the foreground (``force``: afresh, the cache emptied first); None, after
    the fallback's one line, when it cannot be used."""
    from flatvpc.control.compiled import compile_foreground, notice

    try:
        return compile_foreground(force=force, done_line=done_line)
    except RuntimeError as exc:
        notice(f"{exc}; running the pure-Python step")
        return None


def _compile(args: argparse.Namespace, guard: SignalGuard) -> int:
    """Compile the control step into numba's cache now (else the first controller built
    on this machine starts it in the background); an unreadable cache is repaired, and
    ``--force`` compiles afresh."""
    try:
        ready = _compile_step(force=args.force, done_line=False)
    except BaseException as exc:  # a signal: say what became of the cache, not of outputs
        it = interruption(exc)
        if it is None:
            raise
        print(f"flatvpc: interrupted by {it.name}: numba's cache of the control step is "
              "incomplete; 'flatvpc compile' finishes it (a run meanwhile uses the "
              "pure-Python step and compiles it in the background)", file=sys.stderr)
        return it.exit_code
    if ready is None:
        return 2
    how = "compiled" if ready.compiled else "loaded from its cache"
    print(f"the compiled control step is ready: {how} in {ready.seconds:.1f} s ({ready.folder})")
    return 0


def _bench_against_casadi(args: argparse.Namespace) -> int:
    """flatvpc's controller beside our CasADi statement of the same step (the bench extra)."""
    from flatvpc.report import bench, bench_casadi
    from flatvpc.report.atomic import check_out_file
    from flatvpc.report.casadi_reference import casadi_module

    if args.no_reference:
        raise UserError("--no-reference applies to the flatvpc rows only, not with --against casadi")
    casadi_module()  # missing: the one line naming the bench extra, before anything is done
    path = None if args.json is None else check_out_file(args.json, args.overwrite, "--json")
    _compile_step()  # after every check: minutes of compiling never precede a refusal
    before = bench.cpu_times()
    rows = bench_casadi.run_against_casadi(steps=args.steps, repeats=args.repeats)
    steal = bench.steal_share(before, bench.cpu_times())
    print_table(bench_casadi.table(rows), "bench: flatvpc beside CasADi")
    print(f"machine: {bench_casadi.describe_machine()}"
          + ("" if steal is None else f"; CPU steal during the run {steal:.0%}"))
    if path is not None:
        bench_casadi.write_json(rows, path)
        print(f"wrote {path}")
    return 0


def _calibrate_plane(args: argparse.Namespace, guard: SignalGuard) -> int:
    import cv2
    import numpy as np

    from flatvpc.cli_realtime import check_marker_height, check_marker_size, marker_spec
    from flatvpc.realtime.calibration import (
        calibrate_plane,
        check_image_fits_intrinsics,
        read_image,
        read_intrinsics,
        write_plane,
    )
    from flatvpc.report.atomic import atomic_file, check_out_file

    check_marker_size(args.marker_size)
    check_marker_height(args.marker_height)
    out = check_out_file(args.out, args.overwrite, "--out",
                         inputs=(Path(args.image), Path(args.intrinsics)), marked=True)
    image = read_image(args.image)  # its size from the header first; never blocks on a FIFO
    K, dist, width, height = read_intrinsics(args.intrinsics)
    check_image_fits_intrinsics(args.image, image, args.intrinsics, width, height)
    marker_spec(args)  # the dictionary and id checked, each named
    try:
        calib = calibrate_plane(image, K, dist, args.marker_size, args.dictionary,
                                marker_id=args.marker_id, marker_height_m=args.marker_height)
    except ValueError as exc:
        raise UserError(f"{args.image}: {exc}") from None
    with atomic_file(out, "--out") as tmp:
        write_plane(tmp, calib)
    R = cv2.Rodrigues(np.asarray(calib.rvec, float))[0]
    centre = -R.T @ np.asarray(calib.tvec, float).reshape(3)
    print(f"floor pose from marker {args.marker_id}: camera centre {np.round(centre, 4).tolist()} m "
          f"in the floor frame; reprojection error {calib.reprojection_error_px:.3f} px")
    print(f"wrote {out}")
    return 0


def _calibrate_camera(args: argparse.Namespace, guard: SignalGuard) -> int:
    """Intrinsics from images of a chessboard (``cv2.calibrateCamera``) as ROS camera_info
    YAML, with the RMS reprojection error."""
    from flatvpc.realtime.calibration import (
        Board,
        calibrate_camera,
        camera_info_yaml,
        read_image,
    )
    from flatvpc.report.atomic import atomic_file, check_out_file

    try:
        board = Board.parse(args.board)
    except ValueError as exc:
        raise UserError(f"--board: {exc}") from None
    out = check_out_file(args.out, args.overwrite, "--out",
                         inputs=tuple(Path(p) for p in args.images), marked=True)
    # each image's size from its header first (too small, too big); never blocks on a FIFO
    images = [(name, read_image(name)) for name in args.images]
    calib = calibrate_camera(images, board)
    with atomic_file(out, "--out") as tmp:
        tmp.write_text(camera_info_yaml(calib, Path(out).stem))
    fx, fy, cx, cy = calib.K[0, 0], calib.K[1, 1], calib.K[0, 2], calib.K[1, 2]
    print(f"board found in {calib.views_used} of {calib.views} images ({calib.distinct_views} "
          f"distinct orientations); fx {fx:.2f} fy {fy:.2f} "
          f"cx {cx:.2f} cy {cy:.2f} px; RMS reprojection error {calib.rms_px:.3f} px")
    print(f"wrote {out}")
    return 0


class _HelpFormatter(argparse.HelpFormatter):
    """``--help`` that shows each option's default where it has one (not for a flag, nor
    for an option whose default is "none given", nor twice where the text says it), and
    the registered models where the text says ``{models}``: a package's own model is
    listed too, and the registry is only imported when help is shown."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "{models}" in text:
            from flatvpc.control.predictors import model_names

            text = text.replace("{models}", ", ".join(model_names()))
        default = action.default
        shown = (default not in (None, False, argparse.SUPPRESS) and action.option_strings
                 and "default" not in text and not isinstance(action, argparse._VersionAction))
        return f"{text} (default: %(default)s)" if shown else text


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _max_steps(parser: argparse.ArgumentParser) -> None:
    from flatvpc.sim.scenario import MAX_STEPS_DEFAULT

    parser.add_argument("--max-steps", type=int, default=MAX_STEPS_DEFAULT,
                        help=f"refuse runs longer than this many periods (default {MAX_STEPS_DEFAULT})")


def _marker_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dictionary", default="DICT_4X4_50",
                        help="the marker's dictionary as OpenCV names it: any ArUco or AprilTag "
                             "one, e.g. DICT_APRILTAG_36h11 (default DICT_4X4_50)")
    parser.add_argument("--marker-id", type=int, default=0, help="the marker's id in it")


def _overwrite(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing output (an earlier flatvpc output) whole")


def _sim_commands(sub: _Commands) -> None:
    demo = sub.add_parser("demo", help="run Experiments 1-3 and write their reports")
    demo.add_argument("--out", default="flatvpc-demo",
                      help="output folder (the same one every time: again with --overwrite)")
    demo.add_argument("--pdf", action="store_true", help="also write PDF figures")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    _overwrite(demo)
    demo.set_defaults(func=_demo)

    run = sub.add_parser("run", help="simulate a scenario (shipped name or TOML file)")
    run.add_argument("scenario", metavar="SCENARIO_OR_FILE")
    run.add_argument("--controller", metavar="MODEL",
                     help="override the scenario's model: any registered one ({models})")
    run.add_argument("--seed", type=int, help="random seed >= 0 (default: the scenario's)")
    run.add_argument("--out", help="output folder, exactly (default: a new "
                     "./flatvpc-runs/SCENARIO-CONTROLLER-YYYYmmdd-HHMMSS)")
    run.add_argument("--pdf", action="store_true", help="also write PDF figures")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--video", action="store_true",
                     help="also write OUT/video.mp4 of the image plane, a frame per step "
                          "(the realtime extra: OpenCV)")
    run.add_argument("--gif", action="store_true",
                     help="also write OUT/video.gif of it (the realtime extra too)")
    run.add_argument("--mcap", action="store_true",
                     help="also write OUT/run.mcap, which opens in Foxglove (the viewer extra)")
    run.add_argument("--mcap-profile", choices=("foxglove", "ros2"), default="foxglove",
                     help="run.mcap's messages: Foxglove's (JSON, foxglove.*) or ROS 2's in "
                          "CDR, which rosbags and ROS 2 read")
    run.add_argument("--live", action="store_true",
                     help="then serve the run's channels to the Foxglove app on 127.0.0.1 "
                          "(subprotocol foxglove.sdk.v1), replayed at real time once a viewer "
                          "subscribes (the viewer extra)")
    run.add_argument("--live-loop", action="store_true",
                     help="with --live: replay the run again and again until Ctrl-C")
    run.add_argument("--live-port", type=int, default=8765,
                     help="the live view's port (0: any free one)")
    _overwrite(run)
    _max_steps(run)
    run.set_defaults(func=_run)

    lst = sub.add_parser("scenarios", help="list the shipped scenarios")
    lst.set_defaults(func=_scenarios)
    show = sub.add_parser("scenario", help="scenario tools")
    show_sub = show.add_subparsers(dest="action", metavar="ACTION", parser_class=_Parser,
                                   required=True)
    show_one = show_sub.add_parser("show", help="print a shipped scenario")
    show_one.add_argument("name")
    show_one.set_defaults(func=_scenario_show)

    t1 = sub.add_parser("table1", help="reproduce Table 1 (both controllers, three simulations)")
    t1.add_argument("--out", help="output folder, exactly (default: a new "
                    "./flatvpc-table1/YYYYmmdd-HHMMSS)")
    t1.add_argument("--quiet", action="store_true", help="no progress bar")
    _overwrite(t1)
    t1.set_defaults(func=_table1)


def _realtime_command(sub: _Commands) -> None:
    from flatvpc.cli_realtime import realtime

    rt = sub.add_parser("realtime", help="the fixed-rate loop: software-in-the-loop or a real bench")
    rt.add_argument("--sim", metavar="SCENARIO", help="software-in-the-loop on this scenario")
    rt.add_argument("--duration", type=float, help="seconds of loop time")
    rt.add_argument("--speedup", type=float, default=1.0, help="run K times faster than real time")
    rt.add_argument("--te", type=float, help="sample time (s, >= 0.001), default the scenario's / 0.1")
    rt.add_argument("--out", help="output folder, exactly (default: a new "
                    "./flatvpc-realtime/SCENARIO-CONTROLLER-YYYYmmdd-HHMMSS)")
    rt.add_argument("--max-lost-steps", type=int, default=5,
                    help="periods on the internal model after the marker is lost, then stop")
    rt.add_argument("--compensate-delay", action="store_true",
                    help="plan from the instant the command takes effect (measured latency)")
    rt.add_argument("--hide-marker", type=float, nargs=2, metavar=("START_S", "DURATION_S"),
                    help="(--sim) hide the marker over this window")
    rt.add_argument("--drop-link", type=float, nargs=2, metavar=("START_S", "DURATION_S"),
                    help="(--sim) drop the serial link over this window")
    rt.add_argument("--stall-camera", type=float, nargs=2, metavar=("START_S", "DURATION_S"),
                    help="(--sim) the camera sends nothing over this window (its read blocks)")
    rt.add_argument("--stall-limit", type=float, default=1.0, metavar="S",
                    help="seconds without a frame (the robot stopped meanwhile) before the run "
                         "ends as a fault")
    rt.add_argument("--camera", help="camera index, video file or stream URL (real bench)")
    rt.add_argument("--robot", help="serial port of the Khepera II, e.g. /dev/ttyUSB0")
    rt.add_argument("--baudrate", type=int, default=9600)
    rt.add_argument("--intrinsics", help="ROS camera_info or OpenCV YAML")
    rt.add_argument("--plane", help="floor pose YAML from 'flatvpc calibrate-plane'")
    rt.add_argument("--trajectory", help="reference CSV: t, u_px, v_px")
    rt.add_argument("--scenario", metavar="SCENARIO_OR_FILE",
                    help="(real bench) the controller and the reference of a scenario TOML, "
                         "as 'run' reads it ('flatvpc scenario show bench' is a template)")
    rt.add_argument("--controller", metavar="MODEL",
                    help="the bench's model: any registered one ({models}; default flat)")
    rt.add_argument("--marker-size", type=float, default=0.05, help="marker side (m)")
    rt.add_argument("--marker-height", type=float, default=0.03, help="marker above the floor (m)")
    _marker_options(rt)
    rt.add_argument("--theta0-deg", type=float, default=0.0, help="robot heading at the start")
    rt.add_argument("--quiet", action="store_true", help="no live status line")
    rt.add_argument("--video", action="store_true",
                    help="record OUT/video.mp4: the camera frames, annotated")
    rt.add_argument("--mcap", action="store_true",
                    help="record OUT/run.mcap for Foxglove, camera frames included (the "
                         "viewer extra)")
    rt.add_argument("--mcap-profile", choices=("foxglove", "ros2"), default="foxglove",
                    help="run.mcap's messages: Foxglove's (JSON, foxglove.*) or ROS 2's in "
                         "CDR, which rosbags and ROS 2 read")
    rt.add_argument("--live", action="store_true",
                    help="serve the same channels to the Foxglove app on 127.0.0.1 while "
                         "running (the viewer extra)")
    rt.add_argument("--live-port", type=int, default=8765,
                    help="the live view's port (0: any free one)")
    _overwrite(rt)
    _max_steps(rt)
    rt.set_defaults(func=realtime)


def _tool_commands(sub: _Commands) -> None:
    cp = sub.add_parser("calibrate-plane", help="floor pose from an image of an ArUco marker")
    cp.add_argument("image")
    cp.add_argument("--intrinsics", required=True, help="ROS camera_info or OpenCV YAML")
    cp.add_argument("--marker-size", type=float, required=True, help="marker side (m)")
    cp.add_argument("--marker-height", type=float, default=0.0,
                    help="the marker above the floor, lying flat (m; 0: on the floor)")
    _marker_options(cp)
    cp.add_argument("--out", required=True, help="plane YAML to write")
    _overwrite(cp)
    cp.set_defaults(func=_calibrate_plane)
    cc = sub.add_parser("calibrate-camera", help="intrinsics (ROS camera_info YAML) from "
                                                 "images of a chessboard")
    cc.add_argument("images", nargs="+", metavar="IMAGE")
    cc.add_argument("--board", required=True,
                    help="chessboard:COLSxROWS:SQUARE_M, inner corners and square side (m), "
                         "e.g. chessboard:9x6:0.025")
    cc.add_argument("--out", required=True, help="camera_info YAML to write")
    _overwrite(cc)
    cc.set_defaults(func=_calibrate_camera)

    comp = sub.add_parser("compile", help="compile the fast control step now (once per "
                          "machine; cached)")
    comp.add_argument("--force", action="store_true",
                      help="empty numba's cache of the step first and compile it afresh")
    comp.set_defaults(func=_compile)
    bench = sub.add_parser("bench", help="time the controllers per step (Table 1 and beyond)")
    bench.add_argument("--json", metavar="PATH", help="also write the rows as JSON")
    bench.add_argument("--steps", type=int, default=300, help="closed-loop samples per row")
    bench.add_argument("--no-reference", action="store_true", help="skip the SLSQP rows")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.add_argument("--repeats", type=int, default=3,
                       help="interleaved repetitions pooled into the time statistics")
    bench.add_argument("--against", choices=["casadi"],
                       help="time flatvpc beside our CasADi statement of the same step "
                            "(sqpmethod over qpOASES and DAQP; the bench extra)")
    _overwrite(bench)
    bench.set_defaults(func=_bench)


def _campaign(args: argparse.Namespace, guard: SignalGuard) -> int:
    from flatvpc.report.campaign.command import campaign_command

    return campaign_command(args, guard)


def _campaign_command(sub: _Commands) -> None:
    cp = sub.add_parser("campaign", help="many runs of a scenario (Monte-Carlo draws, grids) on a "
                        "process pool or a Dask cluster; results.parquet and a summary")
    cp.add_argument("campaign", metavar="CAMPAIGN_OR_FILE",
                    help="a shipped campaign (calibration-robustness) or a campaign TOML file")
    cp.add_argument("--out", help="output folder (default ./flatvpc-campaigns/NAME); the same "
                    "command again resumes it, running again the runs that failed; one "
                    "command at a time per folder")
    cp.add_argument("--workers", type=int, help="worker processes (default: every core; 0: in "
                    "this process); with --dask local, the local cluster's workers")
    cp.add_argument("--dask", metavar="ADDRESS|local", help="run on the Dask scheduler at ADDRESS, "
                    "or on a local Dask cluster (the cluster extra)")
    cp.add_argument("--samples", type=int, help="Monte-Carlo draws (default: the campaign's)")
    cp.add_argument("--quiet", action="store_true", help="no progress bar")
    _overwrite(cp)
    cp.set_defaults(func=_campaign)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="flatvpc",
                     description="Visual predictive control of a mobile robot seen by a fixed camera.")
    parser.add_argument("--version", action="version", version=f"flatvpc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="tell more: notes and debug lines (-vv: every library's too)")
    parser.add_argument("-q", "--quiet", dest="quiet_all", action="store_true",
                        help="errors only, no progress bar")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    _sim_commands(sub)
    _realtime_command(sub)
    _tool_commands(sub)
    _campaign_command(sub)
    for command in sub.choices.values():  # also after the command: flatvpc run exp1 -v
        command.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                             help="tell more: notes and debug lines (-vv: every library's too)")
    return parser


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= MESSAGE_CHARS else text[:MESSAGE_CHARS] + " ..."


def _is_fault(exc: BaseException) -> bool:
    """Whether ``exc`` is the outputs' full disk (``DiskFullError``), without importing the
    output helpers for every other error."""
    atomic = sys.modules.get("flatvpc.report.atomic")
    return atomic is not None and isinstance(exc, atomic.DiskFullError)


class _WatchedStdout:
    """``sys.stdout``, recording the ``OSError`` of its writes: a write error names no
    file, so this is how a full standard output (``> /dev/full``) is told from another."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.failed: OSError | None = None

    def write(self, text: str) -> int:
        try:
            return self.stream.write(text)
        except OSError as exc:
            self.failed = exc
            raise

    def flush(self) -> None:
        try:
            self.stream.flush()
        except OSError as exc:
            self.failed = exc
            raise

    def __getattr__(self, name: str) -> Any:
        return getattr(self.stream, name)


@contextlib.contextmanager
def _watched_stdout() -> Iterator[_WatchedStdout]:
    """``sys.stdout`` watched (``_WatchedStdout``) while ``main`` runs, put back after."""
    watch = _WatchedStdout(sys.stdout)
    sys.stdout = cast(TextIO, watch)
    try:
        yield watch
    finally:
        if sys.stdout is cast(TextIO, watch):
            sys.stdout = watch.stream


def _quiet_stdout() -> None:
    """Standard output to /dev/null, so that the exit's flush of what it could not write
    is quiet (a closed pipe, a full disk)."""
    with contextlib.suppress(OSError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _flush_stdout() -> None:
    """Flush stdout inside ``main``, so that a full one is the one line of ``_failure``
    (not the exit's traceback); a closed pipe (``| head``) is left to ``entry``, as before."""
    with contextlib.suppress(BrokenPipeError):
        sys.stdout.flush()


def _check_environment() -> None:
    """``FLATVPC_COMPILED`` of an unknown value is refused before the command runs: the
    step's modules take any value but the off ones as on, so a typo would go unnoticed."""
    if "FLATVPC_COMPILED" in os.environ:
        from flatvpc.control.compiled import compiled_setting_problem

        problem = compiled_setting_problem()
        if problem is not None:
            raise UserError(problem)


def _failure(exc: BaseException, stdout_error: BaseException | None = None) -> int:
    """One line and the exit code for whatever ended a command early (``stdout_error``:
    the error of a write to standard output, if any)."""
    if isinstance(exc, BrokenPipeError):  # the reader of stdout went away (`| head`): quietly
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    it = interruption(exc)
    if it is not None:
        print(f"flatvpc: interrupted by {it.name}: stopped before the outputs were complete, "
              "nothing was written", file=sys.stderr)
        return it.exit_code
    if isinstance(exc, ModuleNotFoundError) and (exc.name or "").split(".")[0] in EXTRAS:
        extra = EXTRAS[(exc.name or "").split(".")[0]]
        print(f'flatvpc: error: this command needs the {extra} extra: pip install "flatvpc[{extra}]"',
              file=sys.stderr)
        return 2
    if _is_fault(exc):  # a full disk, the output folder named: a fault
        print(f"flatvpc: fault: {_one_line(exc)}", file=sys.stderr)
        return 1
    if isinstance(exc, OSError) and exc is stdout_error:
        _quiet_stdout()
        print(f"flatvpc: fault: cannot write to standard output ({exc.strerror or exc})",
              file=sys.stderr)
        return 1
    if isinstance(exc, UserError | ValueError | OSError):
        print(f"flatvpc: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    if isinstance(exc, MemoryError):
        print("flatvpc: error: out of memory", file=sys.stderr)
        return 1
    if isinstance(exc, Exception):
        print(f"flatvpc: internal error: {type(exc).__name__}: {_one_line(exc)} "
              "(FLATVPC_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1
    raise exc  # SystemExit and the like keep their meaning


def _dispatch(argv: Sequence[str] | None, guard: SignalGuard) -> int:
    from flatvpc.cli_logging import configured

    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 0
    if getattr(args, "max_steps", 1) < 1:
        raise UserError(f"--max-steps must be >= 1, got {args.max_steps}")
    quiet = args.quiet_all or bool(getattr(args, "quiet", False))
    if hasattr(args, "quiet"):
        args.quiet = quiet  # flatvpc -q run ...: no progress bar either
    _check_environment()
    with configured(args.verbose, quiet):
        code = int(args.func(args, guard))
    _flush_stdout()
    first = guard.first
    if first is not None and code == 0:  # a signal during the shutdown
        print(f"flatvpc: interrupted by {first.name} after the outputs were complete",
              file=sys.stderr)
        return first.exit_code
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (2 for a user error)."""
    # OpenCV prints its own [ WARN ] lines (a camera that cannot be opened) before our error
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    with SignalGuard() as guard, warnings.catch_warnings(), _watched_stdout() as stdout:
        # numpy's overflow notes are noise on a terminal: bad values are refused by the
        # checks, and non-finite results are reported as such
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            return _dispatch(argv, guard)
        except SystemExit:
            raise
        except BaseException as exc:
            guard.hold()  # a second signal must not break the clean-up
            guard.record(exc)
            if os.environ.get("FLATVPC_DEBUG") and interruption(exc) is None:
                raise
            return _failure(exc, stdout.failed)


class _Epilogue:
    """The terminating signals outside ``main``'s guard: the instant its handlers are put
    back, the end of ``entry`` and the interpreter's exit (half a second after ``table1``).

    A clean ending (0) interrupted there exits ``128 + the signal's number``, with the line
    ``_dispatch`` prints for a signal during the shutdown (the outputs are complete), as
    the exit codes are documented; an ending that already has another code keeps it, so
    that a late second Ctrl-C cannot turn it into a traceback or another code."""

    def __init__(self) -> None:
        self.code: int | None = None  # main's, once it returned
        self.first: int | None = None

    def install(self) -> None:
        for sig in TERMINATING:
            with contextlib.suppress(ValueError, OSError):
                signal.signal(sig, self._handler)

    @staticmethod
    def _say(signum: int) -> None:
        """The one line, written to the descriptor (a handler may interrupt a print)."""
        line = (f"flatvpc: interrupted by {signal.Signals(signum).name} after the outputs "
                "were complete\n")
        with contextlib.suppress(OSError, ValueError):
            os.write(sys.stderr.fileno(), line.encode())

    def _handler(self, signum: int, _frame: object) -> None:
        if self.first is None:
            self.first = signum
        if self.code == 0:  # after main ended cleanly: end now with the signal's code
            for sig in TERMINATING:
                with contextlib.suppress(ValueError, OSError):
                    signal.signal(sig, signal.SIG_IGN)
            self._say(signum)
            with contextlib.suppress(Exception):
                sys.stdout.flush()
            os._exit(128 + signum)
        # before main's guard, or main's code already says how it ended: recorded only

    def finish(self, code: int) -> int:
        """The exit code of ``main``'s ``code`` and the signals recorded meanwhile; then a
        clean ending keeps the handler (the interpreter's exit puts the default back, which
        ends with the signal), any other ignores the signals (its code stays)."""
        if self.first is not None and code == 0:
            self._say(self.first)
            code = 128 + self.first
        self.code = code
        if code != 0:
            for sig in TERMINATING:
                with contextlib.suppress(ValueError, OSError):
                    signal.signal(sig, signal.SIG_IGN)
        return code


def entry() -> None:
    """The console script: ``main`` between the handlers of ``_Epilogue``, so that a signal
    in the instant after ``main``'s own guard, or while the interpreter exits, gives the
    documented exit code rather than a traceback or a 0."""
    epilogue = _Epilogue()
    epilogue.install()
    code = epilogue.finish(main())
    with contextlib.suppress(BrokenPipeError, ValueError):
        sys.stdout.flush()
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
