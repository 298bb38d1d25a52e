"""The horizon in seconds (``[controller] Tp_s``), the short-horizon warning, and the
Te = 0.02 s behaviour they address: exp1 drives forwards once the horizon covers a turn."""

from __future__ import annotations

import logging
import math
import re
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatvpc.control.config import horizon_at, horizon_warning
from flatvpc.control.controllers import make_controller
from flatvpc.control.options import Horizon
from flatvpc.sim import scenario as S
from flatvpc.sim.runner import simulate


def _exp1(controller: str, Te_s: float = 0.1) -> dict[str, object]:
    text = re.sub(r"(?m)^Np = .*$\n", "", S.shipped_text("exp1"))
    text = re.sub(r"(?m)^Te_s = .*$", f"Te_s = {Te_s}\n{controller}", text)
    return tomllib.loads(text)


@given(Tp_s=st.floats(0.05, 2.0), Te_s=st.sampled_from([0.01, 0.02, 0.05, 0.1]))
@settings(max_examples=25, deadline=None)
def test_Tp_s_gives_the_samples_nearest_to_it(Tp_s: float, Te_s: float) -> None:
    spec = S.ControllerSpec(Tp_s=Tp_s, Te_s=Te_s)
    assert spec.Np == max(1, round(Tp_s / Te_s))
    assert abs(spec.Np * Te_s - Tp_s) <= 0.5 * Te_s + 1e-12 or spec.Np == 1


def test_Tp_s_and_Np_together_are_refused() -> None:
    with pytest.raises(ValueError, match="Np or as Tp_s, not both"):
        S.ControllerSpec(Tp_s=1.0, Np=10)


def test_Tp_s_beyond_the_longest_horizon_names_Tp_s() -> None:
    with pytest.raises(ValueError, match=r"Tp_s = 5.0 s is 500 samples"):
        S.ControllerSpec(Tp_s=5.0, Te_s=0.01)


@given(w_max=st.floats(0.5, 20.0), Tp_s=st.floats(0.01, 5.0))
def test_the_warning_says_when_the_horizon_cannot_cover_a_turn(w_max: float, Tp_s: float) -> None:
    msg = horizon_warning(Tp_s, w_max)
    assert (msg is None) == (Tp_s >= math.pi / w_max)
    if msg is not None:
        assert "\n" not in msg and "backwards" in msg


def _controller_of(data: dict[str, object], name: str) -> None:
    sc = S.build(data, name)
    make_controller(sc.config, sc.model_camera, sc.model_x0_m_rad)


def test_a_short_horizon_is_warned_once_in_one_line(caplog: pytest.LogCaptureFixture) -> None:
    """Warned where the controller is built, for the horizon it really runs (the bench's
    ``--te`` changes the scenario's)."""
    with caplog.at_level(logging.WARNING, logger="flatvpc"):
        _controller_of(_exp1("Np = 10", 0.02), "short")
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "0.2 s is shorter than the 0.785 s" in lines[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="flatvpc"):
        _controller_of(_exp1("Tp_s = 1.0", 0.02), "long")
    assert not caplog.records


@given(Np=st.integers(1, 40), Nc=st.integers(1, 40), Te_s=st.sampled_from([0.1, 0.05]),
       new_Te_s=st.sampled_from([0.01, 0.02, 0.1, 0.2]))
def test_another_period_keeps_a_horizon_in_seconds_and_one_in_samples(
        Np: int, Nc: int, Te_s: float, new_Te_s: float) -> None:
    horizon = Horizon(Np, min(Nc, Np), Te_s)
    assert horizon_at(horizon, new_Te_s) == Horizon(Np, min(Nc, Np), new_Te_s)
    if round(Np * Te_s / new_Te_s) > 200:
        with pytest.raises(ValueError, match=r"Tp_s = .* s is \d+ samples of .* more than 200"):
            horizon_at(horizon, new_Te_s, Np * Te_s)
        return
    seconds = horizon_at(horizon, new_Te_s, Np * Te_s)
    assert seconds.Te_s == new_Te_s and abs(seconds.Np * new_Te_s - Np * Te_s) <= new_Te_s
    assert seconds.Nc == min(horizon.Nc, seconds.Np)


@pytest.mark.parametrize("model", ["flat", "nonlinear"])
def test_exp1_at_Te_0_02_drives_forwards_with_a_horizon_of_a_second(model: str) -> None:
    """The cause of the backwards driving: Np = 10 at 0.02 s is a 0.2 s horizon, over
    which reversing towards the start's target predicts less error than turning."""
    data = _exp1("Tp_s = 1.0", 0.02)
    data["duration_s"] = 10.0
    log = simulate(S.build(data, "exp1-te002").with_model(model))
    assert float(np.mean(log.u[:, 0])) > 0.1  # m/s, forwards (the reference's ~0.18)
    short = _exp1("Np = 10", 0.02)
    short["duration_s"] = 10.0
    log = simulate(S.build(short, "exp1-short").with_model(model))
    assert float(np.mean(log.u[:, 0])) < -0.1  # the failure it fixes, still there
