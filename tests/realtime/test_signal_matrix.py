"""The signal matrix of ``flatvpc realtime --sim``: each terminating signal, sent to this very
process in each phase of a run (start-up, loop, a camera read that stalls, shutdown), ends
with the emulated Khepera stopped, that stop acknowledged, the metrics written, and exit
code 128 + the signal. Ctrl-Z (SIGTSTP) in each phase: the robot is stopped before the
process would suspend, and the run goes on to complete after SIGCONT (the suspension itself,
SIGSTOP, is replaced by a recorder here: it would suspend the test runner; the real one is
tested end to end in test_watchdog_cli.py).

``python -m tests.realtime.test_signal_matrix`` prints the matrix as a table."""

from __future__ import annotations

import json
import os
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

import flatvpc.realtime.rig as rig
import flatvpc.report.atomic as atomic
from flatvpc import cli
from flatvpc.realtime import loop as loop_module
from flatvpc.realtime import signals as signals_module
from flatvpc.realtime.drivers import KheperaDriver
from flatvpc.realtime.emulator import KheperaEmulator
from flatvpc.realtime.signals import STOPPING, TERMINATING, USER_TERMINATING

PHASES = ("start-up", "loop", "stalled", "shutdown")
#: A stalled read blocks until this is set (at the end of each case).
RELEASE = threading.Event()


def _kill(sig: int, times: int = 1) -> None:
    for _ in range(times):
        os.kill(os.getpid(), sig)


def _hooks(phase: str, sig: int, robots: list[KheperaEmulator]) -> dict[str, Any]:
    """Replacements that send ``sig`` (twice: a repeated Ctrl-C) at the chosen phase."""

    class Robot(KheperaEmulator):
        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, **k)
            robots.append(self)

    class Driver(KheperaDriver):
        stops = 0

        def __init__(self, *a: Any, **k: Any) -> None:
            if phase == "start-up":
                _kill(sig, 2)
            super().__init__(*a, **k)

        def stop(self) -> None:
            Driver.stops += 1
            if phase == "shutdown" and Driver.stops == 1:
                _kill(sig, 2)
            super().stop()

    class Source(rig.SyntheticSource):
        grabs = 0

        def grab(self) -> Any:
            Source.grabs += 1
            if phase == "loop" and Source.grabs == 5:
                _kill(sig, 2)
            if phase == "stalled" and Source.grabs == 5:  # the camera stops sending, and
                # the signal comes 0.35 s into the stall (frames waited 0.1 s each)
                threading.Timer(0.35, _kill, (sig, 2)).start()
                RELEASE.wait(60.0)
            return super().grab()

    return {"KheperaEmulator": Robot, "KheperaDriver": Driver, "SyntheticSource": Source}


def run_case(tmp: Path, phase: str, sig: int, patch: Callable[[Any, str, Any], None],
             robots: list[KheperaEmulator] | None = None) -> dict[str, Any]:
    robots = [] if robots is None else robots
    for name, value in _hooks(phase, sig, robots).items():
        patch(rig, name, value)
    if phase == "shutdown":  # and once more while the metrics are written
        write_json = atomic.write_json

        def late(path: Path, value: Any) -> None:
            _kill(sig)
            write_json(path, value)

        patch(atomic, "write_json", late)
    out = tmp / f"{phase}-{signal.Signals(sig).name}"
    RELEASE.clear()
    try:
        code = cli.main(["realtime", "--sim", "exp1", "--duration", "1", "--speedup", "5",
                         "--stall-limit", "30", "--out", str(out)])
    finally:
        RELEASE.set()
    metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() \
        else {}
    robot = robots[0]
    return {"phase": phase, "signal": signal.Signals(sig).name, "exit_code": code,
            "stop_acknowledged": metrics.get("stop_acknowledged"),
            "wheels": robot.wheel_pulses, "last_command": robot.received[-1],
            "metrics_written": bool(metrics), "steps": metrics.get("steps"),
            "ending": metrics.get("ending"), "stalled_periods": metrics.get("stalled_periods"),
            "suspensions": metrics.get("suspensions")}


@pytest.mark.parametrize("phase", PHASES)
@pytest.mark.parametrize("sig", USER_TERMINATING, ids=lambda s: s.name)
def test_signal_in_each_phase_stops_the_robot_and_writes_the_metrics(tmp_path, monkeypatch,
                                                                     phase, sig):
    case = run_case(tmp_path, phase, sig, monkeypatch.setattr)
    assert case["exit_code"] == 128 + sig
    assert case["stop_acknowledged"] is True and case["metrics_written"]
    assert case["wheels"] == (0, 0) and case["last_command"] == b"D,0,0\r"
    assert case["ending"] == "interrupted" or (phase == "shutdown" and case["ending"] == "completed")
    if phase == "start-up":
        assert case["steps"] == 0
    if phase == "loop":
        assert case["steps"] == 4  # four periods done, the fifth interrupted at its grab
    if phase == "stalled":  # four periods, then a stop in each stalled one until the signal
        assert case["steps"] >= 5 and case["stalled_periods"] == case["steps"] - 4


@pytest.mark.parametrize("sig", [s for s in TERMINATING if s not in USER_TERMINATING],
                         ids=lambda s: s.name)
def test_every_other_terminating_signal_stops_the_robot_too(tmp_path, monkeypatch, sig):
    """The audit, before: SIGUSR1 or SIGALRM killed a bench with the robot on its last
    command (D,4,1), no stop, no metrics, a partial folder left."""
    case = run_case(tmp_path, "loop", sig, monkeypatch.setattr)
    assert case["exit_code"] == 128 + sig and case["ending"] == "interrupted"
    assert case["stop_acknowledged"] is True and case["metrics_written"]
    assert case["wheels"] == (0, 0) and case["last_command"] == b"D,0,0\r"


@pytest.mark.parametrize(("phase", "sig"), [(p, signal.SIGTSTP) for p in PHASES]
                         + [("loop", s) for s in STOPPING if s != signal.SIGTSTP],
                         ids=lambda v: v if isinstance(v, str) else v.name)
def test_ctrl_z_in_each_phase_stops_the_robot_before_suspending(tmp_path, monkeypatch, phase,
                                                                sig):
    """Before (05ff40c) SIGTSTP was not handled: the process suspended with the robot on its
    last command; SIGTTIN and SIGTTOU (a background job using its terminal) the same."""
    at_suspension: list[tuple[float, ...]] = []
    robots: list[KheperaEmulator] = []

    def suspended() -> None:  # what the robot is commanded to do when the process stops
        at_suspension.append(tuple(robots[0].command) if robots else (0.0, 0.0))

    monkeypatch.setattr(loop_module, "suspend_now", suspended)
    monkeypatch.setattr(signals_module, "suspend_now", suspended)
    case = run_case(tmp_path, phase, sig, monkeypatch.setattr, robots)
    assert case["exit_code"] == 0 and case["ending"] == "completed"
    assert case["stop_acknowledged"] is True and case["wheels"] == (0, 0)
    assert at_suspension and all(c == (0.0, 0.0) for c in at_suspension)
    assert case["steps"] == 10  # every period done (a stalled one sends a stop)
    # in the loop, the loop itself stopped the robot and suspended (counted); elsewhere the
    # robot was not being driven and the process suspended at once
    assert case["suspensions"] == (1 if phase in ("loop", "stalled") else 0)


def main() -> None:  # pragma: no cover - prints the matrix for the docs
    import tempfile

    patches: list[tuple[Any, str, Any]] = []

    def patch(obj: Any, name: str, value: Any) -> None:
        patches.append((obj, name, getattr(obj, name)))
        setattr(obj, name, value)

    print("| signal | phase | exit code | stop acknowledged | wheels after | metrics written |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for sig in USER_TERMINATING:
            for phase in PHASES:
                case = run_case(Path(tmp), phase, sig, patch)
                for obj, name, value in reversed(patches):
                    setattr(obj, name, value)
                patches.clear()
                print(f"| {case['signal']} | {phase} | {case['exit_code']} | "
                      f"{case['stop_acknowledged']} | {case['wheels']} | "
                      f"{case['metrics_written']} ({case['steps']} periods, {case['ending']}) |")


if __name__ == "__main__":  # pragma: no cover
    main()
