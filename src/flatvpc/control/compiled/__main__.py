"""``python -m flatvpc.control.compiled [--lock PATH]``: compile the control step into
numba's cache (the background compilation a controller starts; ``--lock``: the lock file
to remove when done)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from flatvpc.control.compiled import compile_now


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m flatvpc.control.compiled")
    parser.add_argument("--lock", type=Path, help="lock file to remove when done")
    args = parser.parse_args()
    try:
        print(f"compiled the control step in {compile_now():.1f} s")
        return 0
    except RuntimeError as exc:
        print(exc, file=sys.stderr)
        if args.lock is not None:  # controllers then say why instead of starting it again
            args.lock.with_suffix(".failed").write_text(str(exc))
        return 2
    finally:
        if args.lock is not None:
            args.lock.unlink(missing_ok=True)


if __name__ == "__main__":
    sys.exit(main())
