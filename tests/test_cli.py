import subprocess
import sys

import numpy as np
import pytest

from flatvpc import __version__
from flatvpc.cli import main


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert __version__ in capsys.readouterr().out
    assert main([]) == 0
    assert "demo" in capsys.readouterr().out


def test_demo_prints_image_of_path_and_flatness_check(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the demo writes ./flatvpc-demo
    assert main(["demo", "--quiet"]) == 0
    assert (tmp_path / "flatvpc-demo" / "exp3" / "metrics.json").is_file()
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line[:2].strip().isdigit()]
    assert len(rows) == 8
    assert all(0 < float(r[5]) < 640 and 0 < float(r[6]) < 480 for r in rows)
    assert "v = 0.200000 m/s, w = 0.500000 rad/s" in out


def test_console_script_runs_without_traceback():
    res = subprocess.run([sys.executable, "-m", "flatvpc.cli", "nonsense"], capture_output=True,
                         text=True)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("args", [
    ["realtime", "--sim", "exp1", "--duration", "1"],
    ["calibrate-plane", "img.png", "--intrinsics", "cam.yaml", "--marker-size", "0.1",
     "--out", "plane.yaml"],
    ["calibrate-camera", "a.png", "b.png", "c.png", "--board", "chessboard:9x6:0.025",
     "--out", "cam.yaml"]])
def test_without_the_realtime_extra_its_commands_say_so_in_one_line(args, tmp_path):
    """As after the first Quick-start line only (OpenCV missing): one line naming the
    extra, exit 2, nothing written."""
    from tests.helpers import assert_needs_extra

    assert_needs_extra("cv2", "realtime", args, tmp_path)


def test_the_live_status_line_says_the_period_error_latency_overruns_and_link() -> None:
    from flatvpc.cli_realtime import LiveStatus

    row = {"k": 9, "ref_u_px": 103.0, "ref_v_px": 204.0, "meas_u_px": 100.0,
           "meas_v_px": 200.0, "latency_ms": 8.26, "v_exec_mps": 0.1, "mode": "tracking",
           "overrun": 1}
    assert LiveStatus.line(row, 400, 2) == ("period 10/400  error 5.0 px  latency 8.3 ms  "
                                            "overruns 2 (20.0 %)  tracking  link ok")
    lost = {**row, "meas_u_px": float("nan"), "v_exec_mps": float("nan"), "mode": "link_down"}
    assert LiveStatus.line(lost, 400, 2).endswith("error marker lost  latency 8.3 ms  "
                                                  "overruns 2 (20.0 %)  link_down  LINK DOWN")
    from flatvpc.realtime.loop import PeriodRecord

    status = LiveStatus(400, enabled=True)  # the tests' stderr is no terminal: no live line
    status(PeriodRecord(row, None, np.zeros((0, 2))))
    assert status.overruns == 1 and status._live is None
    status.close()
