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
    rows = bench.run_bench(steps=args.steps, reference_solver=not args.no_reference)
    print(bench.table(rows))
    print(f"machine: {bench.machine()}")
    if args.json:
        bench.write_json(rows, Path(args.json))
        print(f"wrote {args.json}")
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

    bench = sub.add_parser("bench", help="time the controllers per step (Table 1 and beyond)")
    bench.add_argument("--json", metavar="PATH", help="also write the rows as JSON")
    bench.add_argument("--steps", type=int, default=300, help="closed-loop samples per row")
    bench.add_argument("--no-reference", action="store_true", help="skip the SLSQP rows")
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
