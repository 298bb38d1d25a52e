"""``flatvpc realtime --video --mcap``: the software-in-the-loop rig's camera frames in the
video and in the MCAP, read back."""

from __future__ import annotations

import pytest

cv2 = pytest.importorskip("cv2")
pytest.importorskip("foxglove")
from mcap.reader import make_reader  # noqa: E402

from flatvpc import cli  # noqa: E402


def test_realtime_records_the_annotated_frames_and_an_mcap_with_the_camera(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["realtime", "--sim", "exp1", "--duration", "2", "--speedup", "4",
                     "--video", "--mcap", "--out", str(out)]) == 0
    capsys.readouterr()
    cap = cv2.VideoCapture(str(out / "video.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 20
    ok, frame = cap.read()
    assert ok and frame.shape == (480, 640, 3)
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
                      "/controller/command": ("flatvpc.Command", 20)}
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


def test_a_live_port_in_use_is_one_line_naming_the_option(tmp_path, capsys):
    import foxglove

    busy = foxglove.start_server(host="127.0.0.1", port=0, context=foxglove.Context())
    try:
        assert cli.main(["run", "exp1", "--live", "--live-port", str(busy.port), "--out",
                         str(tmp_path / "o"), "--quiet"]) == 2
    finally:
        busy.stop()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--live-port: cannot serve on 127.0.0.1:" in err[0]
