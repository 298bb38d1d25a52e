"""Scenario validation beyond the schema: safe names, bounded sizes, geometry checked by
sampling, and every error one line ``file: key: message``."""

import re
import tomllib

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.sim import scenario as S


def exp1() -> dict:
    return tomllib.loads(S.shipped_text("exp1"))


def error_of(data: dict, **kwargs) -> str:
    with pytest.raises(S.ScenarioError) as exc:
        S.build(data, "bad.toml", **kwargs)
    msg = str(exc.value)
    assert msg.startswith("bad.toml: ") and "\n" not in msg, msg
    return msg


def numbers_in(msg: str, after: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+\.\d+", msg.split(after, 1)[1])]


# ---------------------------------------------------------------- 1. name
@pytest.mark.parametrize("name", ["../x", "a/b", "..", ".", "", "a b", "x\n", "caf\u00e9",
                                  "/abs", "x" * 129])
def test_name_must_be_a_safe_slug(name):
    data = exp1()
    data["name"] = name
    assert error_of(data).startswith("bad.toml: name: ")


@given(st.text(alphabet=st.characters(codec="ascii"), min_size=1, max_size=20))
def test_name_is_accepted_iff_it_is_a_slug(name):
    data = exp1()
    data["name"] = name
    ok = re.fullmatch(r"[A-Za-z0-9._-]+", name) is not None and name not in (".", "..")
    if ok:
        assert S.ScenarioSpec.model_validate(data).name == name
    else:
        with pytest.raises(S.ScenarioError, match=r"^bad\.toml: name: "):
            S.build(data, "bad.toml")


# ---------------------------------------------------------------- 2. bounds
@pytest.mark.parametrize(("key", "value", "needle"), [
    ("controller.Te_s", 5e-4, "bad.toml: controller.Te_s: Input should be greater than or equal "
                              "to 0.001"),
    ("controller.Te_s", 0.0, "controller.Te_s"),
    ("controller.Np", 201, "bad.toml: controller.Np: Input should be less than or equal to 200"),
    ("seed", -1, "bad.toml: seed: Input should be greater than or equal to 0"),
    ("duration_s", float("inf"), "bad.toml: duration_s: "),
    ("duration_s", float("nan"), "bad.toml: duration_s: "),
    ("duration_s", 1e308, "bad.toml: duration_s: inf steps exceeds the limit of 1000000"),
])
def test_out_of_range_values(key, value, needle):
    data = exp1()
    *parents, last = key.split(".")
    node = data
    for p in parents:
        node = node[p]
    node[last] = value
    assert needle in error_of(data)


def test_Np_200_and_Te_1ms_are_accepted():
    data = exp1()
    data["controller"] |= {"Np": 200, "Te_s": 0.001}
    data["duration_s"] = 2.0
    sc = S.build(data, "ok.toml")
    assert (sc.config.horizon.Np, sc.config.Te_s, sc.steps) == (200, 0.001, 2000)


def test_step_count_is_bounded_by_max_steps(tmp_path):
    assert S.MAX_STEPS_DEFAULT == 1_000_000
    data = exp1()  # 40 s at 0.1 s: 400 steps
    assert S.build(data, "ok.toml", max_steps=400).steps == 400
    assert error_of(data, max_steps=399) == (
        "bad.toml: duration_s: 400 steps exceeds the limit of 399 (raise it with --max-steps)")
    data["duration_s"] = 100_000.1
    assert error_of(data) == ("bad.toml: duration_s: 1000001 steps exceeds the limit of 1000000 "
                              "(raise it with --max-steps)")
    assert S.build(data, "ok.toml", max_steps=2_000_000).steps == 1_000_001
    path = tmp_path / "mine.toml"
    path.write_text(S.shipped_text("exp1"))
    for call in (lambda: S.load(path, max_steps=10), lambda: S.load("exp1", max_steps=10),
                 lambda: S.parse(S.shipped_text("exp1"), "mine.toml", max_steps=10),
                 lambda: S.load_shipped("exp1", max_steps=10)):
        with pytest.raises(S.ScenarioError, match=r"\.toml: duration_s: 400 steps exceeds the "
                                                  r"limit of 10 \(raise it with --max-steps\)$"):
            call()
    with pytest.raises(TypeError, match="max_steps must be an integer"):
        S.build(exp1(), "ok.toml", max_steps=1e6)


# ---------------------------------------------------------------- 3. geometry
def test_reference_leaving_the_image_is_refused_with_the_instant():
    data = exp1()
    data["reference"]["center_px"] = [320.0, 420.0]  # the ellipse (b = 90 px) reaches v = 510
    msg = error_of(data)
    assert msg.startswith("bad.toml: reference: leaves the image at t = ")
    t, u, v = numbers_in(msg, "t = ")
    data["reference"]["center_px"] = [320.0, 260.0]
    ok = S.build(data, "ok.toml").reference
    shifted = ok(t) + np.array([0.0, 160.0])
    assert np.allclose(shifted, [u, v], atol=0.06)
    assert v >= 480.0  # shown to 0.1 px: just past the bottom edge
    # the first such instant: before it, the ellipse is inside
    tt = np.arange(0.0, t - 0.02, 0.01)
    assert np.all(ok(tt)[:, 1] + 160.0 <= 480.0)


def test_csv_reference_leaving_the_image_is_refused(tmp_path):
    (tmp_path / "path.csv").write_text("t,u,v\n0,300,250\n5,700,250\n")  # u = 640 at 4.25 s
    data = exp1()
    data["reference"] = {"kind": "csv", "file": "path.csv"}
    with pytest.raises(S.ScenarioError) as exc:
        S.build(data, "csv.toml", tmp_path)
    msg = str(exc.value)
    assert msg.startswith("csv.toml: reference: leaves the image at t = 4.2")
    t, u, v = numbers_in(msg, "t = ")
    assert t == pytest.approx(4.25, abs=0.021) and u == pytest.approx(640.0, abs=1.7)
    assert v == 250.0


def test_floor_path_leaving_the_image_is_refused():
    data = exp1()
    data["reference"] = {"kind": "floor_path", "waypoints_m": [[0.0, 0.3], [1.5, 0.3]],
                         "speed_mps": 0.1}
    msg = error_of(data)
    assert msg.startswith("bad.toml: reference: leaves the image at t = ")
    t, u, _ = numbers_in(msg, "t = ")
    cam = S.build(exp1(), "ok.toml").true_camera
    x_edge = cam.back_project([640.0, cam.project([0.9, 0.3])[1]])[0]  # roughly where u = 640
    assert u > 640.0 and t == pytest.approx(x_edge / 0.1, abs=1.0)


def test_floor_path_behind_the_camera_is_above_the_horizon():
    data = exp1()
    data["reference"] = {"kind": "floor_path", "waypoints_m": [[0.0, 0.3], [0.0, -4.0]],
                         "speed_mps": 0.1}
    msg = error_of(data)
    assert re.match(r"bad\.toml: reference: above the horizon at t = \d+\.\d\d s: floor point",
                    msg), msg


def test_reference_above_the_horizon_is_refused():
    data = exp1()
    data["camera"]["look_at_m"] = [0.0, 8.0]  # the horizon crosses the image
    data["robot"]["x0_m"] = [0.0, 2.0]
    data["reference"] = {"kind": "line", "start_px": [320.0, 300.0], "end_px": [320.0, 10.0],
                         "speed_pxps": 50.0}
    msg = error_of(data)
    assert msg.startswith("bad.toml: reference: above the horizon at t = ")
    t, u, v = numbers_in(msg, "t = ")
    data["reference"]["end_px"] = [320.0, 200.0]
    cam = S.build(data, "ok.toml").true_camera
    a, b, c = cam.horizon_line
    v_h = -(a * 320.0 + c) / b
    assert 0.0 <= t - (300.0 - v_h) / 50.0 <= 0.02 + 0.005  # the first sample past it
    assert u == 320.0 and v == pytest.approx(v_h, abs=1.1)


def test_reference_above_the_model_cameras_horizon_is_refused():
    data = exp1()
    data["model_error"] = {"position_m": [0.0, 0.0, -1.4]}  # the model camera 0.1 m high
    msg = error_of(data)
    assert msg.startswith("bad.toml: reference: above the horizon of the model camera at t = ")


@pytest.mark.parametrize(("x0", "true_uv"), [([3.0, 0.3], True), ([0.0, 6.0], True)])
def test_robot_must_start_inside_the_image(x0, true_uv):
    data = exp1()
    data["robot"]["x0_m"] = x0
    msg = error_of(data)
    assert msg.startswith("bad.toml: robot.x0_m: the robot starts outside the image at (u, v) = (")
    u, v = numbers_in(msg, "(u, v) = ")
    cam = S.build(exp1(), "ok.toml").true_camera
    assert np.allclose([u, v], cam.project(x0), atol=0.051)
    assert not cam.sees(x0)


def test_robot_must_start_inside_the_model_cameras_image():
    data = exp1()
    data["model_error"] = {"look_at_m": [0.0, 10.0]}
    msg = error_of(data)
    assert msg.startswith("bad.toml: robot.x0_m: the robot starts outside the model camera's "
                          "image at (u, v) = (")
    data["robot"]["model_x0_error_m"] = [0.0, 3.0]
    data["model_error"] = {}
    assert "model camera's image" in error_of(data)


@pytest.mark.parametrize("name", sorted(S.shipped()))
def test_shipped_scenarios_pass_the_geometry_checks(name):
    sc = S.load(name)
    c = sc.spec.controller
    t = np.arange(0.0, sc.spec.duration_s + c.Np * c.Te_s, 0.01)
    uv = sc.reference(t)
    assert np.all((uv >= 0) & (uv <= [640, 480]))
    assert sc.true_camera.sees(sc.x0_m_rad[:2]) and sc.model_camera.sees(sc.model_x0_m_rad[:2])


# ---------------------------------------------------------------- 4. errors name file and key
def test_latin1_file_is_not_utf8(tmp_path):
    text = S.shipped_text("exp1").replace("Experiment 1", "Exp\u00e9rience 1")
    path = tmp_path / "latin.toml"
    path.write_bytes(text.encode("latin-1"))
    offset = text.index("\u00e9")
    with pytest.raises(S.ScenarioError) as exc:
        S.load(path)
    assert str(exc.value) == (f"{path}: not UTF-8 text (invalid continuation byte: byte 0xe9 "
                              f"at offset {offset})")


def test_oversized_or_unreadable_scenario_files(tmp_path):
    # a device or a directory is refused before it is opened (before: /dev/zero was read up
    # to the size limit, a directory failed in open())
    with pytest.raises(S.ScenarioError, match=r"^/dev/zero: not a regular file \(a character "
                                              r"device\)$"):
        S.load("/dev/zero")
    with pytest.raises(S.ScenarioError, match=r": not a regular file \(a directory\)$"):
        S.load(tmp_path)
    big = tmp_path / "big.toml"
    with big.open("wb") as fh:
        fh.truncate(S.MAX_SCENARIO_BYTES + 1)
    with pytest.raises(S.ScenarioError, match=r"big\.toml: 1048577 bytes, larger than the "
                                              r"limit of 1048576 bytes$"):
        S.load(big)
    with pytest.raises(S.ScenarioError, match=r"^deep\.toml: not valid TOML"):
        S.parse("a = " + "[" * 50_000 + "]" * 50_000, "deep.toml")


@pytest.mark.parametrize(("model_error", "needle"), [
    ({"intrinsics_rel": [-2.0, 0.0, 0.0, 0.0]},
     "bad.toml: model_error: focal lengths must be > 0 px, got alpha_u=-800.0"),
    ({"position_m": [0.0, 0.0, -3.0]},
     "bad.toml: model_error: camera is below or in the floor plane (z = -1.5 m)"),
    ({"intrinsics_rel": [0.0, 0.0, 0.0, 20.0]},
     "bad.toml: model_error: the camera does not see the floor"),
])
def test_bad_model_error_names_model_error(model_error, needle):
    data = exp1()
    data["model_error"] = model_error
    assert error_of(data).startswith(needle)


def test_true_camera_errors_still_name_camera():
    data = exp1()
    data["camera"]["position_m"] = [0.0, -1.2, -1.0]
    assert error_of(data).startswith("bad.toml: camera: camera is below or in the floor plane")


@pytest.mark.parametrize(("waypoints", "closed", "needle"), [
    ([[0.0, 0.3], [0.0, 0.3], [0.1, 0.4]], False, "waypoints 1 and 2 coincide at [0.0, 0.3] m"),
    ([[0.0, 0.3], [0.1, 0.4], [0.1, 0.4], [0.2, 0.3]], True,
     "waypoints 2 and 3 coincide at [0.1, 0.4] m"),
])
def test_repeated_floor_waypoints_name_the_key(waypoints, closed, needle):
    data = exp1()
    data["reference"] = {"kind": "floor_path", "waypoints_m": waypoints, "speed_mps": 0.05,
                         "closed": closed}
    assert error_of(data) == (f"bad.toml: reference.waypoints_m: {needle}; consecutive "
                              "waypoints must differ")


# ---------------------------------------------------------------- any table: one line
KEYS = ["name", "duration_s", "transient_s", "seed", "camera.position_m", "camera.look_at_m",
        "camera.roll_deg", "camera.intrinsics.alpha_u_px", "camera.intrinsics.v0_px",
        "camera.intrinsics.width_px", "model_error.intrinsics_rel", "model_error.position_m",
        "model_error.look_at_m", "robot.x0_m", "robot.theta0_deg", "robot.model_x0_error_m",
        "reference.center_px", "reference.axes_px", "reference.speed_pxps", "reference.kind",
        "reference.waypoints_m", "controller.Np", "controller.Nc", "controller.Te_s",
        "controller.Q", "controller.R", "controller.image_margin_px", "controller.max_iter"]
VALUES = st.recursive(
    st.one_of(st.floats(), st.integers(-10**20, 10**20), st.booleans(), st.text(max_size=5),
              st.sampled_from([0.0, -1.0, 1e-9, 1e9, 1e308, 0.5, 2.0, 640, 480])),
    lambda inner: st.lists(inner, max_size=4), max_leaves=8)


@given(st.lists(st.tuples(st.sampled_from(KEYS), VALUES), min_size=1, max_size=3))
def test_any_bad_table_gives_a_one_line_scenario_error(changes):
    data = exp1()
    for key, value in changes:
        *parents, last = key.split(".")
        node = data
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    try:
        S.build(data, "bad.toml")
    except S.ScenarioError as exc:
        msg = str(exc)
        assert msg.startswith("bad.toml: ") and "\n" not in msg, msg
