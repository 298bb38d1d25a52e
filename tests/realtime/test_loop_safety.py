"""Every way a loop can end leaves the robot stopped, that stop acknowledged, and says how
it ended: real signals sent to this process, repeated signals, a signal during start-up or
during the stop itself, a robot that never answers, a stop that never gets through, a
marker never seen."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatvpc.control import FlatModel, VisualPredictiveController, VPCConfig
from flatvpc.realtime.loop import Ending, LoopConfig, RealtimeLoop, loop_metrics, stop_acknowledged
from flatvpc.realtime.signals import TERMINATING, Interrupted, SignalGuard
from flatvpc.sim.references import floor_circle
from tests.realtime.test_loop import CAM, X0, FakeClock, FakeDetection, World


def make_loop(tmp_path, world: World, steps: int = 30, clock: FakeClock | None = None,
              detector=None, driver=None) -> RealtimeLoop:
    clock = clock or FakeClock(0.0)
    controller = VisualPredictiveController(VPCConfig(model=FlatModel()), CAM, X0)
    ref = floor_circle(CAM, (0.0, 0.5), 0.3, 0.15)
    return RealtimeLoop(controller, world, detector or world, driver or world, ref,
                        LoopConfig(Te_s=0.1, duration_s=steps * 0.1), tmp_path / "log.csv",
                        world_tick=world.tick, clock=clock, sleep=clock.sleep,
                        truth=lambda: (CAM.project(world.x[:2]), world.x.copy()))


class SignalAt(World):
    """Sends real signals to this very process at the start of given periods."""

    def __init__(self, at: dict[int, list[int]]) -> None:
        super().__init__()
        self.at = at

    def tick(self, k: int) -> None:
        super().tick(k)
        for sig in self.at.get(k, []):
            os.kill(os.getpid(), sig)


@pytest.mark.parametrize("sig", TERMINATING, ids=lambda s: s.name)
def test_every_terminating_signal_stops_the_robot_and_sets_the_exit_code(tmp_path, sig):
    # before: SIGHUP and SIGQUIT were not handled (the process died, the robot kept driving)
    world = SignalAt({7: [sig]})
    result = make_loop(tmp_path, world).run()
    assert result.ending is Ending.INTERRUPTED and result.signal_name == sig.name
    assert result.exit_code == 128 + sig
    assert result.stop_acknowledged and world.stops == 1 and np.array_equal(world.u, [0, 0])
    assert result.steps == 7 and len(result.rows) == 7  # the log holds every finished period
    assert signal.getsignal(sig) is not None  # the handler was restored


def test_a_second_ctrl_c_and_one_during_the_stop_are_ignored_until_the_stop_is_done(tmp_path):
    class StopSignals(SignalAt):
        def stop(self) -> None:
            os.kill(os.getpid(), signal.SIGINT)  # the user presses Ctrl-C again, and again
            os.kill(os.getpid(), signal.SIGTERM)
            super().stop()

    world = StopSignals({5: [signal.SIGINT, signal.SIGINT]})
    result = make_loop(tmp_path, world).run()  # no exception escapes
    assert result.ending is Ending.INTERRUPTED and result.exit_code == 130
    assert result.stop_acknowledged and world.stops == 1


def test_a_signal_during_start_up_stops_at_once_with_the_stop_acknowledged(tmp_path):
    world = World()
    with SignalGuard() as guard:
        with guard.defer():  # what the CLI and the rig do while they build the bench
            os.kill(os.getpid(), signal.SIGHUP)
        result = make_loop(tmp_path, world).run(guard)
    assert result.ending is Ending.INTERRUPTED and result.exit_code == 129
    assert result.steps == 0 and result.stop_acknowledged and world.stops == 1


class Silent(World):
    def send(self, v: float, w: float) -> np.ndarray:
        raise RuntimeError("no reply from the Khepera")


def test_a_robot_that_never_answered_is_a_fault_not_completed(tmp_path):
    # before: exit 0, "completed", with every period in LINK_DOWN
    world = Silent()
    result = make_loop(tmp_path, world).run()
    assert result.ending is Ending.FAULT and result.exit_code == 1
    assert "never acknowledged a command" in result.error
    assert loop_metrics(result)["modes"]["link_down"] == 30


class DeadStop(World):
    def __init__(self, failures: int) -> None:
        super().__init__()
        self.failures, self.tries = failures, 0

    def stop(self) -> None:
        self.tries += 1
        if self.tries <= self.failures:
            raise RuntimeError("no reply from the Khepera")
        super().stop()


def test_a_final_stop_that_never_gets_through_is_a_fault(tmp_path):
    world = DeadStop(failures=10**9)
    result = make_loop(tmp_path, world).run()
    assert result.ending is Ending.FAULT and not result.stop_acknowledged
    assert "final stop was not acknowledged" in result.error
    assert world.tries > 10  # retried until the deadline (2 s of the fake clock, 20 ms apart)


@given(failures=st.integers(0, 50))
@settings(max_examples=15, deadline=None)
def test_the_stop_is_retried_until_acknowledged_within_the_deadline(failures):
    world = DeadStop(failures)
    clock = FakeClock(0.0)
    ok, error = stop_acknowledged(world, 2.0, clock, clock.sleep)
    assert ok == (failures * 0.02 <= 2.0 + 1e-9)
    assert (error is None) == ok and world.tries == (failures + 1 if ok else world.tries)


def test_a_marker_never_seen_is_a_fault(tmp_path):
    class Blind(World):
        def detect(self, image: np.ndarray) -> FakeDetection:
            return FakeDetection(None, False)

    world = Blind()
    result = make_loop(tmp_path, world).run()
    assert result.ending is Ending.FAULT and "marker was never seen" in result.error
    assert result.stop_acknowledged


def test_the_guard_raises_once_then_only_records():
    with SignalGuard() as guard:
        with pytest.raises(Interrupted) as exc:
            os.kill(os.getpid(), signal.SIGTERM)
        assert exc.value.exit_code == 143
        os.kill(os.getpid(), signal.SIGINT)  # recorded, not raised
        os.kill(os.getpid(), signal.SIGHUP)
    assert guard.received == ("SIGTERM", "SIGINT", "SIGHUP")
    assert guard.first is not None and guard.first.exit_code == 143


def test_a_model_that_left_the_image_is_reseeded_from_the_measurement(tmp_path):
    # before: the controller raised at every later step, unrecoverable
    from flatvpc.control import ModelLeftImageError

    world = World()
    loop = make_loop(tmp_path, world, steps=40)
    step, calls = loop.controller.step, {"n": 0}

    def once_lost(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            loop.controller._x[:2] = [0.0, -5.0]  # behind the camera, as after a bad drift
            raise ModelLeftImageError("the internal model left the image")
        return step(*args, **kwargs)

    loop.controller.step = once_lost  # type: ignore[method-assign]
    result = loop.run()
    assert result.ending is Ending.COMPLETED, result.error
    rows = result.rows
    assert "model_reset" in rows[3]["events"]
    model = np.array([rows[3]["model_u_px"], rows[3]["model_v_px"]])
    meas = np.array([rows[3]["meas_u_px"], rows[3]["meas_v_px"]])
    assert np.linalg.norm(model - meas) < 1e-6  # re-seeded exactly where the robot is seen
    assert max(np.hypot(r["ref_u_px"] - r["true_u_px"], r["ref_v_px"] - r["true_v_px"])
               for r in rows[-5:]) < 5.0


@pytest.mark.parametrize(("kwargs", "error", "name"), [
    ({"duration_s": float("nan")}, ValueError, "duration_s"),  # before: accepted, ran forever
    ({"duration_s": float("inf")}, ValueError, "duration_s"),
    ({"max_lost_steps": 1.5}, TypeError, "max_lost_steps"),  # before: accepted
    ({"Te_s": "0.1"}, TypeError, "Te_s"),  # before: "'>' not supported between str and int"
    ({"Te_s": 1e-9}, ValueError, "Te_s"),
    ({"speedup": True}, TypeError, "speedup"),
    ({"compensate_delay": "yes"}, TypeError, "compensate_delay"),
    ({"stop_deadline_s": 0.0}, ValueError, "stop_deadline_s"),
])
def test_loop_settings_are_checked_by_type_and_range(kwargs, error, name):
    with pytest.raises(error, match=name):
        LoopConfig(**kwargs)


def test_a_signal_that_lands_in_a_finalizer_is_raised_again_where_the_program_is(capfd):
    """fr5 (a fresh clone's suite): SIGINT landed in llvmlite's ``__del__`` while ``run``
    loaded the compiled step; Python printed "Exception ignored ... Traceback" and the
    command went on. The guard now delivers it again, outside the finalizer."""
    import os
    import signal

    from flatvpc.realtime.signals import Interrupted, SignalGuard

    class Finalized:
        def __del__(self) -> None:
            os.kill(os.getpid(), signal.SIGINT)  # its handler runs here, in the finalizer

    with SignalGuard() as guard, pytest.raises(Interrupted):
        thing = Finalized()
        del thing
        import time

        time.sleep(5.0)  # the re-delivered signal interrupts this sleep
    assert guard.received == ("SIGINT",)
    assert "Exception ignored" not in capfd.readouterr().err


def test_an_error_a_signal_caused_in_a_finalizer_is_that_signal(capfd):
    """Once in a loaded suite: SIGTERM landed in llvmlite's ``__del__`` whose ``close()``
    then failed, so the finalizer's error was not the ``Interrupted`` itself but one caused
    by it; Python printed its traceback. It is delivered again as the signal."""
    import os
    import signal
    import time

    from flatvpc.realtime.signals import Interrupted, SignalGuard

    class Finalized:
        def __del__(self) -> None:
            try:
                os.kill(os.getpid(), signal.SIGTERM)  # its handler raises here
            except Interrupted as exc:
                raise RuntimeError("close() failed half-way") from exc

    with SignalGuard() as guard, pytest.raises(Interrupted):
        thing = Finalized()
        del thing
        time.sleep(5.0)  # the re-delivered signal interrupts this sleep
    assert guard.received == ("SIGTERM",)
    assert "Exception ignored" not in capfd.readouterr().err


def test_a_finalizer_error_during_a_signals_shutdown_does_not_bring_it_back():
    """An unrelated error raised in a finalizer while the ``Interrupted`` is being handled
    has it as its implicit context: that signal is not lost, and must not be delivered a
    second time in the middle of the shutdown it started."""
    import gc
    import os
    import signal
    import sys
    import threading

    from flatvpc.realtime.signals import Interrupted, SignalGuard

    class Failing:
        def __del__(self) -> None:
            raise RuntimeError("unrelated")

    seen: list[BaseException | None] = []
    previous, sys.unraisablehook = sys.unraisablehook, lambda args: seen.append(args.exc_value)
    try:
        with SignalGuard() as guard:
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                signal.sigtimedwait([], 0)  # a bytecode boundary: the handler has run
            except Interrupted:
                thing = Failing()
                del thing
                gc.collect()
                # a re-delivery would come from a timer thread 10 ms later: none started
                assert not [t for t in threading.enumerate() if isinstance(t, threading.Timer)]
    finally:
        sys.unraisablehook = previous
    assert guard.received == ("SIGTERM",)
    # left to the hook that was there before (Python's own prints it)
    assert len(seen) == 1 and isinstance(seen[0], RuntimeError)
