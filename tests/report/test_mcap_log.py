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
            "/controller/step": "flatvpc.Step"}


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


def test_run_live_serves_the_runs_channels_on_localhost_at_real_time(tmp_path, capsys):
    import time

    t0 = time.monotonic()
    assert cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--live", "--live-port", "0",
                     "--out", str(tmp_path / "o"), "--quiet"]) == 0
    lines = capsys.readouterr().out.splitlines()
    live = [line for line in lines if line.startswith("live view: ws://127.0.0.1:")]
    assert len(live) == 1 and "replaying the run at real time, 1 s" in live[0]
    assert time.monotonic() - t0 >= 0.9  # ten steps of 0.1 s, paced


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
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--live", "--live-port", "0",
                     "--out", str(out), "--quiet"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted by SIGINT during the live view" in err[0], err
    assert "nothing was written" not in err[0] and str(out) in err[0]
    assert json.loads((out / "metrics.json").read_text())["steps"] == 10
