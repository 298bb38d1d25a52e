"""``flatvpc run --video --gif``: a frame per step of the image plane, read back."""

from __future__ import annotations

import pytest

cv2 = pytest.importorskip("cv2")

from PIL import Image  # noqa: E402

from flatvpc import cli  # noqa: E402
from tests.helpers import assert_needs_extra  # noqa: E402
from tests.test_cli_sim import short_exp1  # noqa: E402


def test_run_writes_a_video_and_a_gif_with_a_frame_per_step(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 3.0)), "--video", "--gif", "--out",
                     str(out), "--quiet"]) == 0
    assert "video.mp4, video.gif" in capsys.readouterr().out
    cap = cv2.VideoCapture(str(out / "video.mp4"))
    frames = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames += 1
        assert frame.shape == (480 + 80, 640 + 80, 3)
    assert frames == 30 and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(10.0)
    gif = Image.open(out / "video.gif")
    assert gif.n_frames == 30 and gif.info["duration"] == 100 and gif.info["loop"] == 0


def test_without_opencv_the_video_says_which_extra_and_nothing_runs(tmp_path):
    assert_needs_extra("cv2", "realtime", ["run", "exp1", "--gif", "--out", "o", "--quiet"],
                       tmp_path)
