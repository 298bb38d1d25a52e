"""The shared argument checks, and Intrinsics built on them: wrong types are TypeErrors
naming the parameter at construction; numpy numbers are accepted and stored as Python ones."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.models.camera import Intrinsics
from flatvpc.models.checks import (
    check_array,
    check_instance,
    check_int,
    check_optional_real,
    check_real,
)

NOT_NUMBERS = [True, False, np.bool_(True), "3", b"3", None, [3], (3,), np.array([3]), 3j]


@pytest.mark.parametrize("value", NOT_NUMBERS, ids=repr)
def test_check_int_and_real_refuse_bool_str_and_containers(value):
    with pytest.raises(TypeError, match=r"^count must be an integer"):
        check_int("count", value)
    with pytest.raises(TypeError, match=r"^gain must be a real number"):
        check_real("gain", value)


@pytest.mark.parametrize("value", [2.0, 2.5, np.float64(2.0), float("nan")])
def test_check_int_refuses_floats(value):
    with pytest.raises(TypeError, match="Np must be an integer, got float"):
        check_int("Np", value)


@given(st.integers(-10**12, 10**12), st.sampled_from([int, np.int8, np.int32, np.int64]))
def test_check_int_accepts_python_and_numpy_integers(n, kind):
    try:
        value = kind(n)
    except OverflowError:
        return
    if kind is not int and int(value) != n:  # numpy wrapped the value
        return
    out = check_int("n", value)
    assert out == n and type(out) is int


@given(st.floats(-1e30, 1e30),
       st.sampled_from([float, np.float64, np.float32]))
def test_check_real_accepts_python_and_numpy_reals(x, kind):
    value = kind(x)
    if not math.isfinite(float(value)):  # float32 overflow
        return
    out = check_real("x", value)
    assert out == float(value) and type(out) is float


def test_check_int_bounds_name_the_parameter():
    assert check_int("Np", 200, 1, 200) == 200
    with pytest.raises(ValueError, match=r"^Np must be <= 200, got 201$"):
        check_int("Np", 201, 1, 200)
    with pytest.raises(ValueError, match=r"^Np must be >= 1, got 0$"):
        check_int("Np", 0, 1, 200)


def test_check_real_bounds_and_finiteness():
    assert check_real("Te_s", 1e-3, 1e-3) == 1e-3
    with pytest.raises(ValueError, match=r"^Te_s must be >= 0.001, got 0.0009$"):
        check_real("Te_s", 9e-4, 1e-3)
    with pytest.raises(ValueError, match=r"^tol must be > 0.0, got 0.0$"):
        check_real("tol", 0.0, 0.0, strict_min=True)
    with pytest.raises(ValueError, match=r"^gain must be <= 1.0, got 1.5$"):
        check_real("gain", 1.5, 0.0, 1.0)
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError, match="x must be finite"):
            check_real("x", bad)
    assert check_real("x", float("inf"), finite=False) == float("inf")
    with pytest.raises(ValueError, match="x must be a number, got nan"):
        check_real("x", float("nan"), 0.0, finite=False)
    assert check_optional_real("x", None, 0.0) is None
    assert check_optional_real("x", 2, 0.0) == 2.0


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"width_px": 640.5}, "width_px must be an integer, got float 640.5"),
    ({"height_px": 480.0}, "height_px must be an integer, got float 480.0"),
    ({"width_px": True}, "width_px must be an integer, got bool"),
    ({"alpha_u_px": "800"}, "alpha_u_px must be a real number, got str '800'"),
    ({"v0_px": None}, "v0_px must be a real number, got NoneType"),
    ({"u0_px": False}, "u0_px must be a real number, got bool"),
])
def test_intrinsics_refuse_wrong_types_naming_the_parameter(kwargs, needle):
    base = {"alpha_u_px": 800.0, "alpha_v_px": 800.0, "u0_px": 320.0, "v0_px": 240.0}
    with pytest.raises(TypeError) as exc:
        Intrinsics(**(base | kwargs))
    assert needle in str(exc.value)


def test_intrinsics_store_numpy_numbers_as_python_numbers():
    intr = Intrinsics(np.float32(800.0), np.float64(780.0), np.int64(320), 240,
                      np.int32(640), np.int64(480))
    assert (intr.alpha_u_px, intr.alpha_v_px, intr.u0_px, intr.v0_px) == (800.0, 780.0, 320.0, 240.0)
    assert type(intr.u0_px) is float and type(intr.width_px) is int and intr.width_px == 640
    with pytest.raises(TypeError, match=r"width_px must be an integer, got float 640\.5"):
        Intrinsics.from_matrix(intr.K, 640.5, 480)


# --------------------------------------------------------------------------- arrays
NOT_ARRAYS = [None, "12", b"12", True, np.bool_(False), [True, False], np.array([1, 0], bool),
              [1.0, "a"], [1.0, None], object(), {"a": 1.0}, {1.0, 2.0}, 1j, [1j, 2.0]]


@pytest.mark.parametrize("value", NOT_ARRAYS,
                         ids=lambda v: "object()" if type(v) is object else repr(v))
def test_check_array_refuses_what_is_not_real_numbers(value):
    with pytest.raises(TypeError, match=r"^position_m must be an array of real numbers, got "):
        check_array("position_m", value)


def test_check_array_ragged_shape_and_size_are_value_errors_naming_the_parameter():
    with pytest.raises(ValueError, match=r"^Q must be a regular array .* \[\[1, 2\], \[3\]\]"):
        check_array("Q", [[1, 2], [3]])
    with pytest.raises(ValueError, match=r"^Q must have shape \(2, 2\), got shape \(3, 3\)$"):
        check_array("Q", np.eye(3), (2, 2))
    with pytest.raises(ValueError, match=r"^xy must have shape \(\.\.\., 2\), got shape \(4, 3\)$"):
        check_array("xy", np.zeros((4, 3)), (..., 2))
    with pytest.raises(ValueError, match=r"^V must have shape \(n, 2\), got shape \(2,\)$"):
        check_array("V", [1.0, 2.0], (None, 2))
    with pytest.raises(ValueError, match=r"^t must have 3 entries, got shape \(2,\)$"):
        check_array("t", [1.0, 2.0], size=3)


def test_check_array_finiteness():
    for bad in ([1.0, np.nan], [np.inf, 0.0], np.full((40, 2), -np.inf)):
        with pytest.raises(ValueError, match=r"^x must be finite"):
            check_array("x", bad)
    assert np.isinf(check_array("u_max", [np.inf, 1.0], allow_inf=True)).any()
    with pytest.raises(ValueError, match=r"^u_max must not contain NaN"):
        check_array("u_max", [np.nan, 1.0], allow_inf=True)
    assert np.isnan(check_array("y", [np.nan, 1.0], finite=False)).any()
    big = np.full(3, 1e300)  # its squares overflow: still finite
    assert np.array_equal(check_array("big", big), big)


def test_check_array_returns_a_new_float_array():
    src = np.array([1, 2, 3], dtype=np.int32)
    out = check_array("t", src, size=3)
    assert out.dtype == np.float64 and out.tolist() == [1.0, 2.0, 3.0]
    f = np.zeros((1, 2))
    out = check_array("f", f, size=2)
    assert out.shape == (2,) and not np.shares_memory(out, f)
    assert check_array("a", 2.5, ()).shape == ()
    assert check_array("a", [np.float32(1.0), 2, np.int64(3)], (3,)).tolist() == [1.0, 2.0, 3.0]
    assert check_array("a", np.array([1.0, 2.0], dtype=object), (2,)).dtype == np.float64
    assert check_array("z", np.zeros((5, 4, 2)), (..., 4, 2)).shape == (5, 4, 2)


def test_check_instance_names_the_parameter_and_the_types():
    assert check_instance("n", 3, int) == 3
    assert check_instance("b", None, Intrinsics, allow_none=True) is None
    with pytest.raises(TypeError, match=r"^camera must be an Intrinsics, got NoneType None$"):
        check_instance("camera", None, Intrinsics)
    with pytest.raises(TypeError, match=r"^bounds must be an Intrinsics or None, got str 'x'$"):
        check_instance("bounds", "x", Intrinsics, allow_none=True)
    with pytest.raises(TypeError, match=r"^f must be a tuple or list, got int 3$"):
        check_instance("f", 3, (tuple, list))
    with pytest.raises(TypeError, match=r"^q must be a bool, got str"):
        check_instance("q", "yes", bool | np.bool_)
    with pytest.raises(TypeError, match=r"got str 'aaaaaaaaa.*\.\.\.$"):
        check_instance("q", "a" * 500, int)
