"""The watchdog end to end, through ``flatvpc realtime`` and the Khepera emulator on a pty: a
camera that stalls, a stall past the limit, a signal during a stall, Ctrl-Z and fg, frames
at another resolution than the calibration, a marker never seen on a bench.

Measured on 05ff40c, before the watchdog: the stalled read left the robot on its last
command (no command for the whole stall), SIGINT waited for the read, Ctrl-Z suspended the
process with the robot driving and fg sent the missed periods back to back, 1280x960 frames
against 640x480 intrinsics drove the robot and exited 0, a marker never seen exited 2."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from tests.realtime.test_rig import _recorded_bench

PY = [sys.executable, "-m", "flatvpc.cli"]
TE = 0.1


def _rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.open()))


def _sil(tmp_path: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*PY, "realtime", "--sim", "exp1", "--quiet", "--out",
                           str(tmp_path / "rt"), *extra], capture_output=True, text=True,
                          timeout=120)


def _stop_rows(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [r for r in rows if r["mode"] == "stalled"]


def test_a_stalled_camera_stops_the_robot_within_two_periods_and_tracking_resumes(tmp_path):
    res = _sil(tmp_path, "--duration", "2.5", "--stall-camera", "1", "0.5")
    assert res.returncode == 0, res.stderr
    rows = _rows(tmp_path / "rt" / "log.csv")
    stalled = _stop_rows(rows)
    assert 3 <= len(stalled) <= 6  # a 0.5 s stall: a stop in each of its periods
    first = stalled[0]
    # the stop was acknowledged (what the robot executes) one frame deadline after the read
    # began: within two periods of the last frame
    assert float(first["v_exec_mps"]) == 0.0 and float(first["w_exec_radps"]) == 0.0
    assert float(first["latency_ms"]) <= 2 * TE * 1e3
    assert all(float(r["v_cmd_mps"]) == 0.0 == float(r["w_cmd_radps"]) for r in stalled)
    assert rows[-1]["mode"] == "tracking"
    m = json.loads((tmp_path / "rt" / "metrics.json").read_text())
    assert m["stalled_periods"] == len(stalled) and m["stop_acknowledged"] is True
    assert "DEGRADED" in res.stdout and "camera stall" in res.stdout


def test_a_stall_past_the_limit_is_a_fault_exit_1_with_the_robot_stopped(tmp_path):
    res = _sil(tmp_path, "--duration", "5", "--stall-camera", "1", "20", "--stall-limit", "0.5")
    assert res.returncode == 1, res.stderr
    assert "no frame for" in res.stderr and "Traceback" not in res.stderr
    m = json.loads((tmp_path / "rt" / "metrics.json").read_text())
    assert m["ending"] == "fault" and m["stop_acknowledged"] is True
    rows = _rows(tmp_path / "rt" / "log.csv")
    assert rows[-1]["mode"] == "stalled" and float(rows[-1]["v_exec_mps"]) == 0.0
    assert 4 <= m["stalled_periods"] <= 7


def _wait_for(pred, timeout_s: float = 60.0) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.01)


def _partial_rows(tmp_path: Path) -> list[dict[str, str]]:
    logs = list(tmp_path.glob(".rt.partial-*/log.csv"))
    return _rows(logs[0]) if logs else []


def test_a_signal_during_a_stall_is_acted_on_at_once(tmp_path):
    # before: SIGINT 3 s into the stall waited until the read returned
    proc = subprocess.Popen([*PY, "realtime", "--sim", "exp1", "--quiet", "--duration", "30",
                             "--stall-camera", "0.5", "60", "--stall-limit", "60", "--out",
                             str(tmp_path / "rt")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: len(_stop_rows(_partial_rows(tmp_path))) >= 3)
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    ended_s = time.monotonic() - sent
    assert proc.returncode == 130, err
    # the stop, the metrics and the figure, not the 60 s of stall (a loaded machine takes
    # several seconds for the figure alone)
    assert ended_s < 30.0
    m = json.loads((tmp_path / "rt" / "metrics.json").read_text())
    assert m["ending"] == "interrupted" and m["stop_acknowledged"] is True
    assert m["stalled_periods"] >= 3


def _running_sil(tmp_path: Path) -> subprocess.Popen[str]:
    """``realtime --sim exp1`` for 3 s, once 8 of its periods are logged."""
    proc = subprocess.Popen([*PY, "realtime", "--sim", "exp1", "--quiet", "--duration", "3",
                             "--out", str(tmp_path / "rt")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: len(_partial_rows(tmp_path)) >= 8)
    return proc


def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def test_ctrl_z_stops_the_robot_then_suspends_and_fg_resumes_on_a_fresh_clock(tmp_path):
    proc = _running_sil(tmp_path)
    proc.send_signal(signal.SIGTSTP)
    _wait_for(lambda: _state(proc.pid) == "T")  # suspended (SIGSTOP, after the stop)
    before = len(_partial_rows(tmp_path))
    time.sleep(1.0)  # the shell's job stays suspended for a while
    assert len(_partial_rows(tmp_path)) == before  # nothing happens while suspended
    proc.send_signal(signal.SIGCONT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    rows = _rows(tmp_path / "rt" / "log.csv")
    assert len(rows) == 30
    k = next(i for i, r in enumerate(rows) if "suspended" in r["events"])
    assert before - 1 <= k <= before + 1
    # no burst of the missed periods: every period after fg starts on time
    assert max(abs(float(r["lateness_ms"])) for r in rows[k:]) < 0.5 * TE * 1e3
    m = json.loads((tmp_path / "rt" / "metrics.json").read_text())
    assert m["suspensions"] == 1 and "Ctrl-Z" in out


def _bench(tmp_path: Path, frames_dir: Path, robot_port: str) -> subprocess.CompletedProcess[str]:
    (tmp_path / "traj.csv").write_text("t,u_px,v_px\n0,300,250\n1,310,250\n2,320,250\n")
    return subprocess.run([*PY, "realtime", "--camera", str(frames_dir / "%03d.png"),
                           "--robot", robot_port, "--intrinsics", str(tmp_path / "cam.yaml"),
                           "--plane", str(tmp_path / "plane.yaml"),
                           "--trajectory", str(tmp_path / "traj.csv"), "--duration", "1",
                           "--quiet", "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)


def test_frames_at_another_resolution_are_refused_before_any_command(tmp_path):
    from flatvpc.realtime.emulator import KheperaEmulator

    _, x = _recorded_bench(tmp_path, 5)
    big = tmp_path / "big"
    big.mkdir()
    for i in range(5):
        image = cv2.imread(str(tmp_path / "frames" / f"{i:03d}.png"))
        cv2.imwrite(str(big / f"{i:03d}.png"), cv2.resize(image, (1280, 960)))
    with KheperaEmulator(x) as robot:
        res = _bench(tmp_path, big, robot.port)
        received = list(robot.received)
    assert res.returncode == 2 and res.stderr.count("\n") == 1
    assert "--intrinsics" in res.stderr and "1280x960" in res.stderr and "640x480" in res.stderr
    assert not [c for c in received if c.startswith(b"D,") and c != b"D,0,0\r"]
    assert not (tmp_path / "out").exists()


def test_a_marker_never_seen_on_a_bench_is_a_fault_exit_1_with_the_stop_acknowledged(tmp_path):
    from flatvpc.realtime.emulator import KheperaEmulator

    _, x = _recorded_bench(tmp_path, 1)
    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(60):
        cv2.imwrite(str(blank / f"{i:03d}.png"), np.full((480, 640, 3), 128, np.uint8))
    with KheperaEmulator(x) as robot:
        res = _bench(tmp_path, blank, robot.port)
        received = list(robot.received)
    assert res.returncode == 1, res.stderr
    assert "marker was not seen" in res.stderr and "Traceback" not in res.stderr
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["ending"] == "fault" and m["stop_acknowledged"] is True
    assert received and received[-1] == b"D,0,0\r"


def test_a_viewer_that_stops_reading_never_holds_up_the_run_or_its_end(tmp_path):
    """Issue 23 case 4 through the command: ``realtime --live`` with a viewer that
    subscribes to every channel and never reads again (its receive buffer small, so the
    server's sends back up at once). Before: the command hung after its last period until
    the viewer went away, deaf to signals. Now it ends with its metrics and the stop
    acknowledged while the viewer is still connected and unread."""
    import socket
    import threading

    from tests.report.viewer_client import stalled_viewer

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    proc = subprocess.Popen([*PY, "realtime", "--sim", "exp1", "--quiet", "--duration", "30",
                             "--speedup", "20", "--live", "--live-port", str(port), "--out",
                             str(tmp_path / "rt")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    viewer: dict[str, socket.socket] = {}
    thread = threading.Thread(target=lambda: viewer.update(sock=stalled_viewer(port, 6, 60.0)),
                              daemon=True)
    thread.start()
    try:
        _, err = proc.communicate(timeout=120)
        assert "sock" in viewer  # the viewer was connected and subscribed, never read
        assert proc.returncode == 0, err
        m = json.loads((tmp_path / "rt" / "metrics.json").read_text())
        assert m["ending"] == "completed" and m["stop_acknowledged"] is True
        assert m["steps"] == 300
    finally:
        proc.kill()
        thread.join(5)
        if "sock" in viewer:
            viewer["sock"].close()


def test_a_stall_while_the_link_is_down_is_counted(tmp_path):
    # the audit, before: frame_stall events in the log but "stalled_periods": 0 (the
    # periods were in the link's mode)
    res = _sil(tmp_path, "--duration", "2.5", "--stall-camera", "1", "0.5", "--drop-link", "0.9",
               "0.8")
    assert res.returncode == 0, res.stderr
    rows = _rows(tmp_path / "rt" / "log.csv")
    stalls = sum("frame_stall" in r["events"] for r in rows)
    m = json.loads((tmp_path / "rt" / "metrics.json").read_text())
    assert stalls >= 3 and m["stalled_periods"] == stalls
    assert "camera stall" in res.stdout


def test_sigstop_then_sigcont_resumes_on_a_fresh_clock(tmp_path):
    # the audit, before: after SIGSTOP (which nothing can catch) and SIGCONT the missed
    # periods went out back to back (lateness 1.2 s, 18 overruns), "completed"
    proc = _running_sil(tmp_path)
    proc.send_signal(signal.SIGSTOP)
    _wait_for(lambda: _state(proc.pid) == "T")
    time.sleep(1.0)
    proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    rows = _rows(tmp_path / "rt" / "log.csv")
    k = next(i for i, r in enumerate(rows) if "continued" in r["events"])
    assert max(abs(float(r["lateness_ms"])) for r in rows[k:]) < 0.5 * TE * 1e3
    assert sum(int(r["overrun"]) for r in rows) <= 2  # the stopped period at most


def test_a_camera_that_ends_on_a_bench_stops_the_robot_and_is_a_fault(tmp_path):
    # the audit, before: a recorded camera of 10 frames ended after 9 periods; the loop
    # drove 5 more periods blind on its model, then ended "completed", exit 0
    from flatvpc.realtime.emulator import KheperaEmulator

    _, x = _recorded_bench(tmp_path, 10)
    with KheperaEmulator(x) as robot:
        (tmp_path / "traj.csv").write_text("t,u_px,v_px\n0,300,250\n5,340,250\n")
        res = subprocess.run([*PY, "realtime", "--camera", str(tmp_path / "frames" / "%03d.png"),
                              "--robot", robot.port, "--intrinsics", str(tmp_path / "cam.yaml"),
                              "--plane", str(tmp_path / "plane.yaml"),
                              "--trajectory", str(tmp_path / "traj.csv"), "--duration", "4",
                              "--quiet", "--out", str(tmp_path / "out")],
                             capture_output=True, text=True, timeout=120)
        received = list(robot.received)
    assert res.returncode == 1, res.stderr
    assert "stream ended or the device is gone" in res.stderr
    rows = _rows(tmp_path / "out" / "log.csv")
    first_missing = next(i for i, r in enumerate(rows) if r["mode"] == "stalled")
    assert all(float(r["v_cmd_mps"]) == 0.0 == float(r["w_cmd_radps"])
               for r in rows[first_missing:])
    assert received[-1] == b"D,0,0\r"


def test_a_full_disk_on_a_bench_is_a_fault_naming_the_log_and_the_acknowledged_stop(tmp_path):
    """Audit V1: under ``ulimit -f 5`` the bench's log fills up mid-run. Before: ``flatvpc:
    error: [Errno 27] File too large``, exit 2, nothing said of the file or of the robot."""
    import resource

    from flatvpc.realtime.emulator import KheperaEmulator

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (5 * 1024, 5 * 1024))

    _, x = _recorded_bench(tmp_path, 12)
    (tmp_path / "traj.csv").write_text("t,u_px,v_px\n0,300,250\n1,310,250\n2,320,250\n")
    with KheperaEmulator(x) as robot:
        res = subprocess.run([*PY, "realtime", "--camera", str(tmp_path / "frames" / "%03d.png"),
                              "--robot", robot.port, "--intrinsics", str(tmp_path / "cam.yaml"),
                              "--plane", str(tmp_path / "plane.yaml"), "--trajectory",
                              str(tmp_path / "traj.csv"), "--duration", "1", "--quiet", "--out",
                              str(tmp_path / "out")],
                             capture_output=True, text=True, timeout=120, preexec_fn=limit)
        received = list(robot.received)
    assert res.returncode == 1 and res.stderr.count("\n") == 1, res.stderr
    assert res.stderr == (f"flatvpc: fault: --out: {tmp_path / 'out'}: cannot write log.csv "
                          "(File too large); the robot was stopped and its stop acknowledged; "
                          "nothing was written\n")
    assert received[-1] == b"D,0,0\r" and not (tmp_path / "out").exists()
