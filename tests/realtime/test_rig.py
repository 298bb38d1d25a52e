"""Software-in-the-loop runs through the very same code paths (rendered frames, ArUco
detection, the Khepera driver on a pty), sped up so that the suite stays short; and the
realtime and calibrate-plane commands."""

from __future__ import annotations

import csv
import dataclasses
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.realtime.calibration import read_plane, write_intrinsics_opencv
from flatvpc.realtime.loop import Ending, Mode, loop_metrics
from flatvpc.realtime.rig import Faults, run_sil, world_marker
from flatvpc.realtime.vision import MarkerSpec, render_marker_on_floor
from flatvpc.sim.plant import PlantModel
from flatvpc.sim.scenario import load


@pytest.fixture(scope="module")
def exp1():
    return load("exp1")


def test_sil_exp1_tracks_through_rendered_frames_and_the_serial_driver(exp1, tmp_path):
    result = run_sil(exp1, tmp_path / "log.csv", duration_s=12.0, speedup=3.0)
    assert result.ending is Ending.COMPLETED and result.error is None
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert len(rows) == 120 and [int(r["k"]) for r in rows] == list(range(120))
    m = loop_metrics(result, exp1.spec.transient_s)
    assert m["lost_frames"] == 0 and m["safe_stops"] == 0
    assert m["detection_error_px_max"] < 1.0  # the detector sees the true axle point
    assert m["max_px_after_transient"] < 5.0  # tracking through the whole rig
    assert m["latency_ms"]["p99"] > 0 and m["modes"]["tracking"] == 120


@pytest.mark.parametrize("model", ["ibvs", "flat_feedback"])
def test_sil_runs_a_baseline_controller_through_the_same_loop(exp1, tmp_path, model):
    """The baselines are controllers like the VPC (make_controller): the same rig, the same
    stop at the end, tracking through rendered frames and the driver."""
    result = run_sil(exp1.with_model(model), tmp_path / "log.csv", duration_s=6.0,
                     speedup=3.0)
    assert result.ending is Ending.COMPLETED and result.error is None
    assert result.stop_acknowledged
    m = loop_metrics(result, exp1.spec.transient_s)
    assert m["lost_frames"] == 0 and m["modes"]["tracking"] == 60
    assert m["max_px_after_transient"] < 5.0


def test_sil_sees_the_plants_marker_height_and_the_detector_compensates_it(exp1, tmp_path):
    """``[plant] marker_height_m`` draws the world's marker 5 cm up: a detector given the
    same height sees the axle point (under a pixel), one given 0 the marker's own image point
    (the parallax of ``flatvpc run``: 14 px on exp1's camera)."""
    plant = PlantModel(marker_height_m=0.05, wheel_base_m=exp1.actuator.wheel_base_m)
    raised = dataclasses.replace(exp1, plant=plant)
    errors = {}
    for h in (0.05, 0.0):
        marker = MarkerSpec(size_m=0.05, height_m=h)
        result = run_sil(raised, tmp_path / f"log{h}.csv", duration_s=1.5, speedup=5.0,
                         marker=marker)
        assert result.ending is Ending.COMPLETED
        errors[h] = loop_metrics(result, 0.0)["detection_error_px_max"]
    assert errors[0.05] < 1.0
    assert errors[0.0] > 10.0
    assert world_marker(raised, MarkerSpec(height_m=0.03)).height_m == 0.05
    assert world_marker(exp1, MarkerSpec(height_m=0.03)).height_m == 0.03  # no [plant]: as given


def test_sil_fault_run_stops_safely_recovers_and_logs_every_period(exp1, tmp_path):
    faults = Faults(hide_marker=(4.0, 2.0), drop_link=(9.0, 1.0))
    result = run_sil(exp1, tmp_path / "log.csv", duration_s=16.0, speedup=3.0, faults=faults,
                     max_lost_steps=5)
    assert result.ending is Ending.COMPLETED
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert [int(r["k"]) for r in rows] == list(range(160))  # nothing missing
    modes = [r["mode"] for r in rows]
    hidden = modes[40:60]
    assert hidden[:5] == [Mode.COASTING.value] * 5  # internal model for 5 periods
    assert set(hidden[5:]) == {Mode.STOPPED.value}  # then a stop
    assert all(float(r["v_cmd_mps"]) == 0.0 and float(r["w_cmd_radps"]) == 0.0 for r in rows[45:60])
    down = [k for k, mode in enumerate(modes) if mode == Mode.LINK_DOWN.value]
    assert down and 88 <= down[0] <= 92 and len(down) <= 13  # about 1 s
    back = down[-1]  # the period the link came back: its command (a stop) went through
    assert "link_restored" in rows[back]["events"]
    assert float(rows[back]["v_cmd_mps"]) == 0.0 and float(rows[back]["v_exec_mps"]) == 0.0
    assert modes[back + 1] == Mode.TRACKING.value
    assert modes[-1] == Mode.TRACKING.value
    events = ";".join(r["events"] for r in rows)
    for e in ("marker_lost", "safe_stop", "resumed", "link_lost", "link_restored"):
        assert e in events
    assert result.safe_stops == 2
    err = [np.hypot(float(r["ref_u_px"]) - float(r["true_u_px"]),
                    float(r["ref_v_px"]) - float(r["true_v_px"])) for r in rows[-15:]]
    assert max(err) < 5.0  # recovered


def test_realtime_cli_writes_log_and_metrics(tmp_path):
    res = subprocess.run([sys.executable, "-m", "flatvpc.cli", "realtime", "--sim", "exp1",
                          "--duration", "3", "--speedup", "3", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    m = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("latency_ms", "jitter_ms", "overruns", "lost_frames", "safe_stops", "criterion_px"):
        assert key in m
    assert set(m["latency_ms"]) >= {"median", "p99", "max"} and "p99" in m["jitter_ms"]
    assert len((tmp_path / "log.csv").read_text().splitlines()) == 1 + 30


def test_realtime_cli_bench_needs_its_files(tmp_path):
    res = subprocess.run([sys.executable, "-m", "flatvpc.cli", "realtime", "--camera", "0",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().count("\n") == 0 and "--robot" in res.stderr


def test_calibrate_plane_cli_recovers_a_synthetic_pose(tmp_path):
    intr = Intrinsics(2500, 2500, 640, 480, 1280, 960)
    truth = Camera.from_look_at(intr, [0.25, -0.45, 0.8], [0.03, 0.01], 0.15)
    cv2.imwrite(str(tmp_path / "floor.png"), render_marker_on_floor(truth, 0.2))
    write_intrinsics_opencv(tmp_path / "cam.yaml", intr.K, np.zeros(5), 1280, 960)
    res = subprocess.run([sys.executable, "-m", "flatvpc.cli", "calibrate-plane",
                          str(tmp_path / "floor.png"), "--intrinsics", str(tmp_path / "cam.yaml"),
                          "--marker-size", "0.2", "--out", str(tmp_path / "plane.yaml")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "reprojection error" in res.stdout
    calib = read_plane(tmp_path / "plane.yaml")
    centre_err = np.linalg.norm(calib.camera_center_m - truth.center_m)
    R_err = calib.R_plane_to_cam @ truth.R_plane_to_cam.T
    angle_deg = np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)))
    assert centre_err < 1e-3 and angle_deg < 0.1


def test_calibrate_plane_cli_without_marker_is_one_line_error(tmp_path):
    cv2.imwrite(str(tmp_path / "empty.png"), np.full((480, 640, 3), 128, np.uint8))
    write_intrinsics_opencv(tmp_path / "cam.yaml", Intrinsics(800, 800, 320, 240).K, np.zeros(5), 640, 480)
    res = subprocess.run([sys.executable, "-m", "flatvpc.cli", "calibrate-plane",
                          str(tmp_path / "empty.png"), "--intrinsics", str(tmp_path / "cam.yaml"),
                          "--marker-size", "0.2", "--out", str(tmp_path / "plane.yaml")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.startswith("flatvpc: error:") and res.stderr.count("\n") == 1


@pytest.mark.parametrize("window", [["0", "-1"], ["-2", "1"]])
def test_realtime_cli_rejects_bad_fault_windows(tmp_path, window):
    res = subprocess.run([sys.executable, "-m", "flatvpc.cli", "realtime", "--sim", "exp1",
                          "--drop-link", *window, "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.startswith("flatvpc: error: --drop-link")
    assert res.stderr.count("\n") == 1


def test_bench_command_end_to_end_with_a_recorded_video_and_the_pty_robot(tmp_path):
    """The real-bench path of 'flatvpc realtime': frames from an image sequence through
    cv2.VideoCapture, the calibration files, and the Khepera driver on the emulator's pty."""
    from flatvpc.realtime.emulator import KheperaEmulator

    cam, x = _recorded_bench(tmp_path, 40)
    uv0 = cam.project(x[:2])
    t = np.arange(0.0, 5.0, 0.1)
    with (tmp_path / "traj.csv").open("w") as fh:
        fh.write("t,u_px,v_px\n")
        for ti in t:
            fh.write(f"{ti},{uv0[0] + 4.0 * ti},{uv0[1]}\n")
    with KheperaEmulator(x) as robot:
        res = subprocess.run([sys.executable, "-m", "flatvpc.cli", "realtime",
                              "--camera", str(tmp_path / "frames" / "%03d.png"),
                              "--robot", robot.port, "--intrinsics", str(tmp_path / "cam.yaml"),
                              "--plane", str(tmp_path / "plane.yaml"),
                              "--trajectory", str(tmp_path / "traj.csv"), "--theta0-deg", "17.19",
                              "--duration", "2", "--out", str(tmp_path / "out")],
                             capture_output=True, text=True, timeout=120)
        received = list(robot.received)
    assert res.returncode == 0, res.stderr
    rows = list(csv.DictReader((tmp_path / "out" / "log.csv").open()))
    assert len(rows) == 20 and all(r["found"] == "1" for r in rows[:10])
    speed = [c for c in received if c.startswith(b"D,")]
    assert len(speed) >= 20 and speed[-1] == b"D,0,0\r"  # commands sent, then the final stop
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["ending"] == "completed" and m["steps"] == 20


def test_a_real_bench_set_up_from_a_scenario_file_runs_its_controller(tmp_path):
    """``realtime --scenario``: the scenario's controller (Nc = 3, rate limits, a forbidden
    area) and its own reference kind, on the bench path (the camera a recorded MP4 video,
    the robot the emulator's pty)."""
    from flatvpc.realtime.emulator import KheperaEmulator
    from flatvpc.sim import scenario as S

    _, x = _recorded_bench(tmp_path, 30)
    video = cv2.VideoWriter(str(tmp_path / "camera.mp4"), cv2.VideoWriter.fourcc(*"mp4v"),
                            10.0, (640, 480))  # the camera is a video file
    for i in range(30):
        video.write(cv2.imread(str(tmp_path / "frames" / f"{i:03d}.png")))
    video.release()
    text = S.shipped_text("exp3")
    assert "Nc = 1\n" in text
    text = text.replace("Nc = 1\n", "Nc = 3\ndv_max_mps = 0.05\ndw_max_radps = 1.0\n", 1)
    path = tmp_path / "bench.toml"
    path.write_text(text)
    sc = S.load(str(path))
    assert sc.config.horizon.Nc == 3 and sc.config.limits.forbidden
    with KheperaEmulator(x) as robot:
        res = subprocess.run([sys.executable, "-m", "flatvpc.cli", "realtime",
                              "--camera", str(tmp_path / "camera.mp4"),
                              "--robot", robot.port, "--intrinsics", str(tmp_path / "cam.yaml"),
                              "--plane", str(tmp_path / "plane.yaml"), "--scenario", str(path),
                              "--duration", "1.5", "--out", str(tmp_path / "out")],
                             capture_output=True, text=True, timeout=120)
        received = list(robot.received)
    assert res.returncode == 0, res.stderr
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["scenario"] == "exp3" and m["controller"] == "flat" and m["steps"] == 15
    assert m["lost_frames"] == 0  # the marker seen in every frame of the video
    rows = list(csv.DictReader((tmp_path / "out" / "log.csv").open()))
    ref0 = sc.reference(np.array([0.0]))[0]
    assert float(rows[0]["ref_u_px"]) == pytest.approx(ref0[0])  # the scenario's reference
    v = [float(r["v_cmd_mps"]) for r in rows]
    executed = [0.0, *(float(r["v_exec_mps"]) for r in rows[:-1])]  # the rate limit's base
    assert max(abs(b - a) for a, b in zip(executed, v, strict=True)) <= 0.05 + 1e-9
    assert received[-1] == b"D,0,0\r"


def _recorded_bench(tmp_path, frames: int):
    """A bench's files: ``frames`` recorded images of the robot at rest (frames/NNN.png),
    the calibration files (cam.yaml, plane.yaml); the camera and the posture."""
    from scipy.spatial.transform import Rotation

    from flatvpc.realtime.calibration import PlaneCalibration, write_plane
    from flatvpc.realtime.vision import MarkerSpec, SyntheticRenderer

    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 0.5])
    x = np.array([0.0, 0.5, 0.3])
    renderer = SyntheticRenderer(cam, MarkerSpec(size_m=0.05, height_m=0.03), noise_std=1.0,
                                 rng=np.random.default_rng(0))
    (tmp_path / "frames").mkdir()
    for i in range(frames):
        cv2.imwrite(str(tmp_path / "frames" / f"{i:03d}.png"), renderer.render(x))
    write_intrinsics_opencv(tmp_path / "cam.yaml", cam.intrinsics.K, np.zeros(5), 640, 480)
    rvec = Rotation.from_matrix(cam.R_plane_to_cam).as_rotvec()
    write_plane(tmp_path / "plane.yaml", PlaneCalibration(rvec, cam.T_plane_to_cam_m.copy(), 0.0))
    return cam, x


def test_a_bench_scenarios_floor_reference_is_seen_through_the_bench_camera(tmp_path):
    """A floor path of the scenario file is drawn through the bench's calibrated camera,
    not through the file's simulated one (no device is opened to tell)."""
    from flatvpc.cli import build_parser
    from flatvpc.cli_realtime import _bench_files
    from flatvpc.realtime.calibration import camera_from_files
    from flatvpc.sim import references as refs
    from flatvpc.sim import scenario as S

    _recorded_bench(tmp_path, 1)
    text = S.shipped_text("bench")
    start = text.index("\n[reference]") + 1
    end = text.index("\n[controller]") + 1
    path = tmp_path / "bench.toml"
    text = text[:start] + '[reference]\nkind = "floor_circle"\ncenter_m = [0.0, 0.5]\n' \
        'radius_m = 0.15\nspeed_mps = 0.05\n\n' + text[end:]
    assert "position_m = [0.0, -1.2, 1.5]" in text  # the file's simulated camera, moved
    path.write_text(text.replace("position_m = [0.0, -1.2, 1.5]", "position_m = [0.3, -1.0, 1.4]"))
    args = build_parser().parse_args([
        "realtime", "--camera", "0", "--robot", "/dev/null", "--intrinsics",
        str(tmp_path / "cam.yaml"), "--plane", str(tmp_path / "plane.yaml"),
        "--scenario", str(path), "--duration", "2"])
    files, info, duration = _bench_files(args)
    assert info.scenario == "bench" and info.Te_s == 0.1
    camera = camera_from_files(tmp_path / "cam.yaml", tmp_path / "plane.yaml")
    expected = refs.floor_circle(camera, [0.0, 0.5], 0.15, 0.05)
    t = np.linspace(0.0, 2.0, 5)
    np.testing.assert_allclose(files.reference(t), expected(t), atol=1e-9)
    assert not np.allclose(files.reference(t), S.load(str(path)).reference(t), atol=1.0)
    assert files.config is not None and files.config.horizon.Nc == 3 and duration == 2.0


@pytest.mark.parametrize("option", ["--mcap", "--video"])
def test_a_bench_recording_onto_a_full_disk_keeps_the_log_and_metrics(tmp_path, capsys,
                                                                      monkeypatch, option):
    """Issue 23 case 11, before: on a bench (the emulator's pty), ``--mcap`` or ``--video``
    onto a full disk lost the log and the metrics, and the run exited 2. Now the recording
    is dropped (its file removed), the loop goes on, the robot is stopped as always, the
    folder keeps log.csv and metrics.json, one line names the option, exit 1 (a fault)."""
    from flatvpc import cli
    from flatvpc.realtime.emulator import KheperaEmulator
    from tests.report.full_disk import full_mcap, truncated_video

    full_mcap(monkeypatch) if option == "--mcap" else truncated_video(monkeypatch)
    cam, x = _recorded_bench(tmp_path, 20)
    uv0 = cam.project(x[:2])
    (tmp_path / "traj.csv").write_text("t,u_px,v_px\n" + "".join(
        f"{t:.1f},{uv0[0] + 4.0 * t},{uv0[1]}\n" for t in np.arange(0.0, 3.0, 0.1)))
    out = tmp_path / "out"
    with KheperaEmulator(x) as robot:
        code = cli.main(["realtime", "--camera", str(tmp_path / "frames" / "%03d.png"),
                         "--robot", robot.port, "--intrinsics", str(tmp_path / "cam.yaml"),
                         "--plane", str(tmp_path / "plane.yaml"), "--trajectory",
                         str(tmp_path / "traj.csv"), "--theta0-deg", "17.19", "--duration",
                         "1", "--quiet", option, "--out", str(out)])
        received = list(robot.received)
    cap = capsys.readouterr()
    assert code == 1, cap.err
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"flatvpc: fault: {option}: "), err
    name = "run.mcap" if option == "--mcap" else "video.mp4"
    assert name in err[0] and not (out / name).exists()
    m = json.loads((out / "metrics.json").read_text())
    assert m["ending"] == "completed" and m["steps"] == 10 and m["stop_acknowledged"]
    assert m["recording_errors"] == [err[0].removeprefix("flatvpc: fault: ")]
    assert len((out / "log.csv").read_text().splitlines()) == 1 + 10
    assert received[-1] == b"D,0,0\r"  # the final stop reached the robot
