"""Issue 23, smaller points: outputs respect the umask (21), a signal at the very end of a
command still gives 128 + its number (22), an output place that cannot be made names the
option (24)."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from flatvpc.report.atomic import OutputError, atomic_dir, atomic_file


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("umask, folder_mode, file_mode", [(0o022, 0o755, 0o644),
                                                          (0o002, 0o775, 0o664),
                                                          (0o077, 0o700, 0o600)])
def test_outputs_respect_the_umask(tmp_path, umask, folder_mode, file_mode) -> None:
    """Before: folders 0700 and atomic files 0600 whatever the umask (tempfile's modes,
    kept by the rename into place)."""
    old = os.umask(umask)
    try:
        with atomic_dir(tmp_path / "out") as tmp:
            (tmp / "metrics.json").write_text("{}")
        with atomic_file(tmp_path / "cam.yaml") as tmp_file:
            tmp_file.write_text("a: 1\n")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "out") == folder_mode
    assert _mode(tmp_path / "out" / "metrics.json") == file_mode
    assert _mode(tmp_path / "cam.yaml") == file_mode


def test_an_output_file_that_cannot_be_made_names_the_option(tmp_path) -> None:
    """Before: ``calibrate-plane --out /proc/plane.yaml`` said "[Errno 2] No such file or
    directory: '/proc/.plane.yaml.partial-...'", naming neither the option nor the path."""
    target = Path("/proc/plane.yaml") if Path("/proc/self").exists() else None
    if target is None:
        pytest.skip("no /proc")
    with pytest.raises(OutputError, match=r"^--out: /proc/plane\.yaml: "), \
            atomic_file(target, "--out") as tmp:
        tmp.write_text("x")
    # without an option: an OSError as before, for the callers that decide themselves
    with pytest.raises(OSError), atomic_file(target) as tmp:
        tmp.write_text("x")


def test_calibrate_plane_out_into_proc_names_out(tmp_path, capsys) -> None:
    cv2 = pytest.importorskip("cv2")
    import numpy as np

    from flatvpc import cli
    from flatvpc.models.camera import Camera, Intrinsics
    from flatvpc.realtime.calibration import write_intrinsics_opencv
    from flatvpc.realtime.vision import render_marker_on_floor

    if not Path("/proc/self").exists():
        pytest.skip("no /proc")
    truth = Camera.from_look_at(Intrinsics(2500, 2500, 640, 480, 1280, 960), [0.25, -0.45, 0.8],
                                [0.03, 0.01], 0.15)
    cv2.imwrite(str(tmp_path / "floor.png"), render_marker_on_floor(truth, 0.2))
    write_intrinsics_opencv(tmp_path / "cam.yaml", truth.intrinsics.K, np.zeros(5), 1280, 960)
    code = cli.main(["calibrate-plane", str(tmp_path / "floor.png"), "--intrinsics",
                     str(tmp_path / "cam.yaml"), "--marker-size", "0.2", "--out",
                     "/proc/plane.yaml"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("flatvpc: error: --out: "
                                                             "/proc/plane.yaml: "), err


#: ``flatvpc scenarios`` through the console script's ``entry``, with a SIGINT sent to
#: itself at one moment of the end: just after ``main``'s guard put its handlers back, or
#: while the interpreter exits (an atexit hook, where ``table1`` spends half a second)
LATE_SIGNAL = """\
import atexit, os, signal, sys
import flatvpc.cli as cli
from flatvpc.realtime import signals
where = sys.argv[1]
if where == "guard exit":
    real_exit = signals.SignalGuard.__exit__
    def exit_then_signal(self, *exc):
        real_exit(self, *exc)
        os.kill(os.getpid(), signal.SIGINT)
    signals.SignalGuard.__exit__ = exit_then_signal
else:
    atexit.register(lambda: os.kill(os.getpid(), signal.SIGINT))
sys.argv = ["flatvpc", "scenarios"]
cli.entry()
"""


@pytest.mark.parametrize("where", ["guard exit", "interpreter exit"])
def test_a_sigint_at_the_very_end_exits_130_in_one_line(where) -> None:
    """Before: a SIGINT while the interpreter exited gave 0 (it was ignored), one in the
    instant after the guard gave a KeyboardInterrupt traceback; ``table1`` (half a second of
    exit) was seen exiting 0 after a Ctrl-C."""
    res = subprocess.run([sys.executable, "-c", LATE_SIGNAL, where], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 128 + signal.SIGINT, (res.returncode, res.stderr)
    err = res.stderr.strip().splitlines()
    assert err == ["flatvpc: interrupted by SIGINT after the outputs were complete"], err
    assert "exp1" in res.stdout  # the command's own output is whole


def test_a_late_second_signal_keeps_an_earlier_exit_code() -> None:
    """An ending that already has a code (here 2, a bad scenario name) keeps it."""
    code = LATE_SIGNAL.replace('["flatvpc", "scenarios"]', '["flatvpc", "scenario", "show", '
                               '"no-such-scenario"]')
    res = subprocess.run([sys.executable, "-c", code, "interpreter exit"], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr and "interrupted" not in res.stderr
