"""``python -m flatvpc.control.compiled [--lock PATH]``: compile the control step into
numba's cache (the compilation a controller starts in the background, and the one
``compile_foreground`` waits for; ``--lock``: the lock file to remove when done).

A terminating signal ends it at once with ``128 + its number``, the lock removed and no
failure recorded: numba interrupted by a Python exception may swallow it ("Exception
ignored") and then fail on its half-built state, which was taken for a failure to compile
(the ``.failed`` marker, after which no controller tried again). numba writes each cache
file under a temporary name and renames it, so nothing half-written is left.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
from pathlib import Path
from types import FrameType

from flatvpc.control.compiled import compile_now
from flatvpc.realtime.signals import TERMINATING


def _end_on_signals(lock: Path | None) -> None:
    """Each terminating signal: ``lock`` removed, exit ``128 + its number`` (``os._exit``,
    from the handler: no exception goes through numba's code)."""
    def handler(signum: int, _frame: FrameType | None) -> None:
        if lock is not None:
            with contextlib.suppress(OSError):
                os.unlink(lock)
        os._exit(128 + signum)

    for sig in TERMINATING:
        with contextlib.suppress(ValueError, OSError):
            signal.signal(sig, handler)


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m flatvpc.control.compiled")
    parser.add_argument("--lock", type=Path, help="lock file to remove when done")
    args = parser.parse_args()
    _end_on_signals(args.lock)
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
