"""``flatvpc run --mcap``: the MCAP log read back with the mcap reader."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("foxglove")
from mcap.reader import make_reader

from flatvpc import cli
from flatvpc.report.mcap_log import write_run_mcap
from flatvpc.sim import scenario as S
from flatvpc.sim.runner import simulate
from tests.helpers import assert_needs_extra
from tests.test_cli_sim import short_exp1

EXPECTED = {"/image/reference": "foxglove.Point2", "/image/process": "foxglove.Point2",
            "/image/measured": "foxglove.Point2", "/image/model": "foxglove.Point2",
            "/image/annotations": "foxglove.ImageAnnotations",
            "/controller/command": "flatvpc.Command", "/controller/error": "flatvpc.Error",
            "/controller/step": "flatvpc.Step",
            "/camera/calibration": "foxglove.CameraCalibration", "/tf": "foxglove.FrameTransforms"}


def _summary(path):
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return {c.topic: (s.schemas[c.schema_id].name, s.statistics.channel_message_counts[c.id])
            for c in s.channels.values()}


def test_run_writes_an_mcap_with_a_message_per_step_on_every_channel(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 3.0)), "--mcap", "--out", str(out),
                     "--quiet"]) == 0
    assert "run.mcap" in capsys.readouterr().out
    assert _summary(out / "run.mcap") == {t: (name, 30) for t, name in EXPECTED.items()}


def test_the_json_channels_hold_the_logs_numbers_in_strict_json(tmp_path):
    """Lost measurements are left out of /image/measured; the JSON is strict (null, never
    NaN) and its numbers are the run's."""
    sc = S.load_shipped("exp1")
    sc = replace(sc, spec=sc.spec.model_copy(update={"duration_s": 2.0}),
                 measurement=replace(sc.measurement, dropout_prob=0.3))
    log = simulate(sc)
    counts = write_run_mcap(tmp_path / "run.mcap", log, start_ns=10**18)
    lost = int(np.isnan(log.measured_px[:, 0]).sum())
    assert lost > 0 and counts["/image/measured"] == 20 - lost
    commands = []
    with open(tmp_path / "run.mcap", "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=["/controller/command"]):
            assert channel.message_encoding == "json"
            commands.append(json.loads(message.data, parse_constant=lambda c: 1 / 0))
            assert message.log_time == 10**18 + round(1e8 * (len(commands) - 1))
    np.testing.assert_allclose([c["v_mps"] for c in commands], log.u[:, 0])
    assert _summary(tmp_path / "run.mcap")["/controller/step"] == ("flatvpc.Step", 20)


def test_without_the_viewer_extra_mcap_says_so_in_one_line(tmp_path):
    assert_needs_extra("foxglove", "viewer", ["run", "exp1", "--mcap", "--out", "o", "--quiet"],
                       tmp_path)


def test_an_mcap_onto_a_full_disk_is_one_line_naming_mcap_and_keeps_the_run(
        tmp_path, capsys, monkeypatch):
    # issue 23 case 10, before: an internal error after 240 lines of the SDK's log, and the
    # whole run discarded
    from tests.report.full_disk import full_mcap

    full_mcap(monkeypatch)
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 3.0)), "--mcap", "--out", str(out),
                     "--quiet"]) == 1
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flatvpc: fault: --mcap: "), err
    assert "run.mcap" in err[0] and "No space left on device" in err[0]
    assert (out / "metrics.json").is_file() and (out / "log.csv").is_file()
    assert not (out / "run.mcap").exists() and "run.mcap" not in cap.out


def test_an_mcap_is_read_back_before_the_folder_is_renamed(tmp_path, monkeypatch):
    """A file the SDK closed without an error but that holds fewer messages than were
    logged (a disk that lied) is a failed recording, not a written one."""
    from flatvpc.report import readback

    with pytest.raises(readback.RecordingError, match=r"--mcap: run.mcap holds 3 of the 5"):
        sc = S.load_shipped("exp1")
        sc = replace(sc, spec=sc.spec.model_copy(update={"duration_s": 0.3}))
        log = simulate(sc)
        counts = write_run_mcap(tmp_path / "run.mcap", log)
        readback.check_mcap(tmp_path / "run.mcap", counts | {"/controller/step": 5})


def test_ctrl_c_during_the_live_replay_says_the_folder_was_written_whole(
        tmp_path, capsys, monkeypatch):
    # issue 23 case 15, before: "stopped before the outputs were complete, nothing was
    # written", though the folder was written whole
    import flatvpc.report.mcap_log as mcap_log

    def ctrl_c(_s):
        raise KeyboardInterrupt

    monkeypatch.setattr(mcap_log.time, "sleep", ctrl_c)  # the replay's pace
    monkeypatch.setattr(mcap_log, "_wait_once", lambda _event: True)  # a viewer came
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--live", "--live-port", "0",
                     "--out", str(out), "--quiet"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted by SIGINT during the live view" in err[0], err
    assert "nothing was written" not in err[0] and str(out) in err[0]
    assert json.loads((out / "metrics.json").read_text())["steps"] == 10


# --- issue 22, points 5 and 10: the live view and the recordings ---

def _live_run(tmp_path, monkeypatch, delay_s: float, extra=(), commands: int = 10):
    """``run --live`` on a 1 s run, its viewer connected ``delay_s`` after the server is up
    (a thread that waits for the server, not a guess); the messages the viewer received."""
    import threading
    import time

    import flatvpc.report.mcap_log as mcap_log
    from tests.report.viewer_client import handshake, messages, subscribe_all

    started: list = []
    real = mcap_log.start_live
    monkeypatch.setattr(mcap_log, "start_live", lambda port: started.append(real(port)) or started[-1])
    got: list = []

    def viewer() -> None:
        deadline = time.monotonic() + 30
        while not started and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(delay_s)  # the viewer is late: this delay is what the test is about
        sock, status, rest = handshake(started[0].server.port)
        assert " 101 " in status
        reader, topics = subscribe_all(sock, rest, 10)
        got.append(time.monotonic())
        for topic, log_ns, data in messages(reader, topics):
            if topic == "/controller/command":
                got.append((log_ns, json.loads(data)))
                if len(got) == 1 + commands:
                    break
        sock.close()

    thread = threading.Thread(target=viewer, daemon=True)
    thread.start()
    code = cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--live", "--live-port", "0",
                     "--out", str(tmp_path / "o"), "--quiet", *extra])
    thread.join(30)
    return code, got


def test_a_viewer_5_s_late_receives_the_run_from_t_0(tmp_path, capsys, monkeypatch):
    """Before: the replay started as the server did, a late viewer saw only its end. Now
    ``--live`` waits for a viewer: one 2 s late (as good as 5 s: the replay waits either
    way) gets every step, from k = 0, 0.1 s of log time apart."""
    code, got = _live_run(tmp_path, monkeypatch, 2.0)
    assert code == 0
    line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("live view: ")]
    assert len(line) == 1 and "waiting for a viewer (Ctrl-C ends the wait)" in line[0]
    assert "replaying the run at real time, 1 s" in line[0]
    stamps = [t for t, _ in got[1:]]
    assert len(stamps) == 10
    np.testing.assert_allclose(np.diff(stamps), 1e8, atol=1e3)
    log = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert log["steps"] == 10
    import csv

    rows = list(csv.DictReader((tmp_path / "o" / "log.csv").open()))
    first = got[1][1]
    assert first["v_mps"] == pytest.approx(float(rows[0]["v_mps"]))  # k = 0: t = 0


def test_live_loop_replays_the_run_again(tmp_path, monkeypatch, capsys):
    """``--live-loop``: after the last step, the run again from k = 0 (the viewer reads 11
    commands of a 10-step run; the 11th is the first's), until Ctrl-C."""
    import flatvpc.report.mcap_log as mcap_log

    passes: list = []
    real = mcap_log.log_run

    def counted(*a, **k):
        if len(passes) == 2:
            raise KeyboardInterrupt
        passes.append(1)
        return real(*a, **k)

    monkeypatch.setattr(mcap_log, "log_run", counted)
    code, got = _live_run(tmp_path, monkeypatch, 0.0, ["--live-loop"], commands=11)
    assert code == 130 and len(passes) == 2
    assert "in a loop until Ctrl-C" in capsys.readouterr().out
    assert len(got) == 12, got
    (t1, c1), (t11, c11) = got[1], got[11]
    assert c11 == c1 and t11 - t1 >= 1e9 - 1e7  # the same step, a pass of 1 s later


def test_ctrl_c_while_waiting_for_a_viewer_ends_cleanly(tmp_path, capsys, monkeypatch):
    import flatvpc.report.mcap_log as mcap_log

    def ctrl_c(_event):
        raise KeyboardInterrupt

    monkeypatch.setattr(mcap_log, "_wait_once", ctrl_c)
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--live", "--live-port", "0",
                     "--out", str(out), "--quiet"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted by SIGINT during the live view" in err[0], err
    assert json.loads((out / "metrics.json").read_text())["steps"] == 10


@pytest.mark.parametrize(("offered", "accepted"), [
    ("foxglove.sdk.v1", True),
    ("foxglove.websocket.v1", False),
    ("foxglove.websocket.v1, foxglove.sdk.v1", True)])
def test_the_live_view_speaks_foxglove_sdk_v1_only(offered, accepted):
    """The SDK's handshake takes ``foxglove.sdk.v1`` (also when offered beside the old
    name, as the Foxglove app and Lichtblick >= 1.22 do) and refuses ``foxglove.websocket.v1``
    alone with HTTP 400: it cannot be configured (docs/viewer.md says which apps connect)."""
    from flatvpc.report.mcap_log import LIVE_SUBPROTOCOL, start_live, stop_live_server
    from tests.report.viewer_client import handshake

    live = start_live(0)
    try:
        sock, status, _ = handshake(live.server.port, offered)
        sock.close()
    finally:
        stop_live_server(live.server)
    first = status.split("\r\n")[0]
    if accepted:
        assert " 101 " in first and f"sec-websocket-protocol: {LIVE_SUBPROTOCOL}" in status.lower()
    else:
        assert " 400 " in first


def test_the_sdks_log_goes_to_logging_not_the_terminal(caplog):
    """A viewer that drops its connection is an ERROR line of the SDK's; before, Python's
    last-resort handler printed it on stderr. Now it is a DEBUG record of flatvpc.viewer,
    and the SDK's loggers do not propagate to the root (whose last resort printed it)."""
    import logging
    import time

    from flatvpc.report.mcap_log import start_live, stop_live_server
    from tests.report.viewer_client import handshake

    caplog.set_level(logging.DEBUG)
    live = start_live(0)
    try:
        sock, _, _ = handshake(live.server.port)
        sock.setsockopt(__import__("socket").SOL_SOCKET, __import__("socket").SO_LINGER,
                        b"\1\0\0\0\0\0\0\0")  # a reset, as a closed tab
        sock.close()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(
                r.name == "flatvpc.viewer" and "Connection reset" in r.getMessage()
                for r in caplog.records):
            time.sleep(0.02)
    finally:
        stop_live_server(live.server)
    ours = [r for r in caplog.records if r.name == "flatvpc.viewer"
            and "Connection reset" in r.getMessage()]
    assert ours and all(r.levelno == logging.DEBUG for r in ours)
    sdk = logging.getLogger("foxglove")
    assert not sdk.propagate and sdk.handlers  # its records stop at flatvpc's handler


def _validate_every_json_message(path):
    """Each JSON message of ``path`` against its channel's JSON schema (jsonschema when
    installed, else the schema's pydantic model); the JSON messages per topic."""
    from flatvpc.report.mcap_schemas import MODELS, schema_json

    try:
        import jsonschema
    except ImportError:
        jsonschema = None
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding != "json":
                continue
            doc = json.loads(schema.data)
            assert schema.data == schema_json(MODELS[channel.topic])
            row = json.loads(message.data, parse_constant=lambda c: 1 / 0)
            if jsonschema is not None:
                jsonschema.validate(row, doc)
            MODELS[channel.topic].model_validate(row, strict=True)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def test_the_schemas_come_from_the_models_and_declare_missing_values_nullable():
    from flatvpc.report.mcap_schemas import MODELS

    doc = MODELS["/controller/command"].model_json_schema()
    assert doc["properties"]["v_exec_mps"]["anyOf"] == [{"type": "number"}, {"type": "null"}]
    doc = MODELS["/loop/period"].model_json_schema()
    assert doc["properties"]["k"]["type"] == "integer"


def test_every_message_of_a_realtime_mcap_with_a_dropped_link_validates(tmp_path, capsys):
    """Issue 22 point 10, before: null v_exec/w_exec (the link down) where the hand-built
    schema declared a number."""
    out = tmp_path / "o"
    assert cli.main(["realtime", "--sim", "exp1", "--duration", "1.5", "--speedup", "4",
                     "--drop-link", "0.3", "0.5", "--mcap", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    nulls = []
    with open(out / "run.mcap", "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["/controller/command"]):
            nulls.append(json.loads(m.data)["v_exec_mps"] is None)
    assert any(nulls)  # the link did drop: the case that broke the schema
    counts = _validate_every_json_message(out / "run.mcap")
    assert counts == {"/loop/period": 15, "/controller/command": 15}


def test_every_message_of_a_run_mcap_validates_and_the_camera_is_in_it(tmp_path):
    from flatvpc.report.mcap_schemas import quaternion

    sc = S.load_shipped("exp1")
    sc = replace(sc, spec=sc.spec.model_copy(update={"duration_s": 0.5}))
    log = simulate(sc)
    counts = write_run_mcap(tmp_path / "run.mcap", log, camera=sc.true_camera)
    assert _validate_every_json_message(tmp_path / "run.mcap") == {
        t: 5 for t in ("/controller/command", "/controller/error", "/controller/step")}
    summary = _summary(tmp_path / "run.mcap")
    assert summary["/camera/calibration"] == ("foxglove.CameraCalibration", 5) == (
        "foxglove.CameraCalibration", counts["/camera/calibration"])
    assert summary["/tf"] == ("foxglove.FrameTransforms", 5)
    # the pose: the quaternion rotates camera axes into the floor frame (R^T)
    R = sc.true_camera.R_plane_to_cam.T
    x, y, z, w = quaternion(R)
    Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(Rq, R, atol=1e-12)


def test_run_mcap_profile_ros2_is_read_by_rosbags(tmp_path, capsys):
    """Before: rosbags refused run.mcap ("Profile is not ros2")."""
    pytest.importorskip("rosbags")
    from rosbags.highlevel import AnyReader

    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 3.0)), "--mcap", "--mcap-profile", "ros2",
                     "--out", str(out), "--quiet"]) == 0
    assert "run.mcap" in capsys.readouterr().out
    counts: dict[str, int] = {}
    with AnyReader([out / "run.mcap"]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for c, _, raw in reader.messages():
            msg = reader.deserialize(raw, c.msgtype)
            counts[c.topic] = counts.get(c.topic, 0) + 1
            if c.topic == "/camera/camera_info":
                assert (msg.width, msg.height, msg.k[0]) == (640, 480, 800.0)
    assert types["/controller/command"] == "geometry_msgs/msg/TwistStamped"
    assert types["/tf"] == "tf2_msgs/msg/TFMessage"
    assert counts == dict.fromkeys(types, 30), counts
