"""``flatvpc run --video --gif``: a frame per step of the image plane, read back."""

from __future__ import annotations

import pytest

cv2 = pytest.importorskip("cv2")

from PIL import Image  # noqa: E402

from flatvpc import cli  # noqa: E402
from tests.helpers import assert_needs_extra  # noqa: E402
from tests.report.full_disk import full_gif, truncated_video  # noqa: E402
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


# ------------------------------------------------------------------ recordings fail safe
def _report_kept(out, *absent):
    """The run's own outputs are in place, the failed recordings are not."""
    assert (out / "metrics.json").is_file() and (out / "log.csv").is_file()
    assert (out / "image_plane.png").is_file()
    for name in absent:
        assert not (out / name).exists(), name
    assert not list(out.parent.glob(f".{out.name}.*"))  # no temporary folder left


def test_a_truncated_video_fails_the_run_in_one_line_naming_video(tmp_path, capsys,
                                                                  monkeypatch):
    # issue 23 case 9, before: exit 0 and "wrote ... video.mp4", the file unplayable
    truncated_video(monkeypatch)
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--video", "--out", str(out),
                     "--quiet"]) == 1
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flatvpc: fault: --video: ") and \
        "video.mp4" in err[0], err
    assert "video.mp4" not in cap.out and "metrics.json" in cap.out
    _report_kept(out, "video.mp4")


def test_a_gif_onto_a_full_disk_keeps_the_run_and_says_so_in_one_line(tmp_path, capsys,
                                                                      monkeypatch):
    # issue 23 case 12, before: exit 2 "--out: ... nothing was written": the whole run gone
    full_gif(monkeypatch)
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--gif", "--video", "--out",
                     str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--gif: " in err[0] and "No space left on device" in err[0], err
    _report_kept(out, "video.gif")
    cap = cv2.VideoCapture(str(out / "video.mp4"))  # the other recording is whole
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 10


def _never_simulated(monkeypatch):
    """Any simulation is an error: a check that must come first did not."""
    import flatvpc.report.outputs as outputs

    def simulate(*args, **kwargs):
        raise RuntimeError("simulated before the options were checked")

    monkeypatch.setattr(outputs, "simulate", simulate)


def test_a_gif_too_long_for_memory_is_refused_before_the_run(tmp_path, capsys, monkeypatch):
    # issue 23 case 12, before: 6000 steps ran 134 s, then "out of memory", nothing kept
    _never_simulated(monkeypatch)
    assert cli.main(["run", str(short_exp1(tmp_path, 600.0)), "--gif", "--out",
                     str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flatvpc: error: --gif: 6000 frames"), err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("option", ["--video", "--gif"])
def test_a_camera_too_big_for_a_video_is_refused_before_the_run(tmp_path, capsys,
                                                                monkeypatch, option):
    # issue 23 case 13, before: a 100,000 px camera ran, then "out of memory"
    _never_simulated(monkeypatch)
    path = short_exp1(tmp_path, 1.0)
    text = path.read_text()
    path.write_text(text.replace("width_px = 640", "width_px = 100000"))
    assert cli.main(["run", str(path), option, "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"flatvpc: error: {option}: ") and \
        "100080x560 px" in err[0], err
    assert not (tmp_path / "o").exists()
