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
