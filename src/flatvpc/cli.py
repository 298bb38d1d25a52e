"""Command-line interface: ``flatvpc --help``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

from flatvpc import __version__


class UserError(Exception):
    """A mistake in what the user asked for: reported in one line, exit code 2."""


def _demo(_: argparse.Namespace) -> int:
    """Model demo: the image of a robot driving a circle under a tilted, rolled camera."""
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
    return 0


def _bench(args: argparse.Namespace) -> int:
    """Per-step solve times of NL-MPC, Flat-MPC and the tanh variant (a benchmark)."""
    from pathlib import Path

    from flatvpc.report import bench

    if args.steps < 10:
        raise UserError(f"--steps must be >= 10, got {args.steps}")
    rows = bench.run_bench(steps=args.steps)
    print(bench.table(rows))
    print(f"machine: {bench.machine()}")
    if args.json:
        bench.write_json(rows, Path(args.json))
        print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flatvpc",
        description="Visual predictive control of a mobile robot seen by a fixed camera.",
    )
    parser.add_argument("--version", action="version", version=f"flatvpc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    demo = sub.add_parser("demo", help="run the demonstration")
    demo.set_defaults(func=_demo)
    bench = sub.add_parser("bench", help="time the controllers per step (Table 1 and beyond)")
    bench.add_argument("--json", metavar="PATH", help="also write the rows as JSON")
    bench.add_argument("--steps", type=int, default=300, help="closed-loop samples per row")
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
