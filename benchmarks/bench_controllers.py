"""Per-step solve times of the controllers (the same measurement as ``flatvpc bench``).

Run: ``python benchmarks/bench_controllers.py [--steps N] [--json PATH]``; for whole-process
figures use a public tool, e.g. ``/usr/bin/time -v flatvpc bench``.
"""

from __future__ import annotations

import sys

from flatvpc.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
