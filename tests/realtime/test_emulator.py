"""The Khepera II emulator: protocol round trips over its pty, exact motion, fault injection."""

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
import serial

from flatvpc.models import unicycle
from flatvpc.realtime.emulator import (
    ERROR_REPLY,
    GARBAGE_REPLY,
    MAX_LINE_BYTES,
    RECEIVED_KEPT,
    SOFTWARE_VERSION,
    KheperaEmulator,
)
from flatvpc.sim.process import KheperaActuator

B, P = 0.052, 0.008  # wheel base (m), speed pulse (m/s)


@pytest.fixture
def emu() -> Iterator[KheperaEmulator]:
    with KheperaEmulator([0.1, -0.2, 0.3]) as e:
        yield e


@pytest.fixture
def link(emu: KheperaEmulator) -> Iterator[serial.Serial]:
    port = serial.Serial(emu.port, baudrate=9600, stopbits=2, timeout=1.0)
    yield port
    port.close()


def ask(link: serial.Serial, command: bytes) -> bytes:
    link.write(command)
    return link.readline()


def test_port_is_the_pty_slave_device(emu):
    assert emu.port.startswith("/dev/")
    assert emu.wheel_pulses == (0, 0)
    assert np.array_equal(emu.state, [0.1, -0.2, 0.3])


def test_D_sets_the_wheel_speeds_and_E_reads_them(emu, link):
    assert ask(link, b"D,5,-3\r") == b"d\r\n"
    assert emu.wheel_pulses == (5, -3)
    assert ask(link, b"E\r") == b"e,5,-3\r\n"
    assert ask(link, b"D,-12,40\n") == b"d\r\n"  # \n terminates a command too
    assert ask(link, b"E\r\n") == b"e,-12,40\r\n"  # \r\n is one terminator, one reply
    assert emu.received == [b"D,5,-3\r", b"E\r", b"D,-12,40\n", b"E\r"]
    assert emu.commands_received == 4 and emu.replies_sent == 4
    assert np.allclose(emu.command, [0.5 * (-12 + 40) * P, (40 + 12) * P / B], rtol=0, atol=1e-15)


def test_a_command_split_over_several_writes_is_assembled(emu, link):
    link.write(b"D,1")
    link.flush()
    time.sleep(0.05)
    assert ask(link, b"7,-2\r") == b"d\r\n"
    assert emu.wheel_pulses == (17, -2)


def test_H_reads_the_position_counters_after_advance_and_G_sets_them(emu, link):
    assert ask(link, b"H\r") == b"h,0,0\r\n"
    ask(link, b"D,10,-20\r")
    emu.advance(0.5)  # 10 pulses/10 ms = 1 position pulse/10 ms -> 500 and -1000
    assert ask(link, b"H\r") == b"h,500,-1000\r\n"
    emu.advance(0.1)
    assert emu.counters == (600, -1200)
    assert ask(link, b"G,7,-8\r") == b"g\r\n"
    assert ask(link, b"H\r") == b"h,7,-8\r\n"
    ask(link, b"D,-10,0\r")
    for _ in range(10):  # float round-off must not lose a pulse
        emu.advance(0.1)
    assert ask(link, b"H\r") == b"h,-993,-8\r\n"


def test_B_reads_the_software_version(emu, link):
    assert ask(link, b"B\r") == b"b,%d,%d\r\n" % SOFTWARE_VERSION
    assert ask(link, b"B,1\r") == b"z\r\n"


@pytest.mark.parametrize(
    "command", [b"X\r", b"D,1\r", b"D,1,2,3\r", b"d,1,2\r", b"D,a,2\r", b"E,1\r", b"D 1 2\r"]
)
def test_an_unknown_or_malformed_command_is_answered_z(emu, link, command):
    ask(link, b"D,3,4\r")
    assert ask(link, command) == b"z\r\n"
    assert emu.wheel_pulses == (3, 4)  # unchanged


def test_advance_integrates_exactly_like_the_unicycle(emu, link):
    x = emu.state
    for pulses, dt in [((9, 16), 0.1), ((-25, -25), 0.25), ((-13, 13), 0.1), ((64, 125), 0.05)]:
        ask(link, b"D,%d,%d\r" % pulses)
        left, right = pulses
        u = np.array([0.5 * (left + right) * P, (right - left) * P / B])
        x = unicycle.step_exact(x, u, dt)
        assert np.array_equal(emu.advance(dt), x)
        assert np.array_equal(emu.state, x)
    # (9, 16) for 0.1 s from theta = 0.3: an arc of 0.1 m/s, 1.0769 rad/s
    first = unicycle.step_exact([0.1, -0.2, 0.3], [0.1, 7 * P / B], 0.1)
    assert first[2] == pytest.approx(0.3 + 0.1 * 7 * P / B, abs=1e-15)


def test_advance_uses_the_actuators_wheel_base():
    with KheperaEmulator([0.0, 0.0, 0.0], KheperaActuator(wheel_base_m=0.1)) as e:
        link = serial.Serial(e.port, timeout=1.0)
        assert ask(link, b"D,-5,5\r") == b"d\r\n"
        link.close()
        assert np.allclose(e.advance(1.0), [0.0, 0.0, 10 * P / 0.1], rtol=0, atol=1e-15)


def test_drop_link_ignores_commands_until_the_time_has_passed(emu, link):
    ask(link, b"D,1,1\r")
    emu.drop_link(0.4)
    assert not emu.link_up
    link.timeout = 0.1
    assert ask(link, b"D,2,2\r") == b""  # no reply during the drop ...
    assert emu.wheel_pulses == (1, 1)  # ... and the command is ignored
    assert emu.commands_ignored == 1
    time.sleep(0.35)
    assert emu.link_up
    link.timeout = 1.0
    assert ask(link, b"D,3,3\r") == b"d\r\n"
    assert emu.wheel_pulses == (3, 3)


def test_restore_link_ends_a_drop_early(emu, link):
    emu.drop_link(60.0)
    link.timeout = 0.1
    assert ask(link, b"E\r") == b""
    emu.restore_link()
    assert ask(link, b"E\r") == b"e,0,0\r\n"


def test_corrupt_next_reply_garbles_exactly_one_reply(emu, link):
    emu.corrupt_next_reply()
    assert ask(link, b"D,4,4\r") == GARBAGE_REPLY
    assert emu.wheel_pulses == (4, 4)  # the command itself was executed
    assert ask(link, b"E\r") == b"e,4,4\r\n"


def test_delay_next_reply_sends_it_late(emu, link):
    emu.delay_next_reply(0.2)
    link.timeout = 0.05
    t0 = time.perf_counter()
    assert ask(link, b"D,6,6\r") == b""
    link.timeout = 1.0
    assert link.readline() == b"d\r\n"
    assert time.perf_counter() - t0 >= 0.19


def test_close_stops_the_thread_and_is_idempotent():
    e = KheperaEmulator([0.0, 0.0, 0.0])
    e.close()
    e.close()
    assert not e._thread.is_alive()


@pytest.mark.parametrize("bad", [[0.0, math.nan, 0.0]])
def test_rejects_a_nonfinite_posture(bad):
    with pytest.raises(ValueError, match="finite"):
        KheperaEmulator(bad)


def test_rejects_a_negative_step(emu):
    with pytest.raises(ValueError, match="dt_s"):
        emu.advance(-0.1)


# ---------------------------------------------------------------- speed limits and input bounds
@pytest.mark.parametrize(
    "command",
    [b"D,126,0\r", b"D,0,-126\r", b"D,-126,-126\r", b"D,1000,1000\r",
     b"D,12345678901,1\r",  # 11 digits: an absurdly long number
     b"D,1," + b"9" * 200 + b"\r", b"D,-" + b"0" * 100 + b"1,1\r"],
)
def test_D_beyond_the_actuators_maximum_is_refused_with_z(emu, link, command):
    assert emu.max_pulses == 125  # 1 m/s in pulses of 8 mm/s
    ask(link, b"D,3,4\r")
    assert ask(link, command) == ERROR_REPLY == b"z\r\n"
    assert emu.wheel_pulses == (3, 4)  # unchanged
    assert ask(link, b"D,125,-125\r") == b"d\r\n"  # the maximum itself is fine
    assert emu.wheel_pulses == (125, -125)


def test_the_speed_limit_follows_the_actuator():
    with KheperaEmulator([0.0, 0.0, 0.0], KheperaActuator(wheel_max_mps=0.5)) as e:
        link = serial.Serial(e.port, timeout=1.0)
        assert e.max_pulses == 62  # 62.5 pulses, rounded down to whole ones
        assert ask(link, b"D,62,-62\r") == b"d\r\n"
        assert ask(link, b"D,63,0\r") == b"z\r\n"
        link.close()
        assert e.wheel_pulses == (62, -62)


def test_G_beyond_32_bits_is_refused_with_z(emu, link):
    assert ask(link, b"G,2147483648,0\r") == b"z\r\n"
    assert ask(link, b"G,-2147483648,2147483647\r") == b"g\r\n"
    assert emu.counters == (-2147483648, 2147483647)


def test_a_1MB_unterminated_line_is_bounded_and_the_next_command_answered_promptly(emu, link):
    t0 = time.perf_counter()
    link.write(b"#" * 1_000_000)  # no terminator: one overlong line
    link.write(b"\rE\r")
    assert link.readline() == b"z\r\n"  # the overlong line, as one malformed command
    assert link.readline() == b"e,0,0\r\n"
    assert time.perf_counter() - t0 < 3.0  # linear: a rescan per read would take far longer
    assert emu.peak_buffered_bytes <= MAX_LINE_BYTES
    assert emu.buffered_bytes == 0
    assert len(emu.received[-2]) == MAX_LINE_BYTES + 1  # kept cut, with its terminator


def test_an_overlong_line_then_a_valid_one_in_the_same_write(emu, link):
    link.write(b"D,1,1" + b"0" * 5000 + b"\nD,7,-7\r")
    assert link.readline() == b"z\r\n"
    assert link.readline() == b"d\r\n"
    assert emu.wheel_pulses == (7, -7)


def test_many_short_commands_in_one_write_are_all_answered(emu, link):
    link.write(b"E\r" * 500)
    replies = [link.readline() for _ in range(500)]
    assert replies == [b"e,0,0\r\n"] * 500
    assert emu.buffered_bytes == 0


def test_corrupt_next_reply_sends_the_given_garbage(emu, link):
    emu.corrupt_next_reply(b"#" * 5000)
    link.write(b"E\r")
    assert link.read(5000) == b"#" * 5000  # a host that reads slowly gets all of it
    assert ask(link, b"E\r") == b"e,0,0\r\n"


def test_inject_sends_unsolicited_bytes(emu, link):
    assert emu.inject(b"e,1,1\r\n")
    assert link.readline() == b"e,1,1\r\n"
    assert emu.commands_received == 0


def test_close_does_not_hang_while_the_host_does_not_read():
    e = KheperaEmulator([0.0, 0.0, 0.0])
    link = serial.Serial(e.port, timeout=1.0)
    e.corrupt_next_reply(b"#" * 200_000)  # more than the pty holds: the thread waits for room
    link.write(b"E\r")
    time.sleep(0.1)
    t0 = time.perf_counter()
    e.close()
    assert time.perf_counter() - t0 < 1.0 and not e._thread.is_alive()
    assert not e.inject(b"x")  # closed
    link.close()


def test_received_keeps_a_bounded_tail_and_counts_every_command(emu, link):
    # a 30-minute soak run sends 90,000 commands: the log of them must not grow without bound
    assert ask(link, b"D,1,1\r") == b"d\r\n"
    t0 = time.perf_counter()
    for i in range(1, 19_999):  # straight to the handler: the pty round trip is too slow
        assert emu._handle(b"G,%d,0\r" % i) == (b"g\r\n", 0.0)
    assert time.perf_counter() - t0 < 3.0
    assert ask(link, b"H\r") == b"h,19998,0\r\n"  # the round trip still works
    received = emu.received
    assert emu.commands_received == 20_000 and emu.replies_sent == 20_000
    assert len(received) == RECEIVED_KEPT == 10_000
    assert received[0] == b"G,%d,0\r" % (20_000 - RECEIVED_KEPT) and received[-1] == b"H\r"
    assert isinstance(received, list) and len(emu._received) == RECEIVED_KEPT
