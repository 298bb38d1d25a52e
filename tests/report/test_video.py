"""``flatvpc run --video --gif``: a frame per step of the image plane, read back."""

from __future__ import annotations

import pytest

cv2 = pytest.importorskip("cv2")
av = pytest.importorskip("av")

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from flatvpc import cli  # noqa: E402
from flatvpc.report.readback import RecordingError, check_mp4  # noqa: E402
from flatvpc.report.video import H264Writer, write_mp4  # noqa: E402
from tests.helpers import assert_needs_extra  # noqa: E402
from tests.report.full_disk import full_gif, full_video, truncated_video  # noqa: E402
from tests.test_cli_sim import short_exp1  # noqa: E402

MARGIN = 40  # the image plane's margin (px) around the camera's image


def read_mp4(path):
    """What a browser's decoder meets: the codec, the pixel format, the frame rate, the
    top-level boxes in order, and every frame decoded (H, W, 3)."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        ctx = stream.codec_context
        frames = [f.to_ndarray(format="bgr24") for f in container.decode(stream)]
        info = {"codec": ctx.name, "pix_fmt": ctx.pix_fmt, "fps": float(stream.average_rate)}
    data, boxes, i = path.read_bytes(), [], 0
    while i + 8 <= len(data):
        boxes.append(data[i + 4:i + 8].decode("latin-1"))
        i += int.from_bytes(data[i:i + 4], "big")
    return info, boxes, frames


def test_run_writes_a_video_and_a_gif_with_a_frame_per_step(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 3.0)), "--video", "--gif", "--out",
                     str(out), "--quiet"]) == 0
    assert "video.mp4, video.gif" in capsys.readouterr().out
    # issue 22 point 7, before: mpeg4 (FMP4), which no browser plays
    info, boxes, frames = read_mp4(out / "video.mp4")
    assert info == {"codec": "h264", "pix_fmt": "yuv420p", "fps": 10.0}
    assert boxes.index("moov") < boxes.index("mdat")  # +faststart: plays while it loads
    assert len(frames) == 30 and {f.shape for f in frames} == {(480 + 80, 640 + 80, 3)}
    assert frames[0][MARGIN + 100, MARGIN + 100].tolist() == pytest.approx([255] * 3, abs=6)
    gif = Image.open(out / "video.gif")
    assert gif.n_frames == 30 and gif.info["duration"] == 100 and gif.info["loop"] == 0


def test_without_opencv_the_video_says_which_extra_and_nothing_runs(tmp_path):
    assert_needs_extra("cv2", "realtime", ["run", "exp1", "--gif", "--out", "o", "--quiet"],
                       tmp_path)


def test_without_pyav_the_mp4_says_which_extra_and_nothing_runs(tmp_path):
    assert_needs_extra("av", "realtime", ["run", "exp1", "--video", "--out", "o", "--quiet"],
                       tmp_path)


def _gradient(h, w, k):
    """A frame whose pixels say where they are and which frame it is."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // w, y * 255 // h, np.full_like(x, 8 * k)], -1).astype(np.uint8)


def test_odd_frames_are_padded_to_even_and_decode_as_written(tmp_path):
    # yuv420p needs even sides: a 641x481 camera would not encode at all
    path = tmp_path / "v.mp4"
    n = write_mp4(path, (_gradient(481, 641, k) for k in range(12)), fps=20.0)
    info, _, frames = read_mp4(path)
    assert n == 12 and info["codec"] == "h264" and info["fps"] == 20.0
    assert len(frames) == 12 and frames[0].shape == (482, 642, 3)
    for k in (0, 11):  # lossy, but close: the padding repeats the last row and column
        assert np.abs(frames[k][:481, :641].astype(int) - _gradient(481, 641, k)).mean() < 3
        assert np.abs(frames[k][481].astype(int) - frames[k][480]).mean() < 3


def test_a_video_that_is_not_h264_is_refused_on_read_back(tmp_path):
    path = tmp_path / "v.mp4"
    with av.open(str(path), "w") as container:  # what OpenCV's mp4v wrote before
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for k in range(3):
            frame = av.VideoFrame.from_ndarray(_gradient(48, 64, k), format="bgr24")
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    with pytest.raises(RecordingError, match=r"^--video: v.mp4 is mpeg4 yuv420p, not h264"):
        check_mp4(path, 3, (64, 48))


def test_a_video_missing_frames_or_cut_is_refused_on_read_back(tmp_path):
    path = tmp_path / "v.mp4"
    writer = H264Writer(path, 10.0)
    for k in range(10):
        writer.write(_gradient(48, 64, k))
    writer.close()
    check_mp4(path, 10, (64, 48))  # whole: no error
    with pytest.raises(RecordingError, match=r"holds 10 of the 11 frames written"):
        check_mp4(path, 11, (64, 48))
    with pytest.raises(RecordingError, match=r"frame 0 cannot be decoded"):
        check_mp4(path, 10, (66, 48))
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(RecordingError, match=r"^--video: v.mp4 cannot be read back"):
        check_mp4(path, 10, (64, 48))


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


def test_a_video_onto_a_full_disk_keeps_the_run_and_says_so_in_one_line(tmp_path, capsys,
                                                                        monkeypatch):
    full_video(monkeypatch)
    out = tmp_path / "o"
    assert cli.main(["run", str(short_exp1(tmp_path, 1.0)), "--video", "--out", str(out),
                     "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["flatvpc: fault: --video: video.mp4 could not be written "
                   "(No space left on device)"]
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
    assert len(read_mp4(out / "video.mp4")[2]) == 10  # the other recording is whole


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
