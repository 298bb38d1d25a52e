"""Scenario files: the shipped ones load; malformed ones raise one-line ScenarioErrors that
name the source and the key."""

import tomllib

import numpy as np
import pytest

from flatvpc.control import FlatModel, NonlinearModel
from flatvpc.sim import references as refs
from flatvpc.sim import scenario as S
from flatvpc.sim.process import KheperaActuator

SHIPPED = ("bench", "exp1", "exp2", "exp3", "table1-sim1", "table1-sim2", "table1-sim3")


def exp1() -> dict:
    return tomllib.loads(S.shipped_text("exp1"))


def _set(path: str, value):
    def mutate(d: dict) -> None:
        *parents, key = path.split(".")
        for p in parents:
            d = d.setdefault(p, {})
        d[key] = value
    return mutate


#: (case id, mutation of exp1's table, text the one-line message must contain)
MALFORMED = [
    ("unknown_top_key", _set("colour", "red"), "colour: unknown key"),
    ("unknown_nested_key", _set("controller.Npp", 3), "controller.Npp: unknown key"),
    ("string_for_number", _set("controller.v_max_mps", "fast"), "controller.v_max_mps"),
    ("string_for_integer", _set("camera.intrinsics.width_px", "wide"), "camera.intrinsics.width_px"),
    ("Np_zero", _set("controller.Np", 0), "controller.Np"),
    ("v_max_negative", _set("controller.v_max_mps", -0.5), "controller.v_max_mps"),
    ("camera_below_floor", _set("camera.position_m", [0.0, -1.2, -1.5]), "camera"),
    ("camera_in_floor", _set("camera.position_m", [0.0, -1.2, 0.0]), "camera"),
    # look-at is a floor point, so a camera cannot look up; it misses the floor when its
    # principal point lies far below the image and it looks at the far distance
    ("camera_sees_no_floor", lambda d: (_set("camera.look_at_m", [0.0, 60.0])(d),
                                        _set("camera.intrinsics.v0_px", 5000.0)(d)), "floor"),
    ("Nc_greater_than_Np", _set("controller.Nc", 12), "Nc"),
    ("missing_reference", lambda d: d.pop("reference"), "reference: missing key"),
    ("reference_needs_axes", lambda d: d["reference"].pop("axes_px"), "axes_px"),
    ("unknown_reference_kind", _set("reference.kind", "spiral"), "reference.kind"),
    ("pair_too_short", _set("robot.x0_m", [1.0]), "robot.x0_m"),
    ("robot_behind_camera", _set("robot.x0_m", [0.0, -3.0]), "robot.x0_m"),
    ("delay_two", _set("measurement.delay_steps", 2), "measurement.delay_steps"),
    ("Q_not_positive", _set("controller.Q", [[1.0, 0.0], [0.0, -1.0]]), "Q"),
    ("dropout_above_one", _set("measurement.dropout_prob", 1.5), "measurement.dropout_prob"),
]


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_scenario_loads(name):
    assert set(S.shipped()) == set(SHIPPED)
    assert S.shipped()[name]  # a one-line description
    sc = S.load(name)
    assert sc.spec.name == name
    assert sc.source == f"{name}.toml"
    assert sc.steps == round(sc.spec.duration_s / sc.spec.controller.Te_s) > 0
    assert sc.true_camera.sees(sc.x0_m_rad[:2])
    c = sc.spec.controller
    tr = refs.check_trackable(sc.reference, sc.true_camera, c.v_max_mps, c.w_max_radps,
                              sc.spec.duration_s)
    assert tr.ok, f"{name}: the reference needs more than the bounds at {tr.first_infeasible_s} s"
    # the same scenario by file path
    assert S.parse(S.shipped_text(name), "x.toml").spec == sc.spec


def test_exp1_is_built_as_written():
    sc = S.load("exp1")
    assert np.allclose(sc.x0_m_rad, [-0.32, 0.30, np.deg2rad(45.0)])
    assert np.array_equal(sc.model_x0_m_rad, sc.x0_m_rad)
    h, lim = sc.config.horizon, sc.config.limits
    assert h.Np == 10 and h.Nc == 1 and h.Te_s == 0.1 and sc.config.Te_s == 0.1
    assert isinstance(sc.config.model, FlatModel) and sc.config.model.name == "flat"
    assert np.array_equal(lim.u_max, [0.5, 4.0]) and np.array_equal(lim.u_min, [-0.5, -4.0])
    assert lim.image_bounds is not None and np.array_equal(lim.image_bounds.upper, [640, 480])
    assert sc.actuator == KheperaActuator()
    assert sc.measurement.noise_px == 0.3 and sc.delay_steps == 0 and sc.forbidden == ()
    assert np.allclose(sc.reference(0.0), [170.0, 260.0], atol=1e-6)  # ellipse start at 180 deg
    nl = sc.with_model("nonlinear")
    assert isinstance(nl.config.model, NonlinearModel) and nl.config.model.name == "nonlinear"
    assert nl.config.horizon is sc.config.horizon and nl.config.limits is sc.config.limits
    assert isinstance(sc.config.model, FlatModel)  # with_model returns a copy
    with pytest.raises(ValueError, match="unknown prediction model 'spline'"):
        sc.with_model("spline")


def test_exp2_controller_camera_has_the_intrinsic_error():
    sc = S.load("exp2")
    t, m = sc.true_camera.intrinsics, sc.model_camera.intrinsics
    assert m.alpha_u_px == pytest.approx(1.2 * t.alpha_u_px) and m.v0_px == pytest.approx(1.2 * t.v0_px)
    assert np.allclose(sc.model_camera.center_m, sc.true_camera.center_m)


def test_exp3_forbidden_area():
    sc = S.load("exp3")
    (area,) = sc.forbidden
    assert np.array_equal(area.center_px, [320.0, 140.0]) and area.radius_px == 45.0
    assert len(sc.config.limits.forbidden) == 1


@pytest.mark.parametrize(("mutate", "needle"), [(m, n) for _, m, n in MALFORMED],
                         ids=[c for c, _, _ in MALFORMED])
def test_malformed_scenario_raises_one_line_naming_source_and_key(mutate, needle):
    data = exp1()
    mutate(data)
    with pytest.raises(S.ScenarioError) as exc:
        S.build(data, "bad.toml")
    msg = str(exc.value)
    assert msg.startswith("bad.toml: "), msg
    assert needle in msg, msg
    assert "\n" not in msg


def test_error_names_the_file_it_was_loaded_from(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(S.shipped_text("exp1").replace("Np = 10", "Np = 0"))
    with pytest.raises(S.ScenarioError, match=r"mine\.toml: controller\.Np"):
        S.load(path)
    path.write_text("name = \n")
    with pytest.raises(S.ScenarioError, match=r"mine\.toml: not valid TOML"):
        S.load(path)
    with pytest.raises(S.ScenarioError, match=r"nope\.toml: no such scenario file$"):
        S.load(tmp_path / "nope.toml")
    with pytest.raises(S.ScenarioError, match="no shipped scenario named 'nope'"):
        S.shipped_text("nope")


def test_csv_reference_is_found_next_to_the_scenario_file(tmp_path):
    (tmp_path / "path.csv").write_text("t,u,v\n0,300,250\n5,350,250\n10,400,260\n")
    text = S.shipped_text("exp1")
    start = text.index("[reference]")
    end = text.index("[controller]")
    text = text[:start] + '[reference]\nkind = "csv"\nfile = "path.csv"\n\n' + text[end:]
    (tmp_path / "csv.toml").write_text(text)
    sc = S.load(tmp_path / "csv.toml")
    assert sc.reference.duration_s == 10.0
    assert np.allclose(sc.reference(5.0), [350, 250])
    (tmp_path / "path.csv").unlink()
    with pytest.raises(S.ScenarioError, match=r"csv\.toml: reference\.file: .*path\.csv: no such "
                                              r"reference file$"):
        S.load(tmp_path / "csv.toml")


@pytest.mark.parametrize("value", ["0.5", True], ids=["numeric_string", "boolean"])
def test_wrong_toml_type_for_a_number_is_rejected(value):
    data = exp1()
    data["controller"]["v_max_mps"] = value
    with pytest.raises(S.ScenarioError, match=r"controller\.v_max_mps"):
        S.build(data, "bad.toml")


def test_infinite_duration_is_rejected():
    data = exp1()
    data["duration_s"] = float("inf")
    with pytest.raises(S.ScenarioError, match="duration_s"):
        _ = S.build(data, "bad.toml").steps


def test_duration_shorter_than_a_sample_is_rejected():
    data = exp1()
    data["duration_s"] = 0.01
    with pytest.raises(S.ScenarioError, match="duration_s"):
        S.build(data, "bad.toml")
