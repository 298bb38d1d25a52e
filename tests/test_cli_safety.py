"""The CLI under faults, signals and careless input: atomic and contained outputs, bounded
runs, strict JSON, one line and the right exit code, never a traceback.

Each test names the defect it reproduces (the behaviour before the fix) in a comment."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flatvpc import cli
from flatvpc.report.atomic import MARKER
from flatvpc.sim import scenario as S
from tests.helpers import wait_for_signal_handler
from tests.test_cli_sim import dumps, short_exp1

PY = [sys.executable, "-m", "flatvpc.cli"]


def flatvpc(*args, cwd, timeout=180):
    return subprocess.run([*PY, *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def one_line(res, code: int, *needles: str) -> None:
    assert res.returncode == code, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr and res.stderr.count("\n") == 1, res.stderr
    for needle in needles:
        assert needle in res.stderr, res.stderr


def strict_load(path: Path):
    """json.loads that refuses NaN and Infinity, as strict parsers do."""
    def refuse(name: str):
        raise ValueError(f"{path}: non-standard JSON constant {name}")
    return json.loads(path.read_text(), parse_constant=refuse)


def scenario_file(tmp_path: Path, file: str = "s.toml", **changes) -> Path:
    data = dict(S.load_shipped("exp1").spec.model_dump(exclude_none=True))
    data.update(duration_s=1.0)
    for dotted, value in changes.items():
        *head, last = dotted.split("__")
        table = data
        for key in head:
            table = table.setdefault(key, {})
        table[last] = value
    path = tmp_path / file
    path.write_text(dumps(data))
    return path


# ------------------------------------------------------------------ outputs are atomic
def test_an_existing_output_is_refused_then_replaced_whole_with_overwrite(tmp_path):
    # before: a second run overwrote the folder file by file; old PDFs stayed beside new PNGs
    path = short_exp1(tmp_path, 1.0)
    out = tmp_path / "out"
    assert flatvpc("run", path, "--out", out, "--quiet", "--pdf", cwd=tmp_path).returncode == 0
    assert (out / "image_plane.pdf").exists() and (out / MARKER).exists()
    before = (out / "metrics.json").read_bytes()
    one_line(flatvpc("run", path, "--out", out, "--quiet", cwd=tmp_path), 2, "not empty",
             "--overwrite")
    assert (out / "metrics.json").read_bytes() == before
    res = flatvpc("run", path, "--out", out, "--quiet", "--overwrite", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert not list(out.glob("*.pdf")) and (out / "image_plane.png").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no leftovers


def test_overwrite_never_replaces_a_folder_flatvpc_did_not_write(tmp_path):
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "chapter1.tex").write_text("years of work")
    res = flatvpc("run", short_exp1(tmp_path, 1.0), "--out", mine, "--quiet", "--overwrite",
                  cwd=tmp_path)
    one_line(res, 2, "not a flatvpc output folder")
    assert (mine / "chapter1.tex").read_text() == "years of work"
    one_line(flatvpc("run", "exp1", "--out", ".", "--overwrite", cwd=mine), 2, "current folder")


def test_a_failed_run_leaves_the_earlier_good_run_untouched(tmp_path):
    # before: a run that failed with exit 2 still replaced part of the earlier folder
    good = short_exp1(tmp_path, 1.0)
    out = tmp_path / "out"
    assert flatvpc("run", good, "--out", out, "--quiet", cwd=tmp_path).returncode == 0
    snapshot = {p.name: p.read_bytes() for p in out.iterdir()}
    bad = scenario_file(tmp_path, file="bad.toml", controller__Np=0)
    one_line(flatvpc("run", bad, "--out", out, "--quiet", "--overwrite", cwd=tmp_path), 2, "Np")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == snapshot


def test_realtime_validates_before_touching_an_earlier_log(tmp_path):
    # before: realtime truncated a good log.csv before it checked --te
    out = tmp_path / "rt"
    res = flatvpc("realtime", "--sim", "exp1", "--duration", "1", "--speedup", "5", "--out", out,
                  cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    log = (out / "log.csv").read_bytes()
    for bad in (["--te", "1e-9"], ["--duration", "inf"], ["--duration", "nan"],
                ["--speedup", "0"], ["--duration", "1e9", "--te", "0.01"]):
        res = flatvpc("realtime", "--sim", "exp1", *bad, "--out", out, "--overwrite", cwd=tmp_path)
        one_line(res, 2, bad[0])
        assert (out / "log.csv").read_bytes() == log


def test_a_failed_realtime_leaves_no_folder(tmp_path):
    # before: an empty folder was left behind
    res = flatvpc("realtime", "--sim", "no-such-scenario", "--out", tmp_path / "rt", cwd=tmp_path)
    one_line(res, 2, "no-such-scenario")
    assert not (tmp_path / "rt").exists()


def test_an_empty_out_is_an_error(tmp_path):
    # before: --out '' was silently ignored
    for command in (["run", "exp1"], ["demo"], ["table1"], ["realtime", "--sim", "exp1"]):
        one_line(flatvpc(*command, "--out", "", cwd=tmp_path), 2, "--out: empty path")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ paths are contained
@pytest.mark.parametrize("name", ["../../escaped", "ABSOLUTE", "..", ".", "a/b"])
def test_a_scenario_name_cannot_write_outside_the_chosen_folder(tmp_path, name):
    # before: name = "../.." wrote wherever it pointed
    work = tmp_path / "work"
    work.mkdir()
    name = str(tmp_path / "absolute-escape") if name == "ABSOLUTE" else name
    path = scenario_file(tmp_path, file="evil.toml", name=name)
    one_line(flatvpc("run", path, "--quiet", cwd=work), 2, "name")
    assert list(work.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == [
        "evil.toml", "work"]


# ------------------------------------------------------------------ interrupts
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP],
                         ids=lambda s: s.name)
def test_an_interrupted_run_exits_with_the_signal_code_and_leaves_no_folder(tmp_path, sig):
    # before: Ctrl-C gave a traceback, SIGTERM was silent, both left metrics.json saying
    # 400 steps beside a log of 0-115 rows
    path = scenario_file(tmp_path, duration_s=30.0)
    out = tmp_path / "out"
    proc = subprocess.Popen([*PY, "run", str(path), "--out", str(out), "--quiet"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".out.partial-*")) and time.monotonic() < deadline:
        time.sleep(0.05)  # the temporary folder exists: the run is under way
    time.sleep(0.5)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err and err.count("\n") == 1 and sig.name in err
    assert not out.exists() and not list(tmp_path.glob(".out.*"))


@pytest.mark.parametrize("command", ["run", "demo", "table1"])
def test_an_interrupt_while_the_report_is_written_leaves_no_folder(tmp_path, monkeypatch, capsys,
                                                                   command):
    # before: a traceback, and a folder whose metrics.json said 400 steps beside a short log
    import flatvpc.report.outputs as outputs

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(outputs, "write_log", interrupted)
    out = tmp_path / "out"
    head = ["run", str(short_exp1(tmp_path, 1.0))] if command == "run" else [command]
    assert cli.main([*head, "--out", str(out), "--quiet"]) == 130
    err = capsys.readouterr().err
    assert "SIGINT" in err and err.count("\n") == 1
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


# ------------------------------------------------------------------ bounds
def test_run_length_is_capped_with_a_flag_to_raise_it(tmp_path):
    # before: duration_s = 1e9 ran "forever", memory growing, nothing written
    path = scenario_file(tmp_path, duration_s=1e9)
    t0 = time.monotonic()
    one_line(flatvpc("run", path, "--quiet", cwd=tmp_path), 2, "duration_s", "--max-steps")
    assert time.monotonic() - t0 < 30
    short = scenario_file(tmp_path, file="short.toml", duration_s=1.0)
    one_line(flatvpc("run", short, "--quiet", "--max-steps", "5", cwd=tmp_path), 2, "duration_s")
    assert flatvpc("run", short, "--quiet", "--max-steps", "10", cwd=tmp_path).returncode == 0


def test_a_slow_controller_is_flagged(capsys):
    cli._warn_slow({"scenario": "s", "solve_ms": {"median": 300.0}, "Te_s": 0.1})
    err = capsys.readouterr().err
    assert "300.0 ms" in err and "100 ms" in err and "real time" in err
    cli._warn_slow({"scenario": "s", "solve_ms": {"median": 0.5}, "Te_s": 0.1})
    assert capsys.readouterr().err == ""


# ------------------------------------------------------------------ strict JSON
def test_every_json_the_cli_writes_is_strict(tmp_path):
    # before: a run no longer than its transient wrote max_px_after_transient: NaN
    path = scenario_file(tmp_path, duration_s=1.0, transient_s=5.0)
    assert flatvpc("run", path, "--out", tmp_path / "run", "--quiet", cwd=tmp_path).returncode == 0
    m = strict_load(tmp_path / "run" / "metrics.json")
    assert m["max_px_after_transient"] is None and m["steps"] == 10
    res = flatvpc("realtime", "--sim", "exp1", "--duration", "1", "--speedup", "5",
                  "--out", tmp_path / "rt", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    m = strict_load(tmp_path / "rt" / "metrics.json")
    assert m["max_px_after_transient"] is None and m["stop_acknowledged"] is True
    res = flatvpc("bench", "--steps", "10", "--repeats", "1", "--no-reference", "--json",
                  tmp_path / "bench.json", cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stderr
    assert strict_load(tmp_path / "bench.json")["rows"]
    one_line(flatvpc("bench", "--steps", "10", "--json", tmp_path / "bench.json", cwd=tmp_path),
             2, "--overwrite")
    assert flatvpc("table1", "--out", tmp_path / "t1", "--quiet", cwd=tmp_path).returncode == 0
    assert (tmp_path / "t1" / "table1.png").read_bytes()[:4] == b"\x89PNG"
    written = sorted(tmp_path.rglob("*.json"))
    assert len(written) == 1 + 1 + 6 + 1 + 1  # run, realtime, six table1 runs, table1, bench
    for path in written:
        strict_load(path)


def bench_files(tmp_path: Path) -> dict[str, Path]:
    """Calibration and trajectory files of a plausible bench (the test_rig camera)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from flatvpc.models.camera import Camera, Intrinsics
    from flatvpc.realtime.calibration import PlaneCalibration, write_intrinsics_opencv, write_plane

    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 0.5])
    write_intrinsics_opencv(tmp_path / "cam.yaml", cam.intrinsics.K, np.zeros(5), 640, 480)
    rvec = Rotation.from_matrix(cam.R_plane_to_cam).as_rotvec()
    write_plane(tmp_path / "plane.yaml", PlaneCalibration(rvec, cam.T_plane_to_cam_m.copy(), 0.0))
    (tmp_path / "traj.csv").write_text("t,u_px,v_px\n0,300,250\n1,310,250\n2,320,250\n")
    return {"intrinsics": tmp_path / "cam.yaml", "plane": tmp_path / "plane.yaml",
            "trajectory": tmp_path / "traj.csv"}


# ------------------------------------------------------------------ realtime endings
def test_a_bench_run_whose_marker_is_never_seen_is_a_fault(tmp_path):
    # before: exit 0, "completed"
    res = flatvpc("realtime", "--sim", "exp1", "--duration", "1", "--speedup", "5",
                  "--hide-marker", "0", "100", "--out", tmp_path / "rt", cwd=tmp_path)
    assert res.returncode == 1 and "marker was never seen" in res.stderr
    m = strict_load(tmp_path / "rt" / "metrics.json")
    assert m["ending"] == "fault" and m["stop_acknowledged"] is True


def test_sighup_during_realtime_stops_the_robot_and_writes_the_metrics(tmp_path):
    # before: SIGHUP (the terminal closed) killed the process, the robot kept 0.5 m/s, no metrics
    out = tmp_path / "rt"
    proc = subprocess.Popen([*PY, "realtime", "--sim", "exp1", "--duration", "60", "--out",
                             str(out)], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    logs: list[Path] = []
    while time.monotonic() < deadline:
        logs = list(tmp_path.glob(".rt.partial-*/log.csv"))
        if logs and len(logs[0].read_text().splitlines()) > 5:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGHUP)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 129, err
    assert "Traceback" not in err
    m = strict_load(out / "metrics.json")
    assert m["ending"] == "interrupted" and m["signal"] == "SIGHUP" and m["stop_acknowledged"]
    assert m["steps"] == len((out / "log.csv").read_text().splitlines()) - 1 >= 5


def test_opencv_warnings_do_not_precede_the_one_line_error(tmp_path):
    # before: "[ WARN ... ] global cap.cpp ..." lines printed before our error
    files = bench_files(tmp_path)
    res = flatvpc("realtime", "--camera", tmp_path / "missing.mp4", "--robot", "/dev/null-robot",
                  "--intrinsics", files["intrinsics"], "--plane", files["plane"],
                  "--trajectory", files["trajectory"], "--out", tmp_path / "rt", cwd=tmp_path)
    assert res.returncode == 2 and "[ WARN" not in res.stderr and "[ERROR" not in res.stderr
    assert res.stderr.count("\n") == 1 and not (tmp_path / "rt").exists()


def test_a_missing_extra_is_named_in_one_line(tmp_path):
    # before: "No module named 'serial'" with a traceback
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    (tmp_path / "serial.py").write_text("raise ModuleNotFoundError(\"No module named 'serial'\", "
                                        "name='serial')\n")
    res = subprocess.run([*PY, "realtime", "--sim", "exp1", "--duration", "1", "--out",
                          str(tmp_path / "rt")], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=120)
    one_line(res, 2, 'pip install "flatvpc[realtime]"')
    assert not (tmp_path / "rt").exists()


# ------------------------------------------------------------------ found by the audit
def test_overwrite_never_deletes_the_commands_own_inputs(tmp_path):
    # before: `run o/my.toml --out o --overwrite` deleted o/my.toml and its reference CSV
    out = tmp_path / "o"
    assert flatvpc("run", short_exp1(tmp_path, 1.0), "--out", out, "--quiet",
                   cwd=tmp_path).returncode == 0
    mine = out / "my.toml"
    mine.write_text((tmp_path / "short.toml").read_text())
    one_line(flatvpc("run", mine, "--out", out, "--overwrite", "--quiet", cwd=tmp_path), 2,
             "holds the input")
    one_line(flatvpc("realtime", "--sim", mine, "--duration", "1", "--out", out, "--overwrite",
                     cwd=tmp_path), 2, "holds the input")
    assert mine.is_file()


def test_a_folder_made_during_the_run_is_never_replaced(tmp_path, monkeypatch, capsys):
    # before: the user's notes, put in the folder while the run was going, were deleted
    import flatvpc.report.outputs as outputs

    out = tmp_path / "o"
    write_log = outputs.write_log

    def user_meddles(log, path):
        out.mkdir()
        (out / "notes.txt").write_text("precious")
        write_log(log, path)

    monkeypatch.setattr(outputs, "write_log", user_meddles)
    code = cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "appeared during the run" in err and err.count("\n") == 1
    assert (out / "notes.txt").read_text() == "precious" and len(list(out.iterdir())) == 1
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("o.new-")]
    assert len(kept) == 1 and (kept[0] / "metrics.json").is_file()


def test_an_interrupt_removes_the_parent_folders_it_made(tmp_path, monkeypatch):
    import flatvpc.report.outputs as outputs

    monkeypatch.setattr(outputs, "write_figures", lambda *a, **k: os.kill(os.getpid(), signal.SIGTERM))
    deep = tmp_path / "p" / "q" / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--out", str(deep), "--quiet"]) == 143
    assert [p.name for p in tmp_path.iterdir()] == ["short.toml"]


def test_odd_output_places_are_one_line_errors(tmp_path):
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    one_line(flatvpc("run", "exp1", "--out", "loop", cwd=tmp_path), 2, "--out")
    one_line(flatvpc("run", "exp1", "--out", "n" * 300, cwd=tmp_path), 2, "--out")
    os.mkfifo(tmp_path / "fifo")
    one_line(flatvpc("bench", "--steps", "10", "--json", "fifo", "--overwrite", cwd=tmp_path), 2,
             "not a regular file")


def test_calibrate_plane_never_writes_over_its_inputs(tmp_path):
    import cv2
    import numpy as np

    from flatvpc.realtime.calibration import write_intrinsics_opencv
    from tests.realtime.test_rig import Camera, Intrinsics, render_marker_on_floor

    truth = Camera.from_look_at(Intrinsics(2500, 2500, 640, 480, 1280, 960), [0.25, -0.45, 0.8],
                                [0.03, 0.01], 0.15)
    cv2.imwrite(str(tmp_path / "floor.png"), render_marker_on_floor(truth, 0.2))
    write_intrinsics_opencv(tmp_path / "cam.yaml", truth.intrinsics.K, np.zeros(5), 1280, 960)
    before = (tmp_path / "cam.yaml").read_bytes()
    res = flatvpc("calibrate-plane", "floor.png", "--intrinsics", "cam.yaml", "--marker-size", "0.2",
                  "--out", "cam.yaml", "--overwrite", cwd=tmp_path)
    one_line(res, 2, "is the input")
    assert (tmp_path / "cam.yaml").read_bytes() == before


def test_a_closed_stdout_ends_quietly(tmp_path):
    # before: "flatvpc: error: [Errno 32] Broken pipe"
    proc = subprocess.Popen([*PY, "scenario", "show", "exp1"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader went away, like `| head -c 5`
    err = proc.stderr.read().decode()
    proc.wait(timeout=60)
    assert "Traceback" not in err and "error" not in err
    assert proc.returncode in (0, 141)


@pytest.mark.parametrize("delay_s", [0.0, 0.3])
def test_a_signal_right_after_the_start_is_one_line(tmp_path, delay_s):
    # before: a traceback (Interrupted escaped the argument parsing and the imports). The
    # signal goes once the command's guard is installed (it catches SIGTERM, which Python
    # alone does not), then after delay_s: a fixed sleep from the spawn flaked under load,
    # landing in the interpreter's own start-up
    proc = subprocess.Popen([*PY, "run", "exp1", "--out", "o", "--quiet"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_signal_handler(proc.pid, signal.SIGTERM)
    time.sleep(delay_s)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_realtime_sim_options_and_windows_are_checked(tmp_path):
    one_line(flatvpc("realtime", "--sim", "exp1", "--duration", "1", "--speedup", "0.5",
                     "--drop-link", "0", "1e308", "--out", "o", cwd=tmp_path), 2, "--drop-link")
    one_line(flatvpc("realtime", "--camera", "0", "--robot", "/dev/null", "--intrinsics", "x",
                     "--plane", "y", "--trajectory", "z", "--hide-marker", "1", "1", "--out", "o",
                     cwd=tmp_path), 2, "--hide-marker", "--sim")
    # --duration decides the number of periods, not the scenario's own duration
    res = flatvpc("realtime", "--sim", "exp1", "--duration", "1", "--speedup", "5",
                  "--max-steps", "20", "--out", "o", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert list(tmp_path.iterdir()) == [tmp_path / "o"]


def test_a_robot_driven_behind_the_camera_ends_the_run_as_a_fault(tmp_path):
    # before: exit 2 "floor point ... is behind the camera", no file or key, no log
    path = scenario_file(tmp_path, duration_s=40.0, model_error__roll_deg=150.0)
    res = flatvpc("run", path, "--out", "o", "--quiet", cwd=tmp_path)
    one_line(res, 1, "went behind the camera")
    m = strict_load(tmp_path / "o" / "metrics.json")
    assert m["ending"] == "fault" and 0 < m["steps"] < 400
    assert len((tmp_path / "o" / "log.csv").read_text().splitlines()) == m["steps"] + 1


def test_a_controller_slower_than_its_period_is_flagged_early(tmp_path):
    # before: Np = 5000 ran 0.3 s per step against 0.1 s without a word
    path = scenario_file(tmp_path, duration_s=0.05, controller__Te_s=0.001, controller__Np=200,
                         controller__Nc=20, controller__model="nonlinear")
    res = flatvpc("run", path, "--out", "o", "--quiet", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "not real-time" in res.stderr or "cannot run in real time" in res.stderr


def test_realtime_refuses_options_it_would_ignore(tmp_path):
    # before: --camera/--robot were silently ignored with --sim, 0.01 s ran one 0.1 s period
    one_line(flatvpc("realtime", "--sim", "exp1", "--robot", "/dev/ttyUSB0", "--out", "o",
                     cwd=tmp_path), 2, "--robot", "--sim")
    one_line(flatvpc("realtime", "--sim", "exp1", "--duration", "0.01", "--out", "o",
                     cwd=tmp_path), 2, "--duration", "half a period")
    os.mkfifo(tmp_path / "cam.fifo")
    files = bench_files(tmp_path)
    res = flatvpc("realtime", "--camera", "cam.fifo", "--robot", "/dev/null-robot", "--intrinsics",
                  files["intrinsics"], "--plane", files["plane"], "--trajectory",
                  files["trajectory"], "--out", "o", cwd=tmp_path, timeout=60)
    one_line(res, 2, "--camera")  # before: OpenCV blocked on the FIFO forever
    assert not (tmp_path / "o").exists()


def test_a_bench_trajectory_outside_the_image_is_refused_before_any_device(tmp_path):
    # before: the port error came first, and with a robot the loop ran the trajectory
    files = bench_files(tmp_path)
    files["trajectory"].write_text("t,u_px,v_px\n0,300,250\n1,5000,250\n")
    res = flatvpc("realtime", "--camera", "0", "--robot", "/dev/null-robot", "--intrinsics",
                  files["intrinsics"], "--plane", files["plane"], "--trajectory",
                  files["trajectory"], "--out", "o", cwd=tmp_path)
    one_line(res, 2, "traj.csv", "leaves the image")
    assert not (tmp_path / "o").exists()


def test_a_full_disk_names_the_output_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    import errno

    import flatvpc.report.outputs as outputs

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(outputs, "write_figures", full)
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("flatvpc: fault: --out") and str(out) in err and "No space left" in err
    assert [p.name for p in tmp_path.iterdir()] == ["short.toml"]


def test_a_robot_that_never_answers_ends_realtime_as_a_fault(tmp_path):
    # before: exit 0 "completed" with every period in link_down
    res = flatvpc("realtime", "--sim", "exp1", "--duration", "1", "--speedup", "2",
                  "--drop-link", "0", "100", "--out", "o", cwd=tmp_path)
    assert res.returncode == 1 and "never acknowledged a command" in res.stderr
    assert "Traceback" not in res.stderr and res.stderr.count("\n") == 1
    m = strict_load(tmp_path / "o" / "metrics.json")
    assert m["ending"] == "fault" and m["acknowledged_commands"] == 0
    assert m["stop_acknowledged"] is False and m["modes"]["link_down"] == m["steps"] == 10


def test_realtime_runs_with_an_apriltag_marker_and_names_a_bad_dictionary_or_id(tmp_path):
    """--dictionary selects any dictionary OpenCV ships (the rig renders that marker and
    the detector finds it in every frame); a bad name or id: one line naming the option."""
    res = flatvpc("realtime", "--sim", "exp1", "--duration", "1", "--speedup", "5",
                  "--dictionary", "DICT_APRILTAG_36h11", "--marker-id", "3", "--out", "o",
                  cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    m = strict_load(tmp_path / "o" / "metrics.json")
    assert m["steps"] == 10 and m["lost_frames"] == 0
    one_line(flatvpc("realtime", "--sim", "exp1", "--duration", "1", "--dictionary", "DICT_NO",
                     "--out", "p", cwd=tmp_path), 2, "--dictionary", "DICT_NO")
    one_line(flatvpc("realtime", "--sim", "exp1", "--duration", "1", "--marker-id", "50",
                     "--out", "p", cwd=tmp_path), 2, "--marker-id", "[0, 49]")
    assert not (tmp_path / "p").exists()


def test_a_realtime_run_whose_periods_overran_is_flagged_degraded(tmp_path):
    """Before: with --speedup 4 half the periods overran and the summary said `completed`.
    A period of 2 ms (--speedup 50) is shorter than a software-in-the-loop period's work."""
    res = flatvpc("realtime", "--sim", "exp1", "--duration", "2", "--speedup", "50",
                  "--out", "o", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    m = strict_load(tmp_path / "o" / "metrics.json")
    assert (tmp_path / "o" / "realtime.png").read_bytes()[:4] == b"\x89PNG"
    assert "realtime.png" in res.stdout
    assert m["ending"] == "completed" and m["overruns"] > 0
    assert m["degraded"][0].startswith(f"{m['overruns']} of {m['steps']} periods overran")
    assert f"completed, DEGRADED ({m['overruns']} of {m['steps']} periods overran" in res.stdout


@pytest.mark.parametrize(("command", "height"), [
    (["calibrate-plane", "floor.png", "--intrinsics", "cam.yaml", "--marker-size", "0.2",
      "--out", "plane.yaml"], "0.6"),
    (["realtime", "--sim", "exp1", "--duration", "1"], "nan")])
def test_a_bad_marker_height_names_the_option(tmp_path, command, height):
    res = flatvpc(*command, "--marker-height", height, cwd=tmp_path)
    one_line(res, 2, "--marker-height must be")
    assert not (tmp_path / "plane.yaml").exists()


def test_a_horizon_in_seconds_that_te_makes_too_long_names_te(tmp_path):
    data = dict(S.load_shipped("exp1").spec.model_dump(exclude_none=True))
    data["duration_s"] = 1.0
    del data["controller"]["Np"]
    data["controller"]["Tp_s"] = 2.1  # 21 samples of 0.1 s, 210 of 0.01 s
    (tmp_path / "s.toml").write_text(dumps(data))
    res = flatvpc("realtime", "--sim", "s.toml", "--te", "0.01", cwd=tmp_path)
    one_line(res, 2, "--te 0.01: the horizon Tp_s = 2.1 s is 210 samples of 0.01 s")
