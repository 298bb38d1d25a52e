"""The process: Khepera II actuator, measurement imperfections, exact integration, delay."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.models import unicycle
from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.sim.process import KheperaActuator, MeasurementModel, Process

B, P = 0.052, 0.008  # Khepera II wheel base and speed pulse
TE = 0.1
UV = np.array([320.0, 240.0])

commands = st.tuples(st.floats(-0.5, 0.5), st.floats(-4.0, 4.0)).map(np.array)


def camera() -> Camera:
    return Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 0.5])


# ---------------------------------------------------------------- actuator
def test_wheel_speeds_of_a_known_command():
    a = KheperaActuator()
    # v = 0.1, w = 1: wheels 0.1 -+ 0.026 = 0.074, 0.126 -> 9.25, 15.75 pulses -> 9, 16
    assert np.allclose(a.wheel_speeds([0.1, 1.0]), [9 * P, 16 * P], rtol=0, atol=1e-15)
    assert a.pulses([0.1, 1.0]) == (9, 16)
    exact = KheperaActuator(quantise=False)
    assert np.allclose(exact.wheel_speeds([0.1, 1.0]), [0.074, 0.126], rtol=0, atol=1e-15)


@given(commands)
def test_wheel_speeds_are_v_minus_plus_half_base_w_quantised_to_pulses(u):
    a = KheperaActuator()
    raw = np.array([u[0] - 0.5 * B * u[1], u[0] + 0.5 * B * u[1]])  # |raw| <= 0.604 < wheel_max
    wheels = a.wheel_speeds(u)
    pulses = wheels / P
    assert np.allclose(pulses, np.round(pulses), rtol=0, atol=1e-9)
    assert np.all(np.abs(wheels - raw) <= 0.5 * P + 1e-12)
    assert np.allclose(KheperaActuator(quantise=False).wheel_speeds(u), raw, rtol=0, atol=1e-15)


@given(commands)
def test_pulses_are_python_integers_matching_the_wheel_speeds(u):
    a = KheperaActuator()
    left, right = a.pulses(u)
    assert type(left) is int and type(right) is int
    assert np.allclose(np.array([left, right]) * P, a.wheel_speeds(u), rtol=0, atol=1e-12)


@given(st.integers(-125, 125), st.integers(-125, 125))
def test_executed_round_trip_for_commands_that_are_exact_pulse_multiples(kl, kr):
    a = KheperaActuator()
    u = np.array([0.5 * (kl + kr) * P, (kr - kl) * P / B])
    assert a.pulses(u) == (kl, kr)
    assert np.allclose(a.executed(u), u, rtol=0, atol=1e-12)


@given(st.floats(0.05, 0.5), st.floats(-4.0, 4.0), st.floats(0.05, 0.3))
def test_saturation_keeps_the_wheel_speed_ratio(v, w, wheel_max):
    raw = np.array([v - 0.5 * B * w, v + 0.5 * B * w])
    peak = np.abs(raw).max()
    exact = KheperaActuator(wheel_max_mps=wheel_max, quantise=False).wheel_speeds([v, w])
    if peak <= wheel_max:
        assert np.allclose(exact, raw, rtol=0, atol=1e-15)
    else:
        assert np.abs(exact).max() == pytest.approx(wheel_max, rel=1e-12)
        # same direction in wheel space: the ratio (and the path's curvature w / v) is kept
        assert exact[0] * raw[1] - exact[1] * raw[0] == pytest.approx(0.0, abs=1e-12)
        assert np.all(np.sign(exact) == np.sign(raw))
        ue = KheperaActuator(wheel_max_mps=wheel_max, quantise=False).executed([v, w])
        assert ue[1] / ue[0] == pytest.approx(w / v, rel=1e-9, abs=1e-9)
    quantised = KheperaActuator(wheel_max_mps=wheel_max).wheel_speeds([v, w])
    # nearest pulse, except that a saturated wheel is rounded down to a whole pulse
    assert np.all(np.abs(quantised - exact) <= P + 1e-12)
    assert np.all(np.abs(quantised) <= wheel_max + 1e-12)


def test_saturation_example():
    a = KheperaActuator(wheel_max_mps=0.2, quantise=False)
    # v = 0.5, w = 2: wheels 0.448, 0.552 -> scaled by 0.2 / 0.552
    assert np.allclose(a.wheel_speeds([0.5, 2.0]), [0.2 * 0.448 / 0.552, 0.2], rtol=0, atol=1e-15)
    assert np.allclose(KheperaActuator(wheel_max_mps=0.2).wheel_speeds([0.5, 2.0]),
                       [0.160, 0.200], rtol=0, atol=1e-15)  # 20.29 -> 20 and 25 pulses


def test_quantised_wheel_speed_never_exceeds_wheel_max():
    a = KheperaActuator(wheel_max_mps=0.102)  # 12.75 pulses
    assert np.all(np.abs(a.wheel_speeds([1.0, 0.0])) <= 0.102)


@pytest.mark.parametrize("kwargs", [{"wheel_base_m": 0.0}, {"pulse_mps": -0.008},
                                    {"wheel_max_mps": 0.0}, {"wheel_max_mps": math.nan}])
def test_actuator_rejects_bad_parameters(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        KheperaActuator(**kwargs)


def wheel_speeds_by_arrays(a: KheperaActuator, u) -> np.ndarray:
    """The wheel speeds as the array formula gives them (the implementation before the
    scalar one): saturate keeping the ratio, np.round half to even, np.clip to whole pulses."""
    v, w = (float(x) for x in u)
    half = 0.5 * a.wheel_base_m * w
    wheels = np.array([v - half, v + half])
    peak = float(np.abs(wheels).max())
    if peak > a.wheel_max_mps:
        wheels *= a.wheel_max_mps / peak
    if a.quantise:
        top = math.floor(a.wheel_max_mps / a.pulse_mps + 1e-9)
        wheels = np.clip(np.round(wheels / a.pulse_mps), -top, top) * a.pulse_mps
    return wheels


def same_bits(a, b) -> bool:
    """Equal numbers and signs of zero."""
    a, b = np.asarray(a), np.asarray(b)
    return np.array_equal(a, b) and np.array_equal(np.signbit(a), np.signbit(b))


ACTUATORS = [KheperaActuator(), KheperaActuator(quantise=False), KheperaActuator(wheel_max_mps=0.2),
             KheperaActuator(pulse_mps=0.25, wheel_max_mps=4.0)]  # 0.25: exact ties of half pulses


@given(st.tuples(st.floats(-5.0, 5.0), st.floats(-50.0, 50.0))
       | st.tuples(st.integers(-40, 40).map(lambda n: n * 0.125), st.sampled_from([0.0, -0.0]))
       | st.tuples(st.floats(-1e-3, 1e-3), st.floats(-1e-2, 1e-2)))
def test_scalar_actuator_gives_the_numbers_of_the_array_formula(u):
    for a in ACTUATORS:
        wheels = wheel_speeds_by_arrays(a, u)
        assert same_bits(a.wheel_speeds(u), wheels)
        assert same_bits(a.wheel_speeds_of(*u), wheels)
        left, right = wheels
        executed = [0.5 * (left + right), (right - left) / a.wheel_base_m]
        assert same_bits(a.executed(u), executed) and same_bits(a.executed_of(*u), executed)


# ---------------------------------------------------------------- measurement
def draws(model: MeasurementModel, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([model.measure(UV, rng) for _ in range(n)])


def test_measurement_without_imperfections_is_exact():
    assert np.array_equal(draws(MeasurementModel(), 20), np.tile(UV, (20, 1)))


@pytest.mark.parametrize("noise", [0.3, 2.0])
def test_noise_statistics(noise):
    y = draws(MeasurementModel(noise_px=noise), 5000, seed=7) - UV
    assert np.all(np.abs(y.mean(axis=0)) < 0.1 * noise)
    assert np.allclose(y.std(axis=0), noise, rtol=0.1)
    assert abs(np.corrcoef(y.T)[0, 1]) < 0.1  # independent axes


@pytest.mark.parametrize("p", [0.05, 0.3])
def test_dropout_probability(p):
    y = draws(MeasurementModel(noise_px=0.5, dropout_prob=p), 5000, seed=1)
    nan = np.isnan(y)
    assert np.array_equal(nan[:, 0], nan[:, 1])  # a dropped detection loses both coordinates
    assert nan[:, 0].mean() == pytest.approx(p, abs=0.02)
    assert not np.isnan(draws(MeasurementModel(noise_px=0.5), 5000, seed=1)).any()


def test_outliers_have_the_given_magnitude_and_frequency():
    y = draws(MeasurementModel(outlier_prob=1.0, outlier_px=30.0), 2000, seed=3) - UV
    r = np.linalg.norm(y, axis=1)
    assert np.allclose(r, 30.0, rtol=0, atol=1e-9)
    assert np.all(np.abs(y.mean(axis=0)) < 3.0)  # random direction: no bias
    y = draws(MeasurementModel(noise_px=0.2, outlier_prob=0.1, outlier_px=25.0), 5000, seed=4) - UV
    r = np.linalg.norm(y, axis=1)
    jumped = r > 10.0
    assert jumped.mean() == pytest.approx(0.1, abs=0.02)
    assert np.all(np.abs(r[jumped] - 25.0) < 2.0)
    assert np.all(r[~jumped] < 2.0)


def test_same_seed_same_draws_and_other_seed_other_draws():
    m = MeasurementModel(noise_px=1.0, outlier_prob=0.1, dropout_prob=0.1)
    a, b, c = draws(m, 300, seed=5), draws(m, 300, seed=5), draws(m, 300, seed=6)
    assert np.array_equal(a, b, equal_nan=True)
    assert not np.array_equal(a, c, equal_nan=True)


def test_draw_count_does_not_depend_on_the_imperfection_probabilities():
    """The noise of sample k is the same whatever the outlier/dropout settings (aligned runs)."""
    plain = draws(MeasurementModel(noise_px=1.0), 500, seed=9)
    dropped = draws(MeasurementModel(noise_px=1.0, dropout_prob=0.5), 500, seed=9)
    kept = ~np.isnan(dropped[:, 0])
    assert 150 < kept.sum() < 350
    assert np.array_equal(plain[kept], dropped[kept])


def measure_by_the_numpy_formula(m: MeasurementModel, uv, rng) -> np.ndarray:
    """The measurement as the array formula drew it (the implementation before the scalar
    one): rng.normal(0, 1, 2), rng.random(), rng.uniform(0, 2 pi), rng.random()."""
    noise = rng.normal(0.0, 1.0, 2) * m.noise_px
    jump, angle, drop = rng.random(), rng.uniform(0.0, 2.0 * math.pi), rng.random()
    y = np.asarray(uv, dtype=float) + noise
    if jump < m.outlier_prob:
        y = y + m.outlier_px * np.array([math.cos(angle), math.sin(angle)])
    if drop < m.dropout_prob:
        y = np.full(2, np.nan)
    return y


@pytest.mark.parametrize("m", [MeasurementModel(), MeasurementModel(noise_px=0.7),
                               MeasurementModel(0.5, outlier_prob=0.3, outlier_px=15.0,
                                                dropout_prob=0.2)])
def test_measurement_draws_the_numbers_of_the_numpy_formula(m):
    """The same variates in the same order as rng.normal / random / uniform: the same
    measurements and the generator left in the same state."""
    fast, plain = np.random.default_rng(11), np.random.default_rng(11)
    points = np.random.default_rng(2).uniform(0.0, 640.0, (300, 2))
    for uv in points:
        assert np.array_equal(m.measure(uv, fast), measure_by_the_numpy_formula(m, uv, plain),
                              equal_nan=True)
    assert fast.bit_generator.state == plain.bit_generator.state


def test_fast_and_checked_paths_give_the_same_numbers():
    m = MeasurementModel(0.5, outlier_prob=0.3, dropout_prob=0.1)
    assert np.array_equal([m.measure(UV, np.random.default_rng(4)) for _ in range(3)],
                          [m.measure(UV.tolist(), np.random.default_rng(4)) for _ in range(3)])
    act = KheperaActuator()
    a = Process(camera(), [0.0, 0.5, 0.2], TE, actuator=act, delay_steps=1)
    b = Process(camera(), [0.0, 0.5, 0.2], TE, actuator=act, delay_steps=1)
    for u in ([0.1, 0.5], [0.2, -1.0], [0.05, 2.0]):
        assert np.array_equal(a.advance(np.array(u)), b.advance(u))  # float64 pair, a list
        assert np.array_equal(a.x, b.x)


@pytest.mark.parametrize("bad", [np.array([np.nan, 1.0]), np.array([1.0, np.inf])])
def test_non_finite_float_pairs_are_still_refused(bad):
    with pytest.raises(ValueError, match="uv_px"):
        MeasurementModel().measure(bad, np.random.default_rng(0))
    with pytest.raises(ValueError, match="u_sent"):
        Process(camera(), [0.0, 0.5, 0.0], TE).advance(bad)


@pytest.mark.parametrize("kwargs", [{"noise_px": -0.1}, {"outlier_px": -1.0},
                                    {"outlier_prob": 1.5}, {"outlier_prob": -0.1},
                                    {"dropout_prob": 2.0}, {"noise_px": math.nan}])
def test_measurement_rejects_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        MeasurementModel(**kwargs)


# ---------------------------------------------------------------- process
def test_process_image_point_is_the_camera_projection():
    cam = camera()
    p = Process(cam, [0.1, 0.4, 0.3], TE)
    assert np.array_equal(p.image_px, cam.project([0.1, 0.4]))
    rng = np.random.default_rng(0)
    assert np.array_equal(p.measure(rng), p.image_px)


@given(st.lists(commands, min_size=1, max_size=8))
def test_advance_integrates_the_executed_command_exactly(us):
    act = KheperaActuator()
    p = Process(camera(), [0.0, 0.5, 0.2], TE, actuator=act)
    x = np.array([0.0, 0.5, 0.2])
    for u in us:
        ue = p.advance(u)
        assert np.array_equal(ue, act.executed(u))
        x = unicycle.step_exact(x, act.executed(u), TE)
        assert np.array_equal(p.x, x)


def test_advance_without_actuator_applies_the_command_as_sent():
    p = Process(camera(), [0.0, 0.5, 0.0], TE)
    ue = p.advance([0.123, 0.456])
    assert np.array_equal(ue, [0.123, 0.456])
    assert np.array_equal(p.x, unicycle.step_exact([0.0, 0.5, 0.0], [0.123, 0.456], TE))
    # a straight second at 0.2 m/s along x: 0.02 m per sample
    p = Process(camera(), [0.0, 0.5, 0.0], TE)
    for _ in range(10):
        p.advance([0.2, 0.0])
    assert np.allclose(p.x, [0.2, 0.5, 0.0], rtol=0, atol=1e-15)


def test_one_sample_delay_shifts_the_commands_by_one_sample():
    us = np.array([[0.1, 0.5], [0.2, -1.0], [0.05, 2.0], [0.3, 0.0]])
    act = KheperaActuator()
    delayed = Process(camera(), [0.0, 0.5, 0.0], TE, actuator=act, delay_steps=1)
    executed = np.array([delayed.advance(u) for u in us])
    assert np.array_equal(executed[0], [0.0, 0.0])
    for k in range(1, len(us)):
        assert np.array_equal(executed[k], act.executed(us[k - 1]))
    # the delayed process equals the undelayed one driven by (0, u_0, u_1, ...)
    direct = Process(camera(), [0.0, 0.5, 0.0], TE, actuator=act)
    for u in np.vstack(([0.0, 0.0], us[:-1])):
        direct.advance(u)
    assert np.array_equal(delayed.x, direct.x)


@pytest.mark.parametrize("delay", [2, -1])
def test_process_rejects_bad_delay(delay):
    with pytest.raises(ValueError, match="delay_steps"):
        Process(camera(), [0.0, 0.5, 0.0], TE, delay_steps=delay)


def test_process_rejects_a_start_behind_the_camera():
    with pytest.raises(ValueError, match="behind the camera"):
        Process(camera(), [0.0, -3.0, 0.0], TE)


# ---------------------------------------------------------------- argument contract
# A bad argument raises, at construction (or at the call), a TypeError (bool, str, None,
# objects) or a ValueError (range, shape, NaN) naming the parameter. Rows marked "audit"
# failed before the shared checks: a comparison of a str with a number ("'>=' not supported"),
# numpy's "could not convert", an AttributeError later, or garbage silently stored.
def _process(**kwargs):
    return Process(**({"camera": camera(), "x0_m_rad": [0.0, 0.5, 0.0], "Te_s": TE} | kwargs))


def _measure(**kwargs):
    return MeasurementModel().measure(**({"uv_px": UV, "rng": np.random.default_rng(0)} | kwargs))


def _advance(**kwargs):
    return _process().advance(**kwargs)


ARGUMENT_CASES = [
    (MeasurementModel, {"noise_px": "1"}, TypeError, "noise_px"),  # audit
    (MeasurementModel, {"noise_px": None}, TypeError, "noise_px"),  # audit
    (MeasurementModel, {"noise_px": -1.0}, ValueError, "noise_px"),
    (MeasurementModel, {"outlier_px": -1.0}, ValueError, "outlier_px"),
    (MeasurementModel, {"outlier_px": float("inf")}, ValueError, "outlier_px"),  # audit
    (MeasurementModel, {"outlier_prob": "0.1"}, TypeError, "outlier_prob"),  # audit
    (MeasurementModel, {"outlier_prob": True}, TypeError, "outlier_prob"),  # audit: accepted
    (MeasurementModel, {"dropout_prob": 1.5}, ValueError, "dropout_prob"),
    (MeasurementModel, {"dropout_prob": math.nan}, ValueError, "dropout_prob"),
    (_measure, {"rng": 0}, TypeError, "rng"),  # audit: AttributeError
    (_measure, {"uv_px": "ab"}, TypeError, "uv_px"),  # audit
    (_process, {"camera": None}, TypeError, "camera"),  # audit: AttributeError
    (_process, {"x0_m_rad": "abc"}, TypeError, "x0_m_rad"),  # audit
    (_process, {"x0_m_rad": [0.0, 0.5]}, ValueError, "x0_m_rad"),  # audit: numpy's reshape
    (_process, {"x0_m_rad": [0.0, -3.0, 0.0]}, ValueError, "x0_m_rad"),  # audit: unnamed
    (_process, {"Te_s": "0.1"}, TypeError, "Te_s"),  # audit: accepted, fails later
    (_process, {"Te_s": 0.0}, ValueError, "Te_s"),  # audit: accepted
    (_process, {"actuator": "khepera"}, TypeError, "actuator"),  # audit: accepted
    (_process, {"measurement": object()}, TypeError, "measurement"),  # audit: accepted
    (_process, {"delay_steps": "1"}, TypeError, "delay_steps"),  # audit: ValueError
    (_process, {"delay_steps": 1.0}, TypeError, "delay_steps"),  # audit: accepted
    (_process, {"delay_steps": 2}, ValueError, "delay_steps"),
    (_advance, {"u_sent": "ab"}, TypeError, "u_sent"),  # audit
    (_advance, {"u_sent": [0.1]}, ValueError, "u_sent"),  # audit: numpy's reshape
]


@pytest.mark.parametrize(("make", "bad", "error", "name"), ARGUMENT_CASES,
                         ids=[f"{m.__name__}-{next(iter(b))}-{i}"
                              for i, (m, b, _, _) in enumerate(ARGUMENT_CASES)])
def test_bad_argument_raises_naming_the_parameter(make, bad, error, name):
    with pytest.raises(Exception) as exc:
        make(**bad)
    assert isinstance(exc.value, error), repr(exc.value)
    assert name in str(exc.value), str(exc.value)


def test_good_arguments_are_kept():
    m = MeasurementModel(np.float32(0.5), 0, np.int64(10), 0.25)
    assert (m.noise_px, m.outlier_prob, m.outlier_px, m.dropout_prob) == (0.5, 0.0, 10.0, 0.25)
    p = _process(actuator=KheperaActuator(), measurement=m, delay_steps=np.int64(1))
    assert p.delay_steps == 1 and p.Te_s == TE
    assert np.array_equal(p.advance(np.array([0.1, 0.0])), [0.0, 0.0])  # delayed
    assert np.all(np.isfinite(_measure()))
