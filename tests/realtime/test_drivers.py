"""Khepera II serial driver against the pty emulator; simulated robot; serial settings."""

import re
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import serial

from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.realtime.drivers import (
    DriverError,
    KheperaDriver,
    RobotDriver,
    SerialSettings,
    SimulatedRobot,
    speed_command,
)
from flatvpc.realtime.emulator import KheperaEmulator
from flatvpc.sim.process import KheperaActuator, Process

B, P = 0.052, 0.008  # wheel base (m), speed pulse (m/s)


@pytest.fixture
def emu() -> Iterator[KheperaEmulator]:
    with KheperaEmulator([0.0, 0.0, 0.0]) as e:
        yield e


@pytest.fixture
def driver(emu: KheperaEmulator) -> Iterator[KheperaDriver]:
    # a generous timeout: these tests are about the encoding, not the timing
    with KheperaDriver(SerialSettings(emu.port, timeout_s=0.5)) as d:
        yield d


def flaky_writes(monkeypatch: pytest.MonkeyPatch, failures: int) -> None:
    """Make the next ``failures`` serial writes raise, as when the port goes away."""
    real = serial.Serial.write
    left = [failures]

    def write(self, data):
        if left[0] > 0:
            left[0] -= 1
            raise serial.SerialException("write failed: [Errno 5] Input/output error")
        return real(self, data)

    monkeypatch.setattr(serial.Serial, "write", write)


# ---------------------------------------------------------------- speed commands
@pytest.mark.parametrize(
    ("v", "w", "pulses"),
    [
        (0.1, 1.0, (9, 16)),  # wheels 0.074, 0.126 m/s = 9.25, 15.75 pulses
        (0.0, 0.0, (0, 0)),
        (-0.2, 0.0, (-25, -25)),  # backwards
        (0.0, 4.0, (-13, 13)),  # turning on the spot: +-0.104 m/s
        (-0.3, 2.0, (-44, -31)),  # backwards, turning left
        (0.8, 10.0, (64, 125)),  # saturated: 0.54, 1.06 m/s scaled by 1/1.06
        (-0.8, -10.0, (-64, -125)),
        (2.0, 0.0, (125, 125)),  # 1 m/s = 125 pulses at most
    ],
)
def test_send_encodes_whole_saturated_pulses(emu, driver, v, w, pulses):
    executed = driver.send(v, w)
    assert emu.received[-1] == b"D,%d,%d\r" % pulses
    assert emu.wheel_pulses == pulses
    left, right = pulses
    expected = [0.5 * (left + right) * P, (right - left) * P / B]
    assert np.allclose(executed, expected, rtol=0, atol=1e-12)
    assert np.array_equal(executed, driver.actuator.executed((v, w)))
    assert np.allclose(emu.command, executed, rtol=0, atol=1e-12)  # what the robot really does


def test_saturation_keeps_the_wheel_ratio(emu, driver):
    v, w = driver.send(0.8, 10.0)
    left, right = emu.wheel_pulses
    assert left / right == pytest.approx(0.54 / 1.06, abs=0.5 / 125)  # up to half a pulse
    assert w / v == pytest.approx(10.0 / 0.8, rel=0.01)  # the curvature is kept


def test_send_uses_the_given_actuator(emu):
    with KheperaDriver(SerialSettings(emu.port, timeout_s=0.5), KheperaActuator(wheel_max_mps=0.5)) as d:
        assert np.allclose(d.send(0.6, 0.0), [62 * P, 0.0], rtol=0, atol=1e-12)
        assert emu.wheel_pulses == (62, 62)  # 0.5 m/s = 62.5 pulses -> 62 whole pulses


def test_send_rejects_a_nonfinite_command(emu, driver):
    with pytest.raises(ValueError, match="finite"):
        driver.send(float("nan"), 0.0)
    assert emu.commands_received == 0


def test_speed_command_is_pure():
    assert speed_command((3, -4)) == b"D,3,-4\r"
    assert speed_command((3, -4)) == speed_command((3, -4))
    assert speed_command((np.int64(0), np.int32(-125))) == b"D,0,-125\r"
    with pytest.raises(TypeError, match="integer pulses"):
        speed_command((1.5, 2))
    with pytest.raises(TypeError, match="integer pulses"):
        speed_command((True, 2))


def test_stop_sends_D_0_0(emu, driver):
    driver.send(0.2, 1.0)
    driver.stop()
    assert emu.received[-1] == b"D,0,0\r"
    assert emu.wheel_pulses == (0, 0)


def test_read_odometry_and_speeds(emu, driver):
    driver.send(0.08, 0.0)  # 10 pulses per wheel
    emu.advance(0.2)
    assert driver.read_odometry() == (200, 200)
    assert driver.read_speeds() == (10, 10)
    driver.reset_odometry()
    assert driver.read_odometry() == (0, 0)
    assert emu.received[-4:] == [b"H\r", b"E\r", b"G,0,0\r", b"H\r"]


def test_close_stops_the_robot_and_later_commands_fail(emu, driver):
    driver.send(0.2, 0.0)
    driver.close()
    driver.close()  # idempotent
    assert emu.received[-1] == b"D,0,0\r" and emu.wheel_pulses == (0, 0)
    assert not driver.is_open
    with pytest.raises(DriverError, match="closed"):
        driver.send(0.1, 0.0)


def test_stats_count_commands_and_replies(emu, driver):
    driver.send(0.1, 0.0)
    driver.read_odometry()
    s = driver.stats
    counts = (s.commands, s.replies, s.timeouts, s.bad_replies, s.link_errors, s.reconnects)
    assert counts == (2, 2, 0, 0, 0, 0)


# ---------------------------------------------------------------- faults
def test_a_garbled_reply_raises_a_clear_error(emu, driver):
    emu.corrupt_next_reply()
    message = f"unexpected reply '\\x15#?' from the Khepera on {emu.port} to D,9,16"
    with pytest.raises(DriverError, match=re.escape(message)):
        driver.send(0.1, 1.0)
    assert driver.stats.bad_replies == 1
    assert np.allclose(driver.send(0.1, 0.0), [12 * P, 0.0])  # the next command works


def test_an_error_reply_z_is_an_unexpected_reply(emu, driver, monkeypatch):
    monkeypatch.setattr("flatvpc.realtime.drivers.speed_command", lambda pulses: b"X\r")
    with pytest.raises(DriverError, match=r"unexpected reply 'z' .* to X$"):
        driver.send(0.1, 0.0)


def test_a_missing_reply_raises_within_about_the_timeout(emu):
    with KheperaDriver(SerialSettings(emu.port)) as d:  # 50 ms, the default
        d.send(0.1, 0.0)
        emu.drop_link(10.0)
        t0 = time.perf_counter()
        message = f"no reply from the Khepera on {emu.port} within 50 ms"
        with pytest.raises(DriverError, match=re.escape(message)):
            d.send(0.2, 0.0)
        elapsed = time.perf_counter() - t0
        assert 0.045 <= elapsed < 0.5
        assert d.stats.timeouts == 1
        assert emu.wheel_pulses == (12, 12)  # the command was lost
        emu.restore_link()  # the link comes back: the next command goes through
        assert np.allclose(d.send(0.2, 0.0), [0.2, 0.0])
        assert emu.wheel_pulses == (25, 25)


def test_a_late_reply_is_not_taken_for_the_next_one(emu):
    with KheperaDriver(SerialSettings(emu.port, timeout_s=0.05)) as d:
        emu.delay_next_reply(0.15)
        with pytest.raises(DriverError, match="no reply"):
            d.send(0.1, 0.0)
        time.sleep(0.25)  # the late "d" is now waiting in the input buffer
        emu.corrupt_next_reply()  # garbles the reply to the resync probe
        with pytest.raises(DriverError, match="not resynchronised: no reply to the probe E"):
            d.send(0.2, 0.0)  # not acknowledged by the stale "d": not even sent
        assert emu.received[-1] == b"E\r" and emu.wheel_pulses == (12, 12)
        assert np.allclose(d.send(0.2, 0.0), [0.2, 0.0])  # the next probe is answered
        assert emu.received[-2:] == [b"H\r", b"D,25,25\r"]  # H: the reply to E may still come


def test_a_lost_serial_link_is_reopened_and_the_command_resent(emu, driver, monkeypatch):
    flaky_writes(monkeypatch, failures=1)
    assert np.allclose(driver.send(0.1, 1.0), [0.1, 7 * P / B])
    assert emu.wheel_pulses == (9, 16)
    s = driver.stats
    assert (s.link_errors, s.reconnects) == (1, 1)


def test_a_link_that_stays_lost_raises_after_the_reconnect_attempts(emu, monkeypatch):
    with KheperaDriver(SerialSettings(emu.port, timeout_s=0.5), reconnect_attempts=2) as d:
        flaky_writes(monkeypatch, failures=3)
        with pytest.raises(DriverError, match=f"serial link to {re.escape(emu.port)} lost: write failed"):
            d.send(0.1, 0.0)
        assert (d.stats.link_errors, d.stats.reconnects) == (3, 2)
        d.send(0.1, 0.0)  # the port works again: the next command reopens it
        assert emu.wheel_pulses == (12, 12)


def test_a_vanished_port_raises_a_driver_error(emu):
    d = KheperaDriver(SerialSettings(emu.port, timeout_s=0.5))
    d.send(0.1, 0.0)
    emu.close()  # the pty (the "USB adapter") disappears
    with pytest.raises(DriverError, match=f"serial link to {re.escape(emu.port)} lost"):
        d.send(0.1, 0.0)
    d.close()  # best effort: does not raise


def test_opening_a_nonexistent_port_raises_a_driver_error():
    with pytest.raises(DriverError, match="cannot open serial port /dev/no-such-khepera"):
        KheperaDriver(SerialSettings("/dev/no-such-khepera"))


def test_driver_rejects_bad_arguments(emu):
    with pytest.raises(ValueError, match="quantise"):
        KheperaDriver(SerialSettings(emu.port), KheperaActuator(quantise=False))
    with pytest.raises(ValueError, match="reconnect_attempts"):
        KheperaDriver(SerialSettings(emu.port), reconnect_attempts=-1)


# ---------------------------------------------------------------- settings
def test_serial_settings_defaults_are_9600_8N2_50ms():
    s = SerialSettings("/dev/ttyS0")
    assert (s.baudrate, s.bytesize, s.parity, s.stopbits, s.timeout_s, s.write_timeout_s) == (
        9600, 8, "N", 2, 0.05, 0.05)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("port", ""),
        ("baudrate", 0),
        ("bytesize", 9),
        ("parity", "X"),
        ("stopbits", 3),
        ("timeout_s", 0.0),
        ("timeout_s", float("inf")),
        ("write_timeout_s", -1.0),
    ],
)
def test_serial_settings_validation(field, value):
    kwargs = {"port": "/dev/ttyS0", field: value}
    with pytest.raises(ValueError, match=field):
        SerialSettings(**kwargs)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("timeout_s", True),  # before: accepted (a bool is an int)
        ("write_timeout_s", False),
        ("timeout_s", "0.05"),
        ("baudrate", 9600.0),
        ("baudrate", True),
        ("bytesize", 8.0),  # before: accepted (8.0 == 8)
        ("bytesize", [8]),
        ("stopbits", 2.0),
        ("parity", ["N"]),  # before: an unhashable value raised a TypeError naming nothing
        ("port", Path("/dev/ttyS0")),
        ("port", None),
    ],
)
def test_serial_settings_wrong_types_raise_type_error_naming_the_field(field, value):
    kwargs = {"port": "/dev/ttyS0", field: value}
    with pytest.raises(TypeError, match=rf"^{field} must be "):
        SerialSettings(**kwargs)


def test_serial_settings_keep_plain_numbers():
    s = SerialSettings("/dev/ttyS0", baudrate=np.int64(19200), timeout_s=np.float32(0.25))
    assert type(s.baudrate) is int and type(s.timeout_s) is float
    assert (s.baudrate, s.timeout_s) == (19200, 0.25)


def test_driver_arguments_of_the_wrong_type_raise_type_error_naming_them(emu):
    # before: KheperaDriver("/dev/ttyUSB0") raised AttributeError ('str' has no 'port')
    with pytest.raises(TypeError, match=r"^settings must be a SerialSettings, got str "
                                        r"'/dev/ttyUSB0' \(SerialSettings\('/dev/ttyUSB0'\)\)$"):
        KheperaDriver("/dev/ttyUSB0")
    with pytest.raises(TypeError, match=r"^actuator must be a KheperaActuator or None, got str"):
        KheperaDriver(SerialSettings(emu.port), "khepera")
    with pytest.raises(TypeError, match=r"^actuator must be a KheperaActuator or None"):
        KheperaDriver(SerialSettings(emu.port), 0)  # before: a falsy actuator was replaced
    with pytest.raises(TypeError, match=r"^reconnect_attempts must be an integer"):
        KheperaDriver(SerialSettings(emu.port), reconnect_attempts=True)
    assert emu.commands_received == 0


def test_commands_of_the_wrong_type_raise_type_error_naming_them(emu, driver):
    for v, w, name in ((True, 0.0, "v_mps"), ("0.1", 0.0, "v_mps"), (0.1, [1.0], "w_radps")):
        with pytest.raises(TypeError, match=rf"^{name} must be a real number"):
            driver.send(v, w)  # before: True and "0.1" were sent as 1 m/s and 0.1 m/s
    with pytest.raises(TypeError, match=r"^left must be an integer"):
        driver.reset_odometry(1.7, 0)  # before: truncated to 1
    assert emu.commands_received == 0
    robot = SimulatedRobot(process(None))
    with pytest.raises(TypeError, match=r"^w_radps must be a real number"):
        robot.send(0.1, "1")


# ---------------------------------------------------------------- simulated robot
def process(actuator: KheperaActuator | None) -> Process:
    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 0.5])
    return Process(cam, [0.0, 0.5, 0.0], 0.1, actuator=actuator)


def test_simulated_robot_stores_the_command_for_the_process():
    p = process(KheperaActuator())
    robot = SimulatedRobot(p)
    executed = robot.send(0.1, 1.0)
    assert np.allclose(executed, [0.1, 7 * P / B])
    assert np.array_equal(robot.command, [0.1, 1.0])
    assert np.array_equal(p.advance(robot.command), executed)  # what the process runs
    assert robot.read_odometry() is None
    robot.stop()
    assert np.array_equal(robot.command, [0.0, 0.0])
    robot.close()
    with pytest.raises(DriverError, match="closed"):
        robot.send(0.1, 0.0)


def test_simulated_robot_without_actuator_executes_the_command():
    assert np.array_equal(SimulatedRobot(process(None)).send(0.123, -0.4), [0.123, -0.4])


def test_both_drivers_satisfy_the_protocol(driver):
    assert isinstance(driver, RobotDriver)
    assert isinstance(SimulatedRobot(process(None)), RobotDriver)
