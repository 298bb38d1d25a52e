"""``flatvpc realtime --video --mcap``: the software-in-the-loop rig's camera frames in the
video and in the MCAP, read back."""

from __future__ import annotations

import pytest

cv2 = pytest.importorskip("cv2")
pytest.importorskip("foxglove")
import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from flatvpc import cli  # noqa: E402
from flatvpc.realtime.loop import PeriodRecord  # noqa: E402
from tests.report.test_video import read_mp4  # noqa: E402


def test_realtime_records_the_annotated_frames_and_an_mcap_with_the_camera(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["realtime", "--sim", "exp1", "--duration", "2", "--speedup", "4",
                     "--video", "--mcap", "--out", str(out)]) == 0
    wrote = capsys.readouterr().out.strip().splitlines()[-1]  # before: log.csv and metrics only
    assert wrote.startswith(f"wrote {out}/log.csv, metrics.json, ") and \
        wrote.endswith(", realtime.png, video.mp4, run.mcap"), wrote
    info, boxes, frames = read_mp4(out / "video.mp4")  # issue 22 point 7: h264, not mpeg4
    assert info == {"codec": "h264", "pix_fmt": "yuv420p", "fps": 10.0}
    assert boxes.index("moov") < boxes.index("mdat")
    assert len(frames) == 20 and frames[0].shape == (480, 640, 3)
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        counts = {c.topic: (s.schemas[c.schema_id].name, s.statistics.channel_message_counts[c.id])
                  for c in s.channels.values()}
        jpeg = next(m for _, c, m in reader.iter_messages(topics=["/camera/image"]))
    assert counts == {"/camera/image": ("foxglove.CompressedImage", 20),
                      "/image/measured": ("foxglove.Point2", 20),
                      "/image/reference": ("foxglove.Point2", 20),
                      "/image/annotations": ("foxglove.ImageAnnotations", 20),
                      "/loop/period": ("flatvpc.Period", 20),
                      "/controller/command": ("flatvpc.Command", 20),
                      "/camera/calibration": ("foxglove.CameraCalibration", 20),
                      "/tf": ("foxglove.FrameTransforms", 20)}
    assert b"\xff\xd8" in jpeg.data  # a JPEG inside the CompressedImage message
    # the log holds each period's predicted horizon: Np = 10 "u v" pairs, finite pixels
    import csv

    rows = list(csv.DictReader((out / "log.csv").open()))
    pairs = [[float(x) for x in p.split()] for p in rows[5]["predicted_px"].split(";")]
    assert len(pairs) == 10 and all(len(p) == 2 and all(abs(x) < 2000 for x in p)
                                    for p in pairs)


def test_realtime_live_serves_on_localhost_and_says_where(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["realtime", "--sim", "exp1", "--duration", "1", "--speedup", "4",
                     "--live", "--live-port", "0", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("live view: ws://127.0.0.1:") and "Foxglove" in lines[0]
    assert int(lines[0].split("ws://127.0.0.1:")[1].split()[0]) > 0


def test_a_busy_live_port_fails_before_the_run_is_simulated(tmp_path, capsys, monkeypatch):
    # issue 23 case 14, before: the run was simulated and written, then the port refused
    import foxglove

    import flatvpc.report.outputs as outputs

    simulated = []
    monkeypatch.setattr(outputs, "simulate", lambda *a, **k: simulated.append(a) or 1 / 0)
    busy = foxglove.start_server(host="127.0.0.1", port=0, context=foxglove.Context())
    try:
        assert cli.main(["run", "exp1", "--live", "--live-port", str(busy.port), "--out",
                         str(tmp_path / "o"), "--quiet"]) == 2
    finally:
        busy.stop()
    err = capsys.readouterr().err.strip().splitlines()
    # one line naming the option, and nothing simulated or written (this test also stands
    # for the earlier one that checked the line alone)
    assert len(err) == 1 and "--live-port: cannot serve on 127.0.0.1:" in err[0], err
    assert simulated == [] and not (tmp_path / "o").exists()


def _record(k: int, image):
    row = {"k": k, "t_s": 0.1 * k, "latency_ms": 5.0, "lateness_ms": 0.1, "overrun": 0,
           "meas_u_px": 300.0, "meas_v_px": 200.0, "ref_u_px": 310.0, "ref_v_px": 205.0,
           "v_cmd_mps": 0.1, "w_cmd_radps": 0.2, "v_exec_mps": 0.1, "w_exec_radps": 0.2,
           "mode": "tracking"}
    return PeriodRecord(row, image, np.array([[300.0, 200.0], [305.0, 201.0]]))


@pytest.mark.parametrize("how", ["deadline", "signal"])
def test_a_viewer_that_stops_reading_never_holds_up_the_recording_or_its_end(tmp_path,
                                                                             monkeypatch, how):
    """Issue 23 case 4, before: after the last period ``realtime --live`` hung in the live
    server's stop until the viewer disconnected, deaf to SIGINT, SIGTERM and SIGHUP. Here
    the viewer subscribes to every channel, then never reads: 60 frames of noise (about
    15 MB of JPEG) back its socket up. Each period's recording must return at once (the
    server drops what the viewer cannot take), and the end must come while the viewer is
    still connected and unread: at the stop's deadline, or at once after a signal."""
    import fcntl
    import struct
    import termios
    import threading

    import flatvpc.report.mcap_log as mcap_log
    from flatvpc.report.recording import RealtimeRecorder
    from tests.helpers import finishes
    from tests.report.viewer_client import stalled_viewer

    if how == "signal":  # a deadline no test would wait for: only the signal ends the wait
        monkeypatch.setattr(mcap_log, "LIVE_STOP_DEADLINE_S", 600.0)
    recorder = RealtimeRecorder(tmp_path, 0.1, video=False, mcap=False, live=True,
                                live_port=0)
    port = int(str(recorder.live_address).rsplit(":", 1)[1])
    subscribed, done = threading.Event(), threading.Event()
    state: dict[str, int] = {}

    def viewer() -> None:
        sock = stalled_viewer(port, 6)
        subscribed.set()
        done.wait(60)  # the safety net: a hung test is released after a minute
        state["unread"] = struct.unpack("i", fcntl.ioctl(sock, termios.FIONREAD, b"\0" * 4))[0]
        sock.close()

    thread = threading.Thread(target=viewer, daemon=True)
    thread.start()
    try:
        assert subscribed.wait(30)
        rng = np.random.default_rng(0)
        noise = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        for k in range(60):
            finishes(lambda k=k: recorder(_record(k, np.roll(noise, k, axis=1))), join_s=10)
        stopped = finishes(lambda: recorder.close(interrupted=lambda: how == "signal"),
                           join_s=10)
        assert stopped is None and thread.is_alive()  # the viewer is still connected
    finally:
        done.set()
        thread.join(10)
    assert state["unread"] > 0  # data was waiting for it, never read


def test_realtime_video_of_a_camera_too_big_is_refused_before_anything_runs(tmp_path, capsys):
    # issue 23 case 13 for realtime: the frames of a 100,000 px camera are never rendered
    from flatvpc.sim import scenario as S

    path = tmp_path / "big.toml"
    path.write_text(S.shipped_text("exp1").replace("width_px = 640", "width_px = 100000"))
    assert cli.main(["realtime", "--sim", str(path), "--duration", "1", "--video", "--out",
                     str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flatvpc: error: --video: the camera's frame, "
                                               "100000x480 px"), err
    assert not (tmp_path / "o").exists()
