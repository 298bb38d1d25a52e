"""Reference inputs are bounded: CSV files (size, line length, encoding, value ranges),
floor waypoints (distinct, in front of the camera), and the sampled image check."""

import os
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.sim import references as refs


def camera() -> Camera:
    return Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 0.5])


# ---------------------------------------------------------------- CSV size and lines
def test_dev_zero_is_refused_before_it_is_opened():
    # a device is no longer read at all (before: refused on its first 1 kB line)
    assert os.stat("/dev/zero").st_size == 0  # a device: no size to check beforehand
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"^/dev/zero: not a regular file \(a character device\)$"):
        refs.from_csv("/dev/zero")
    assert time.perf_counter() - t0 < 1.0


def test_a_long_line_without_line_end_is_refused(tmp_path):
    path = tmp_path / "one.csv"
    path.write_text("0,1,2\n" + "9" * 5000)
    with pytest.raises(ValueError, match=rf"^{path}: line 2 longer than 1024 characters$"):
        refs.from_csv(path)
    path.write_text("0,1,2" + " " * 1019 + "\r\n1,2,3\r\n")  # 1024 characters: accepted
    assert refs.from_csv(path).duration_s == 1.0


def test_a_file_larger_than_the_bound_is_refused_before_reading(tmp_path):
    path = tmp_path / "sparse.csv"
    with path.open("wb") as fh:
        fh.truncate(refs.MAX_REFERENCE_BYTES + 1)  # a sparse file: no time to write it
    with pytest.raises(ValueError, match=rf"^{path}: 52428801 bytes, larger than the limit "
                                         r"of 52428800 bytes$"):
        refs.from_csv(path)


def test_a_fifo_is_refused_even_with_a_writer(tmp_path):
    # before: a FIFO was read as a stream (and, with no writer, open() blocked forever)
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)

    def write() -> None:  # a writer that gives up: nobody opens the FIFO to read
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            try:
                fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
            except OSError:  # ENXIO: no reader yet
                time.sleep(0.01)
                continue
            os.close(fd)
            return

    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    try:
        with pytest.raises(ValueError, match=r"^.*pipe\.csv: not a regular file \(a FIFO\)$"):
            refs.from_csv(fifo)
    finally:
        writer.join(timeout=6)


def test_a_growing_file_is_bounded_while_reading(tmp_path, monkeypatch):
    path = tmp_path / "grow.csv"
    path.write_text("".join(f"{i},1,2\n" for i in range(40)))  # 240 bytes
    real_stat = Path.stat
    monkeypatch.setattr(refs, "MAX_REFERENCE_BYTES", 100)
    # the size seen before reading is small (the file grew after the check)
    monkeypatch.setattr(Path, "stat", lambda self, **kw: os.stat_result(
        (*real_stat(self, **kw)[:6], 10, *real_stat(self, **kw)[7:])))
    with pytest.raises(ValueError, match=r"grow\.csv: larger than the limit of 100 bytes"):
        refs.from_csv(path)


def test_a_non_utf8_byte_is_reported_on_its_line(tmp_path):
    path = tmp_path / "latin.csv"
    path.write_bytes("t,u,v\n0,1,2\n1,2,3 # caf\u00e9\n".encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin\.csv: line 3: not UTF-8 text \(byte 0xe9 "
                                         r"at column 12\)"):
        refs.from_csv(path)
    path.write_bytes(b"\xef\xbb\xbft,u,v\n0,1,2\n1,2,3\n")  # a UTF-8 BOM is fine
    assert refs.from_csv(path).duration_s == 1.0


# ---------------------------------------------------------------- CSV values
@pytest.mark.parametrize(("bad", "shown"), [("1e300", "1e+300"), ("nan", "nan"), ("inf", "inf"),
                                           ("-inf", "-inf"), ("1000001", "1000001")])
def test_huge_or_non_finite_pixels_are_refused_with_the_line(tmp_path, bad, shown):
    path = tmp_path / "big.csv"
    path.write_text(f"t,u,v\n0,1,2\n1,{bad},3\n2,3,4\n")
    with pytest.raises(ValueError, match=rf"big\.csv: line 3: \(t, u, v\) = \(1, {re.escape(shown)}, 3\) "
                                         r"out of range"):
        refs.from_csv(path)


def test_huge_times_are_refused_with_the_line(tmp_path):
    path = tmp_path / "slow.csv"
    path.write_text("0,1,2\n2e6,3,4\n")
    with pytest.raises(ValueError, match=r"slow\.csv: line 2: \(t, u, v\) = \(2000000, 3, 4\)"):
        refs.from_csv(path)


def test_non_increasing_time_names_its_line(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("t,u,v\n0,1,2\n# c\n1,3,4\n1,5,6\n")
    with pytest.raises(ValueError, match=r"t\.csv: line 5: times must increase strictly "
                                         r"\(1 s after 1 s\)"):
        refs.from_csv(path)


@given(st.floats(-2e6, 2e6, allow_nan=False))
def test_pixel_values_are_accepted_exactly_within_the_bound(tmp_path_factory, u):
    path = tmp_path_factory.mktemp("csv") / "r.csv"
    path.write_text(f"0,0,0\n1,{u!r},0\n")
    if abs(u) <= refs.MAX_ABS_PX:
        assert refs.from_csv(path)(1.0)[0] == u
    else:
        with pytest.raises(ValueError, match=r"line 2: \(t, u, v\) = .* out of range"):
            refs.from_csv(path)


# ---------------------------------------------------------------- floor waypoints
@pytest.mark.parametrize(("waypoints", "closed", "needle"), [
    ([[0.0, 0.3], [0.0, 0.3], [0.1, 0.4]], False, "waypoints 1 and 2 coincide at [0.0, 0.3] m"),
    ([[0.0, 0.3], [0.1, 0.4], [0.1, 0.4]], False, "waypoints 2 and 3 coincide at [0.1, 0.4] m"),
    ([[0.0, 0.3], [0.0, 0.3]], True, "waypoints 1 and 2 coincide"),
    ([[0.0, 0.3], [0.1, np.nan]], False, "waypoints must be finite"),
])
def test_floor_path_refuses_repeated_waypoints_naming_the_parameter(waypoints, closed, needle):
    with pytest.raises(refs.ReferenceParameterError) as exc:
        refs.floor_path(camera(), waypoints, 0.05, closed)
    assert exc.value.parameter == "waypoints_m"
    assert needle in str(exc.value)


def test_closed_floor_path_may_repeat_its_first_waypoint_at_the_end():
    wp = [[0.0, 0.3], [0.2, 0.5], [-0.1, 0.6]]
    a = refs.floor_path(camera(), wp, 0.05, closed=True)
    b = refs.floor_path(camera(), [*wp, wp[0]], 0.05, closed=True)
    assert b.duration_s == pytest.approx(a.duration_s)
    t = np.linspace(0.0, a.duration_s, 50)
    assert np.allclose(a(t), b(t), atol=1e-9)


def test_floor_path_behind_the_camera_reports_the_instant():
    # from (0, 0.3) straight back under and behind the camera at y = -1.2 m, at 0.1 m/s
    with pytest.raises(ValueError, match=r"above the horizon at t = (\d+\.\d\d) s: floor "
                                         r"point \[.*\] m is behind the camera") as exc:
        refs.floor_path(camera(), [[0.0, 0.3], [0.0, -4.0]], 0.1)
    t = float(str(exc.value).split("t = ")[1].split(" s")[0])
    # the depth is zero where the floor line y meets the camera's image plane through its
    # centre: y = -1.2 - 1.5 * tan(tilt), tan(tilt) = 1.5 / 1.7 (the look-at pose)
    y_zero = -1.2 - 1.5 * 1.5 / 1.7
    assert t == pytest.approx((0.3 - y_zero) / 0.1, abs=0.05)


# ---------------------------------------------------------------- sampled image check
def test_check_in_image_finds_the_first_instant_out_of_the_image():
    ref = refs.line([300.0, 250.0], [700.0, 250.0], 80.0)  # leaves at u = 640: t = 4.25 s
    vis = refs.check_in_image(ref, camera(), 10.0, 0.01)
    assert not vis.ok and vis.problem == "leaves the image"
    assert vis.t_s == pytest.approx(4.25, abs=0.011)
    assert vis.uv_px[0] > 640 and vis.uv_px[0] == pytest.approx(640.0, abs=1.0)
    assert refs.check_in_image(ref, camera(), 4.2, 0.01).ok  # only the span asked is sampled


def test_check_in_image_finds_the_horizon():
    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 8.0])
    a, b, c = cam.horizon_line
    v_h = -(a * 320.0 + c) / b
    assert 0 < v_h < 480  # the horizon crosses the image
    ref = refs.line([320.0, 300.0], [320.0, 10.0], 50.0)
    vis = refs.check_in_image(ref, cam, 10.0, 0.01)
    assert vis.problem == "above the horizon"
    assert vis.t_s == pytest.approx((300.0 - v_h) / 50.0, abs=0.011)
    assert refs.check_in_image(ref, cam, 10.0, 0.01, horizon_only=True).t_s == vis.t_s


@given(st.floats(20.0, 200.0), st.floats(0.0, 2 * np.pi))
def test_a_circle_is_seen_iff_its_box_is_in_the_image(radius, start):
    ref = refs.circle([320.0, 250.0], radius, 60.0, start)
    vis = refs.check_in_image(ref, camera(), 1e3, 0.02)
    inside = 320 - radius >= 0 and 320 + radius <= 640 and 250 - radius >= 0 and 250 + radius <= 480
    if inside and radius < 228:  # a margin for the dense polyline sampling
        assert vis.ok
    elif radius > 232:
        assert not vis.ok
    if not vis.ok:
        assert np.allclose(ref(vis.t_s), vis.uv_px)


# ---------------------------------------------------------------- a bench trajectory's check
def test_check_reference_in_image_raises_with_the_file_and_the_instant(tmp_path):
    # new public API for the CLI's bench trajectory (before: only check_in_image's Visibility)
    path = tmp_path / "traj.csv"
    path.write_text("t,u,v\n0,300,250\n5,700,250\n")  # u = 640 at 4.25 s
    ref = refs.from_csv(path)
    with pytest.raises(ValueError) as exc:
        refs.check_reference_in_image(ref, camera(), 10.0, "traj.csv")
    msg = str(exc.value)
    assert re.fullmatch(r"traj\.csv: leaves the image at t = 4\.2\d s \(u, v\) = "
                        r"\(64\d\.\d, 250\.0\) px", msg), msg
    refs.check_reference_in_image(ref, camera(), 4.2, "traj.csv")  # only the span asked
    refs.check_reference_in_image(ref, camera(), 0.0, "traj.csv")


def test_check_reference_in_image_reports_the_horizon():
    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 8.0])
    ref = refs.line([320.0, 300.0], [320.0, 10.0], 50.0)
    with pytest.raises(ValueError, match=r"^bench: above the horizon at t = \d+\.\d\d s "
                                         r"\(u, v\) = \(320\.0, "):
        refs.check_reference_in_image(ref, cam, 10.0, "bench")


@pytest.mark.parametrize(("kwargs", "error", "needle"), [
    ({"t_end_s": -1.0}, ValueError, "t_end_s must be >= 0.0"),
    ({"t_end_s": float("inf")}, ValueError, "t_end_s must be finite"),
    ({"t_end_s": True}, TypeError, "t_end_s must be a real number"),
    ({"dt_s": 0.0}, ValueError, "dt_s must be > 0.0"),
    ({"what": 3}, TypeError, "what must be a str"),
    ({"camera": "cam"}, TypeError, "camera must be a Camera"),
    ({"reference": [[0, 0]]}, TypeError, "reference must be an ImageReference"),
])
def test_check_reference_in_image_checks_its_arguments(kwargs, error, needle):
    args = {"reference": refs.circle([320.0, 250.0], 50.0, 40.0), "camera": camera(),
            "t_end_s": 5.0, "what": "traj.csv"} | kwargs
    with pytest.raises(error, match=needle):
        refs.check_reference_in_image(**args)
