"""Reference trajectories: constant speed along the path, periodicity, geometry, CSV files,
and what the reference needs from the robot (check_trackable)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.sim import references as refs

S_PATH_M = [[-0.5, 0.3], [-0.3, 0.6], [0.0, 0.45], [0.25, 0.3], [0.45, 0.6], [0.5, 0.8]]


def camera() -> Camera:
    return Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 0.5])


def image_speed(ref: refs.ImageReference, t: np.ndarray) -> np.ndarray:
    return np.linalg.norm(ref.derivative(t), axis=1)


def floor_speed(cam: Camera, ref: refs.ImageReference, t: np.ndarray) -> np.ndarray:
    _, J = cam.back_project_jacobian(ref(t))
    return np.linalg.norm(np.einsum("nij,nj->ni", J, ref.derivative(t)), axis=1)


def interior(ref: refs.ImageReference, n: int = 2001) -> np.ndarray:
    """Times away from the ends (5% of the duration at each end)."""
    return np.linspace(0.05 * ref.duration_s, 0.95 * ref.duration_s, n)


IMAGE_SHAPES = {
    "circle": (lambda: refs.circle([320, 250], 110, 50.0, start_rad=0.5), 50.0, True),
    "circle_cw": (lambda: refs.circle([300, 260], 80, 30.0, clockwise=True), 30.0, True),
    "ellipse": (lambda: refs.ellipse([320, 260], [150, 90], 55.0, angle_rad=0.4), 55.0, True),
    "lemniscate": (lambda: refs.lemniscate([320, 250], 170, 45.0, angle_rad=0.2), 45.0, True),
    "line": (lambda: refs.line([100, 100], [500, 300], 40.0), 40.0, False),
    "rounded_rectangle": (lambda: refs.rounded_rectangle([320, 250], [300, 180], 50, 50.0), 50.0, True),
}


@pytest.mark.parametrize("name", IMAGE_SHAPES)
def test_image_shapes_run_at_constant_image_speed(name):
    make, speed, _ = IMAGE_SHAPES[name]
    ref = make()
    s = image_speed(ref, interior(ref))
    assert np.allclose(s, speed, rtol=0.02)
    # arc length over the run = speed * duration
    t = np.linspace(0.0, ref.duration_s, 20001)
    length = np.sum(np.linalg.norm(np.diff(ref(t), axis=0), axis=1))
    assert length == pytest.approx(speed * ref.duration_s, rel=1e-3)


@pytest.mark.parametrize("name", [n for n, v in IMAGE_SHAPES.items() if v[2]])
def test_closed_shapes_are_periodic(name):
    ref = IMAGE_SHAPES[name][0]()
    assert ref.periodic
    t = np.linspace(-3.0, 2.0 * ref.duration_s, 777)
    assert np.allclose(ref(t + ref.duration_s), ref(t), rtol=0, atol=1e-9)
    assert np.allclose(ref.derivative(t + ref.duration_s), ref.derivative(t), rtol=0, atol=1e-7)
    # C2 closure: the end meets the start with the same velocity and acceleration
    for order in (0, 1, 2):
        a = ref.spline(0.0, order) if order else ref.spline(0.0)
        b = ref.spline(ref.duration_s, order) if order else ref.spline(ref.duration_s)
        assert np.allclose(a, b, rtol=0, atol=1e-6)


def test_line_is_open_and_waits_at_its_ends():
    ref = refs.line([100, 100], [500, 300], 40.0)
    assert not ref.periodic
    assert ref.duration_s == pytest.approx(np.hypot(400, 200) / 40.0, rel=1e-12)
    assert np.allclose(ref(-2.0), [100, 100]) and np.allclose(ref(1e3), [500, 300])
    d = ref.derivative(np.array([-1.0, 1.0, ref.duration_s + 1.0]))
    assert np.array_equal(d[[0, 2]], np.zeros((2, 2)))
    assert np.allclose(d[1], 40.0 * np.array([400, 200]) / np.hypot(400, 200), rtol=1e-9)
    # points lie on the segment
    t = np.linspace(0.0, ref.duration_s, 101)
    p = ref(t) - [100, 100]
    assert np.allclose(p[:, 0] * 200 - p[:, 1] * 400, 0.0, atol=1e-6)


@given(st.floats(20.0, 200.0), st.floats(5.0, 100.0), st.floats(-np.pi, np.pi), st.booleans())
def test_circle_points_are_at_the_radius(radius, speed, start, cw):
    ref = refs.circle([320.0, 240.0], radius, speed, start, cw)
    t = np.linspace(0.0, ref.duration_s, 997)
    r = np.linalg.norm(ref(t) - [320.0, 240.0], axis=1)
    assert np.allclose(r, radius, rtol=1e-6)
    assert np.allclose(ref(0.0), [320 + radius * np.cos(start), 240 + radius * np.sin(start)],
                       rtol=0, atol=1e-6 * radius)
    assert ref.duration_s == pytest.approx(2 * np.pi * radius / speed, rel=1e-5)
    # direction: the cross product of position and velocity has the sign of the rotation
    q, dq = ref(t) - [320.0, 240.0], ref.derivative(t)
    cross = q[:, 0] * dq[:, 1] - q[:, 1] * dq[:, 0]
    assert np.all(cross < 0) if cw else np.all(cross > 0)


def test_ellipse_points_satisfy_the_ellipse_equation():
    a, b, ang = 150.0, 90.0, 0.4
    ref = refs.ellipse([320, 260], [a, b], 55.0, angle_rad=ang)
    q = ref(np.linspace(0, ref.duration_s, 501)) - [320, 260]
    c, s = np.cos(ang), np.sin(ang)
    x, y = q @ np.array([c, s]), q @ np.array([-s, c])
    assert np.allclose((x / a) ** 2 + (y / b) ** 2, 1.0, atol=1e-6)


def test_rounded_rectangle_stays_in_its_box_and_touches_each_side():
    ref = refs.rounded_rectangle([320, 250], [300, 180], 50, 50.0)
    p = ref(np.linspace(0, ref.duration_s, 4001))
    assert p[:, 0].min() == pytest.approx(170, abs=0.5) and p[:, 0].max() == pytest.approx(470, abs=0.5)
    assert p[:, 1].min() == pytest.approx(160, abs=0.5) and p[:, 1].max() == pytest.approx(340, abs=0.5)
    perimeter = 2 * (300 + 180) - 8 * 50 + 2 * np.pi * 50
    assert ref.duration_s * 50.0 == pytest.approx(perimeter, rel=1e-3)


def test_floor_path_runs_at_constant_floor_speed_through_the_waypoints():
    cam = camera()
    ref = refs.floor_path(cam, S_PATH_M, 0.08)
    assert not ref.periodic
    assert np.allclose(floor_speed(cam, ref, interior(ref)), 0.08, rtol=0.02)
    assert np.allclose(ref(0.0), cam.project(S_PATH_M[0]), atol=1e-6)
    assert np.allclose(ref(ref.duration_s), cam.project(S_PATH_M[-1]), atol=1e-6)
    # every waypoint is passed (within a millimetre on the floor)
    floor = cam.back_project(ref(np.linspace(0, ref.duration_s, 20001)))
    for wp in S_PATH_M:
        assert np.linalg.norm(floor - wp, axis=1).min() < 1e-3


def test_closed_floor_path_is_periodic():
    cam = camera()
    ref = refs.floor_path(cam, [[-0.3, 0.3], [0.3, 0.3], [0.3, 0.7], [-0.3, 0.7]], 0.1, closed=True)
    assert ref.periodic
    t = np.linspace(0, ref.duration_s, 301)
    assert np.allclose(ref(t + ref.duration_s), ref(t), atol=1e-9)
    assert np.allclose(floor_speed(cam, ref, t), 0.1, rtol=0.02)


@given(st.floats(0.05, 0.3), st.floats(0.02, 0.3), st.floats(-np.pi, np.pi))
def test_floor_circle_is_the_camera_image_of_the_floor_circle(radius, speed, start):
    cam = camera()
    centre = np.array([0.0, 0.5])
    ref = refs.floor_circle(cam, centre, radius, speed, start_rad=start)
    assert ref.periodic
    assert ref.duration_s == pytest.approx(2 * np.pi * radius / speed, rel=1e-4)
    t = np.linspace(0.0, ref.duration_s, 499)
    floor = cam.back_project(ref(t))
    assert np.allclose(np.linalg.norm(floor - centre, axis=1), radius, rtol=1e-5)
    # at time t the point is at angle start + speed t / radius (counter-clockwise on the floor)
    a = start + speed * t / radius
    expected = cam.project(centre + radius * np.column_stack((np.cos(a), np.sin(a))))
    assert np.allclose(ref(t), expected, rtol=0, atol=1e-3)
    assert np.allclose(floor_speed(cam, ref, t), speed, rtol=0.02)
    assert np.allclose(ref(t + ref.duration_s), ref(t), atol=1e-9)


def test_builders_reject_bad_parameters():
    cam = camera()
    bad = [lambda: refs.circle([0, 0], 50, 0.0), lambda: refs.circle([0, 0], 50, -1.0),
           lambda: refs.ellipse([0, 0], [0.0, 10.0], 10.0), lambda: refs.lemniscate([0, 0], -1, 10.0),
           lambda: refs.line([5, 5], [5, 5], 10.0),
           lambda: refs.rounded_rectangle([0, 0], [100, 60], 40.0, 10.0),
           lambda: refs.floor_path(cam, [[0.0, 0.5]], 0.1),
           lambda: refs.floor_path(cam, S_PATH_M, 0.0)]
    for make in bad:
        with pytest.raises(ValueError):
            make()


# ---------------------------------------------------------------- CSV
def test_from_csv_round_trip_of_a_written_file(tmp_path):
    t = np.linspace(2.0, 7.0, 26)  # starts at 2 s: shifted to 0
    uv = np.column_stack((320 + 100 * np.cos(t), 240 + 60 * np.sin(t)))
    path = tmp_path / "ref.csv"
    data = [f"{a},{b},{c}" for a, (b, c) in zip(t.tolist(), uv.tolist(), strict=True)]
    rows = ["t_s,u_px,v_px", "# a comment", *data]
    path.write_text("\n".join(rows) + "\n")
    ref = refs.from_csv(path)
    assert ref.name == "ref" and not ref.periodic
    assert ref.duration_s == pytest.approx(5.0, rel=1e-12)
    assert np.allclose(ref(t - 2.0), uv, rtol=0, atol=1e-9)
    # between knots the cubic spline follows the smooth curve
    tm = np.linspace(2.5, 6.5, 50)
    assert np.allclose(ref(tm - 2.0), np.column_stack((320 + 100 * np.cos(tm), 240 + 60 * np.sin(tm))),
                       atol=0.05)
    # without a header too
    path.write_text("\n".join(rows[2:]) + "\n")
    assert np.allclose(refs.from_csv(path)(t - 2.0), uv, atol=1e-9)


@pytest.mark.parametrize(("text", "match"), [
    ("t,u,v\n0,1,2\n1,abc,3\n2,3,4\n", r"line 3: expected numbers"),
    ("0,1,2\n2,3,4\n1,5,6\n", "times must increase strictly"),
    ("0,1,2\n1,3,4\n1,5,6\n", "times must increase strictly"),
    ("t,u,v\n0,1,2\n", "at least two rows"),
    ("", "at least two rows"),
    ("0,1\n1,2\n", "expected 3 columns"),
])
def test_from_csv_malformed_files_raise_a_clear_value_error(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as exc:
        refs.from_csv(path)
    assert str(path) in str(exc.value)
    assert "\n" not in str(exc.value)


def test_from_csv_short_row_names_the_file(tmp_path):
    path = tmp_path / "short.csv"
    path.write_text("0,1,2\n1,2\n2,3,4\n")
    with pytest.raises(ValueError, match=r"short\.csv"):
        refs.from_csv(path)


def test_from_csv_missing_file_raises_a_value_error_naming_it(tmp_path):
    # a missing file is a ValueError naming it, like every other reader error (was an OSError)
    with pytest.raises(ValueError, match=r"nope\.csv: no such reference file$"):
        refs.from_csv(tmp_path / "nope.csv")


# ---------------------------------------------------------------- trackability
def test_slow_floor_circle_is_trackable():
    cam = camera()
    ref = refs.floor_circle(cam, [0.0, 0.5], 0.2, 0.05)
    tr = refs.check_trackable(ref, cam, 0.5, 4.0, 30.0)
    assert tr.ok and tr.first_infeasible_s is None
    assert tr.t_s[-1] == pytest.approx(30.0)
    assert np.allclose(tr.v_mps, 0.05, rtol=0.02)
    assert np.allclose(tr.w_radps, 0.05 / 0.2, rtol=0.02)


@pytest.mark.parametrize(("radius", "speed", "v_max", "w_max"), [
    (0.2, 0.6, 0.5, 4.0),   # too fast for v_max
    (0.1, 0.45, 0.5, 4.0),  # v fine, but w = 4.5 rad/s > w_max
])
def test_too_fast_floor_circle_reports_the_first_infeasible_instant(radius, speed, v_max, w_max):
    cam = camera()
    ref = refs.floor_circle(cam, [0.0, 0.5], radius, speed)
    tr = refs.check_trackable(ref, cam, v_max, w_max, 5.0)
    assert not tr.ok
    assert tr.first_infeasible_s == 0.0  # a uniform circle is too fast from the start
    omega = speed / radius
    assert np.allclose(tr.v_mps, radius * omega, rtol=0.02)
    assert np.allclose(tr.w_radps, omega, rtol=0.02)


def test_first_infeasible_instant_of_an_accelerating_reference(tmp_path):
    """A CSV reference: the image of a floor line run at v(t) = a t; with v_max = 0.2 m/s
    the first infeasible instant is t = v_max / a = 2 s."""
    cam, a = camera(), 0.1
    t = np.linspace(0.0, 4.0, 81)
    floor = np.column_stack((-0.4 + 0.5 * a * t**2, np.full_like(t, 0.5)))
    uv = cam.project(floor)
    path = tmp_path / "accel.csv"
    path.write_text("".join(f"{ti},{u},{v}\n" for ti, (u, v) in zip(t.tolist(), uv.tolist(), strict=True)))
    ref = refs.from_csv(path)
    tr = refs.check_trackable(ref, cam, 0.2, 4.0, 4.0)
    assert not tr.ok
    assert tr.first_infeasible_s == pytest.approx(2.0, abs=0.05)
    mid = (tr.t_s > 0.5) & (tr.t_s < 3.5)
    assert np.allclose(tr.v_mps[mid], a * tr.t_s[mid], rtol=0.02)
    assert np.all(np.abs(tr.w_radps[mid]) < 0.05)  # a straight line
    assert refs.check_trackable(ref, cam, 0.5, 4.0, 4.0).ok


def test_standing_still_after_an_open_reference_is_skipped():
    cam = camera()
    ref = refs.line([200, 300], [400, 300], 40.0)  # 5 s, then it waits
    tr = refs.check_trackable(ref, cam, 0.5, 4.0, 10.0)
    assert tr.ok
    after = tr.t_s > ref.duration_s + 0.05
    assert after.sum() > 100
    assert np.all(tr.v_mps[after] == 0.0) and np.all(tr.w_radps[after] == 0.0)
    assert np.all(tr.v_mps[(tr.t_s > 0.5) & (tr.t_s < 4.5)] > 0.01)
