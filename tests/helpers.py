"""Helpers shared by several test modules: calls that may block on a FIFO, and the
argument-contract test body."""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

JOIN_S = 5.0


def finishes(call: Callable[[], Any], fifo: Path | None = None, join_s: float = JOIN_S) -> Any:
    """Run ``call`` in a thread that must end within ``join_s`` s; return what it raised or
    returned. A call stuck in ``open()`` on ``fifo`` is released (a writer opens and closes
    the FIFO, or a reader for a writer) before the test fails, so the run never hangs."""
    result: list[Any] = []

    def target() -> None:
        try:
            result.append(call())
        except BaseException as exc:  # handed to the test
            result.append(exc)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(join_s)
    hung = thread.is_alive()
    if hung and fifo is not None:
        for flags in (os.O_WRONLY | os.O_NONBLOCK, os.O_RDONLY | os.O_NONBLOCK):
            with contextlib.suppress(OSError):
                os.close(os.open(fifo, flags))
        thread.join(join_s)
    assert not hung, f"the call did not return within {join_s} s (blocked in open()?)"
    return result[0]


def assert_bad_argument(func: Callable[..., Any], good: dict[str, Any], bad: dict[str, Any],
                        error: type[BaseException], name: str) -> None:
    """``func(**good)`` with ``bad`` merged in raises ``error`` whose message names ``name``."""
    with pytest.raises(Exception) as exc:
        func(**(good | bad))
    assert isinstance(exc.value, error), repr(exc.value)
    assert name in str(exc.value), str(exc.value)


def contract_tests(targets: dict[str, tuple[Callable[..., Any], dict[str, Any]]],
                   cases: list[tuple[str, dict[str, Any], type[BaseException], str]]
                   ) -> tuple[Callable[..., None], Callable[..., None]]:
    """The two argument-contract tests of a module, over its table: every target accepts its
    good arguments, and each bad case raises the right error naming the parameter. Bind
    them to module names starting with ``test_``."""

    @pytest.mark.parametrize("target", sorted(targets))
    def good(target: str) -> None:
        func, kwargs = targets[target]
        func(**kwargs)

    @pytest.mark.parametrize(("target", "bad", "error", "name"), cases,
                             ids=[f"{t}-{next(iter(b))}-{i}" for i, (t, b, _, _) in enumerate(cases)])
    def bad(target: str, bad: dict[str, Any], error: type[BaseException], name: str) -> None:
        func, kwargs = targets[target]
        assert_bad_argument(func, kwargs, bad, error, name)

    return good, bad


def assert_needs_extra(module: str, extra: str, args: list[str], cwd: Path) -> None:
    """``flatvpc ARGS`` in a process where ``module`` cannot be imported (as on a machine
    without the extra): exactly one line naming ``extra``, exit 2, nothing written."""
    import subprocess
    import sys

    code = (f"import sys; sys.modules[{module!r}] = None\n"
            "from flatvpc.cli import main\n"
            f"sys.exit(main({args!r}))\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    assert res.stderr.splitlines() == [
        f'flatvpc: error: this command needs the {extra} extra: pip install "flatvpc[{extra}]"']
    assert list(cwd.iterdir()) == []


def wait_for_signal_handler(pid: int, sig: int, timeout_s: float = 60.0) -> None:
    """Block until process ``pid`` catches ``sig`` (its bit in /proc/PID/status's SigCgt):
    the observable state "its handler is installed", instead of a sleep that a loaded
    machine can outrun."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(FileNotFoundError, ProcessLookupError):
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("SigCgt:") and int(line.split()[1], 16) >> (sig - 1) & 1:
                    return
        time.sleep(0.005)
    raise AssertionError(f"process {pid} never caught signal {sig}")
