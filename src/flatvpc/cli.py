"""Command-line interface: ``flatvpc --help``.

User errors (a bad scenario, a bad option) print one line ``flatvpc: error: ...`` and exit
with code 2; no traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from flatvpc import __version__


class UserError(Exception):
    """A mistake in what the user asked for: reported in one line, exit code 2."""


def _print_model_demo() -> None:
    """The image of a robot path under a tilted, rolled camera, and a flatness check."""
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


def _controller(name: str | None):
    from flatvpc.control.config import PredictionModel

    return None if name is None else PredictionModel(name)


def _summary(m: dict) -> str:
    v = m["violations"]
    return (f"{m['scenario']} ({m['controller']}): criterion {m['criterion_px']:.1f} px, "
            f"after {m['transient_s']:g} s max {m['max_px_after_transient']:.2f} px "
            f"rms {m['rms_px_after_transient']:.2f} px; violations actuator {v['actuator']} "
            f"rate {v['rate']} image {v['image_bounds']} forbidden {v['forbidden']}; "
            f"solve median {m['solve_ms']['median']:.3f} ms")


def _run(args: argparse.Namespace) -> int:
    from flatvpc.report.outputs import report, run_scenario
    from flatvpc.sim.scenario import load

    scenario = load(args.scenario)
    out = Path(args.out) if args.out else Path("flatvpc-runs") / scenario.spec.name
    sc, log = run_scenario(scenario, _controller(args.controller), args.seed,
                           progress=not args.quiet)
    m = report(sc, log, out, pdf=args.pdf)
    print(_summary(m))
    print(f"wrote {out}/metrics.json, log.csv and figures")
    return 0


def _scenarios(_: argparse.Namespace) -> int:
    from flatvpc.sim.scenario import shipped

    for name, line in shipped().items():
        print(f"{name:14s} {line}")
    return 0


def _scenario_show(args: argparse.Namespace) -> int:
    from flatvpc.sim.scenario import shipped_text

    print(shipped_text(args.name), end="")
    return 0


def _table1(args: argparse.Namespace) -> int:
    from flatvpc.report.outputs import table1, table1_markdown

    out = Path(args.out)
    rows = table1(out, progress=not args.quiet)
    print(table1_markdown(rows))
    print(f"wrote {out}/table1.md and table1.json")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from flatvpc.report.outputs import report, run_scenario
    from flatvpc.sim.scenario import load

    _print_model_demo()
    out = Path(args.out)
    for name in ("exp1", "exp2", "exp3"):
        sc, log = run_scenario(load(name), progress=not args.quiet)
        m = report(sc, log, out / name, pdf=args.pdf)
        print(_summary(m))
        print(f"  figures: {out / name}/image_plane.png, pixel_error.png, commands.png, "
              "cost.png, floor_path.png")
    return 0


def _bench(args: argparse.Namespace) -> int:
    """Per-step solve times of NL-MPC, Flat-MPC and the tanh variant (a benchmark)."""
    from flatvpc.report import bench

    if args.steps < 10:
        raise UserError(f"--steps must be >= 10, got {args.steps}")
    if args.repeats < 1:
        raise UserError(f"--repeats must be >= 1, got {args.repeats}")
    rows = bench.run_bench(steps=args.steps, reference_solver=not args.no_reference,
                           repeats=args.repeats)
    print(bench.table(rows))
    print(f"machine: {bench.machine()}")
    if args.json:
        bench.write_json(rows, Path(args.json))
        print(f"wrote {args.json}")
    return 0


def _write_realtime_metrics(result, out: Path, extra: dict) -> dict:
    import json

    from flatvpc.realtime.loop import loop_metrics

    m = {**extra, **loop_metrics(result, extra.get("transient_s", 2.0))}
    (out / "metrics.json").write_text(json.dumps(m, indent=2, default=str) + "\n")
    return m


def _realtime_summary(m: dict) -> str:
    track = (f"; tracking after {m['transient_s']:g} s max {m['max_px_after_transient']:.2f} px"
             if "max_px_after_transient" in m else "")
    return (f"{m['ending']}: {m['steps']} periods, latency median {m['latency_ms']['median']:.2f} ms "
            f"p99 {m['latency_ms']['p99']:.2f} ms max {m['latency_ms']['max']:.2f} ms, jitter p99 "
            f"{m['jitter_ms']['p99']:.2f} ms, overruns {m['overruns']}, lost frames "
            f"{m['lost_frames']}, safe stops {m['safe_stops']}{track}")


def _realtime(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.sim:
        from flatvpc.realtime.rig import Faults, run_sil
        from flatvpc.sim.scenario import load

        scenario = load(args.sim)
        for name in ("hide_marker", "drop_link"):
            window = getattr(args, name)
            if window is not None and not (window[0] >= 0 and window[1] > 0):
                raise UserError(f"--{name.replace('_', '-')} needs START_S >= 0 and DURATION_S > 0, "
                                f"got {window[0]:g} {window[1]:g}")
        faults = Faults(
            hide_marker=None if args.hide_marker is None else tuple(args.hide_marker),
            drop_link=None if args.drop_link is None else tuple(args.drop_link))
        duration = args.duration if args.duration is not None else scenario.spec.duration_s
        result = run_sil(scenario, out / "log.csv", duration, args.speedup, args.te, faults,
                         args.max_lost_steps, compensate_delay=args.compensate_delay)
        extra = {"scenario": scenario.spec.name, "controller": scenario.config.model.value,
                 "Te_s": args.te or scenario.config.Te_s, "speedup": args.speedup,
                 "transient_s": scenario.spec.transient_s}
    else:
        result, extra = _realtime_bench(args, out)
    m = _write_realtime_metrics(result, out, extra)
    print(_realtime_summary(m))
    if result.error:
        print(f"flatvpc: {result.ending.value}: {result.error}", file=sys.stderr)
    print(f"wrote {out}/log.csv and metrics.json")
    return result.exit_code


def _realtime_bench(args: argparse.Namespace, out: Path):
    """The loop on a real bench: camera, Khepera on a serial port, calibration files."""
    from flatvpc.control.config import ImageBounds, PredictionModel, VPCConfig
    from flatvpc.control.vpc import VisualPredictiveController
    from flatvpc.realtime.calibration import camera_from_files, read_intrinsics
    from flatvpc.realtime.drivers import KheperaDriver, SerialSettings
    from flatvpc.realtime.loop import LoopConfig, RealtimeLoop
    from flatvpc.realtime.vision import ArucoDetector, MarkerSpec, VideoSource
    from flatvpc.sim.references import from_csv

    missing = [name for name in ("camera", "robot", "intrinsics", "plane", "trajectory")
               if getattr(args, name) is None]
    if missing:
        raise UserError("a real bench needs --" + ", --".join(missing) + " (or use --sim SCENARIO)")
    camera = camera_from_files(args.intrinsics, args.plane)
    K, dist, _, _ = read_intrinsics(args.intrinsics)
    marker = MarkerSpec(size_m=args.marker_size, height_m=args.marker_height)
    detector = ArucoDetector(K, dist, marker, floor=camera)
    reference = from_csv(args.trajectory)
    te = args.te or 0.1
    config = VPCConfig(Np=10, Nc=1, Te_s=te, model=PredictionModel(args.controller or "flat"),
                       image_bounds=ImageBounds.image(camera.intrinsics.width_px,
                                                      camera.intrinsics.height_px))
    loop_config = LoopConfig(Te_s=te, duration_s=(args.duration if args.duration is not None
                                                  else reference.duration_s),
                             max_lost_steps=args.max_lost_steps,
                             compensate_delay=args.compensate_delay)
    source = VideoSource(int(args.camera) if str(args.camera).isdigit() else args.camera)
    driver = None
    try:
        # the internal model starts where the marker is first seen, with the given heading
        first = None
        for _ in range(50):
            frame = source.grab()
            det = detector.detect(frame.image) if frame is not None else None
            if det is not None and det.found:
                first = det.uv_px
                break
        if first is None:
            raise UserError("the marker was not seen in the first 50 frames")
        xy = camera.back_project(first)
        controller = VisualPredictiveController(config, camera,
                                                [xy[0], xy[1], np.deg2rad(args.theta0_deg)])
        try:
            driver = KheperaDriver(SerialSettings(port=args.robot, baudrate=args.baudrate))
        except RuntimeError as exc:  # DriverError: the port cannot be opened
            raise UserError(str(exc)) from None
        result = RealtimeLoop(controller, source, detector, driver, reference, loop_config,
                              out / "log.csv").run()
    finally:
        if driver is not None:
            driver.close()
        source.close()
    return result, {"scenario": "bench", "controller": config.model.value, "Te_s": te,
                    "transient_s": 2.0}


def _calibrate_plane(args: argparse.Namespace) -> int:
    import cv2

    from flatvpc.realtime.calibration import calibrate_plane, read_intrinsics, write_plane

    image = cv2.imread(args.image)
    if image is None:
        raise UserError(f"cannot read the image {args.image}")
    K, dist, _, _ = read_intrinsics(args.intrinsics)
    calib = calibrate_plane(image, K, dist, args.marker_size, marker_id=args.marker_id)
    write_plane(Path(args.out), calib)
    R = cv2.Rodrigues(np.asarray(calib.rvec, float))[0]
    centre = -R.T @ np.asarray(calib.tvec, float).reshape(3)
    print(f"floor pose from marker {args.marker_id}: camera centre {np.round(centre, 4).tolist()} m "
          f"in the marker frame; reprojection error {calib.reprojection_error_px:.3f} px")
    print(f"wrote {args.out}")
    return 0


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="flatvpc",
                     description="Visual predictive control of a mobile robot seen by a fixed camera.")
    parser.add_argument("--version", action="version", version=f"flatvpc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    demo = sub.add_parser("demo", help="run Experiments 1-3 and write their reports")
    demo.add_argument("--out", default="flatvpc-demo", help="output folder (default ./flatvpc-demo)")
    demo.add_argument("--pdf", action="store_true", help="also write PDF figures")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(func=_demo)

    run = sub.add_parser("run", help="simulate a scenario (shipped name or TOML file)")
    run.add_argument("scenario", metavar="SCENARIO_OR_FILE")
    run.add_argument("--controller", choices=("flat", "nonlinear"), help="override the model")
    run.add_argument("--seed", type=int, help="random seed (default: the scenario's)")
    run.add_argument("--out", help="output folder (default ./flatvpc-runs/NAME)")
    run.add_argument("--pdf", action="store_true", help="also write PDF figures")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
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
    t1.add_argument("--out", default="flatvpc-table1", help="output folder")
    t1.add_argument("--quiet", action="store_true", help="no progress bar")
    t1.set_defaults(func=_table1)

    rt = sub.add_parser("realtime", help="the fixed-rate loop: software-in-the-loop or a real bench")
    rt.add_argument("--sim", metavar="SCENARIO", help="software-in-the-loop on this scenario")
    rt.add_argument("--duration", type=float, help="seconds of loop time")
    rt.add_argument("--speedup", type=float, default=1.0, help="run K times faster than real time")
    rt.add_argument("--te", type=float, help="sample time (s), default the scenario's / 0.1")
    rt.add_argument("--out", default="flatvpc-realtime", help="output folder")
    rt.add_argument("--max-lost-steps", type=int, default=5,
                    help="periods on the internal model after the marker is lost, then stop")
    rt.add_argument("--compensate-delay", action="store_true",
                    help="plan from the instant the command takes effect (measured latency)")
    rt.add_argument("--hide-marker", type=float, nargs=2, metavar=("START_S", "DURATION_S"),
                    help="(--sim) hide the marker over this window")
    rt.add_argument("--drop-link", type=float, nargs=2, metavar=("START_S", "DURATION_S"),
                    help="(--sim) drop the serial link over this window")
    rt.add_argument("--camera", help="camera index, video file or stream URL (real bench)")
    rt.add_argument("--robot", help="serial port of the Khepera II, e.g. /dev/ttyUSB0")
    rt.add_argument("--baudrate", type=int, default=9600)
    rt.add_argument("--intrinsics", help="ROS camera_info or OpenCV YAML")
    rt.add_argument("--plane", help="floor pose YAML from 'flatvpc calibrate-plane'")
    rt.add_argument("--trajectory", help="reference CSV: t, u_px, v_px")
    rt.add_argument("--controller", choices=("flat", "nonlinear"))
    rt.add_argument("--marker-size", type=float, default=0.05, help="marker side (m)")
    rt.add_argument("--marker-height", type=float, default=0.03, help="marker above the floor (m)")
    rt.add_argument("--theta0-deg", type=float, default=0.0, help="robot heading at the start")
    rt.set_defaults(func=_realtime)

    cp = sub.add_parser("calibrate-plane", help="floor pose from an image of an ArUco marker")
    cp.add_argument("image")
    cp.add_argument("--intrinsics", required=True, help="ROS camera_info or OpenCV YAML")
    cp.add_argument("--marker-size", type=float, required=True, help="marker side (m)")
    cp.add_argument("--marker-id", type=int, default=0)
    cp.add_argument("--out", required=True, help="plane YAML to write")
    cp.set_defaults(func=_calibrate_plane)

    bench = sub.add_parser("bench", help="time the controllers per step (Table 1 and beyond)")
    bench.add_argument("--json", metavar="PATH", help="also write the rows as JSON")
    bench.add_argument("--steps", type=int, default=300, help="closed-loop samples per row")
    bench.add_argument("--no-reference", action="store_true", help="skip the SLSQP rows")
    bench.add_argument("--repeats", type=int, default=3,
                       help="interleaved repetitions pooled into the time statistics")
    bench.set_defaults(func=_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (2 for a user error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 0
    try:
        return int(args.func(args))
    except (UserError, ValueError, OSError) as exc:
        print(f"flatvpc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
