"""Serial framing of the Khepera driver: late replies, stale lines, floods, bounded messages."""

import contextlib
import re
import threading
import time
from collections.abc import Iterator

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from flatvpc.realtime.drivers import (
    LATE_REPLY_TIMEOUTS,
    MAX_REPLY_BYTES,
    DriverError,
    KheperaDriver,
    SerialSettings,
)
from flatvpc.realtime.emulator import KheperaEmulator

TIMEOUT_S = 0.05
MESSAGE_MAX = 300  # 200 characters of the reply plus the port, the command and the marker


@pytest.fixture
def emu() -> Iterator[KheperaEmulator]:
    with KheperaEmulator([0.0, 0.0, 0.0]) as e:
        yield e


@pytest.fixture
def driver(emu: KheperaEmulator) -> Iterator[KheperaDriver]:
    with KheperaDriver(SerialSettings(emu.port, timeout_s=TIMEOUT_S)) as d:
        yield d


def late_then_read(emu: KheperaEmulator, driver: KheperaDriver, delay_s: float,
                   first: str) -> tuple[int, int]:
    """``first`` ("send" or "odometry") times out because its reply comes ``delay_s`` late; the
    robot then moves, and ``read_odometry`` must see the new counters (or fail), never the old."""
    driver.send(0.08, 0.0)  # 10 pulses per wheel
    emu.delay_next_reply(delay_s)
    with pytest.raises(DriverError, match=r"no reply|incomplete reply"):  # cut at the deadline
        driver.send(0.08, 0.0) if first == "send" else driver.read_odometry()
    emu.advance(0.3)  # after the late reply was computed: counters (300, 300)
    return driver.read_odometry()


# ---------------------------------------------------------------- late replies
@pytest.mark.parametrize("first", ["send", "odometry"])
def test_a_reply_just_after_the_timeout_is_not_returned_by_the_next_command(emu, driver, first):
    # before the drain, the late "d" made read_odometry fail and the late "h,0,0" was returned as
    # the counters of the next read_odometry; now the resync probe consumes it
    assert late_then_read(emu, driver, TIMEOUT_S * 1.2, first) == emu.counters == (300, 300)
    assert driver.stats.drained_bytes > 0  # the late reply was discarded before the command
    assert driver.stats.resyncs == 1


@settings(max_examples=15, deadline=None)
@given(delay_s=st.floats(0.5 * TIMEOUT_S, 6 * TIMEOUT_S), gap_s=st.floats(0.0, 3 * TIMEOUT_S))
@example(delay_s=2.5 * TIMEOUT_S, gap_s=0.0)  # fooled the driver before the resync probe
def test_a_same_letter_late_reply_is_never_taken_for_the_next_one(delay_s, gap_s):
    # H then H: the late "h,0,0" of the first read must never pass for the counters of the second
    with KheperaEmulator([0.0, 0.0, 0.0]) as emu, \
            KheperaDriver(SerialSettings(emu.port, timeout_s=TIMEOUT_S)) as driver:
        driver.send(0.08, 0.0)  # 10 pulses per wheel
        emu.delay_next_reply(delay_s)
        with contextlib.suppress(DriverError):  # answered in time when the delay is short
            assert driver.read_odometry() == (0, 0)
        emu.advance(0.3)  # the counters move on to (300, 300); the late reply says (0, 0)
        time.sleep(gap_s)
        try:
            counters = driver.read_odometry()
        except DriverError:
            counters = None
        assert emu.counters == (300, 300)
        assert counters in (None, (300, 300))  # never the stale (0, 0)
        time.sleep(delay_s)  # whatever was late has arrived by now
        emu.advance(0.1)
        assert driver.read_odometry() == emu.counters == (400, 400)  # and the link is in step again


@settings(max_examples=12, deadline=None)
# at least 1.5 timeouts late: a reply 2 % late raced the driver's deadline when the
# machine was loaded (tests on both cores), and then it was simply on time
@given(st.floats(1.5 * TIMEOUT_S, 6 * TIMEOUT_S))
def test_a_late_reply_of_another_command_never_passes_for_the_counters(delay_s):
    with KheperaEmulator([0.0, 0.0, 0.0]) as emu, \
            KheperaDriver(SerialSettings(emu.port, timeout_s=TIMEOUT_S)) as driver:
        try:
            counters = late_then_read(emu, driver, delay_s, "send")
        except DriverError:
            counters = None
        assert counters in (None, emu.counters)
        time.sleep(delay_s)  # whatever was late has arrived by now
        assert driver.read_odometry() == emu.counters


STOP_TIMEOUT_S = 0.1  # wide margins around the late reply, so the old race is hit every time


@pytest.mark.parametrize("robot_hears_the_stop", [True, False])
@pytest.mark.parametrize("stop_after", [3.3, 4.6])  # timeouts after the D; its "d" comes at 4
def test_a_stop_is_acknowledged_only_by_its_own_reply(robot_hears_the_stop, stop_after):
    # before the probe, a stop sent while the late "d" was due took that "d" for its ack: a stop
    # reported done that the robot never got (here: the robot ignores it, it still drives)
    t = STOP_TIMEOUT_S
    with KheperaEmulator([0.0, 0.0, 0.0]) as emu, \
            KheperaDriver(SerialSettings(emu.port, timeout_s=t)) as driver:
        driver.send(0.08, 0.0)
        emu.delay_next_reply(4 * t)
        t0 = time.monotonic()
        with pytest.raises(DriverError, match="no reply"):
            driver.send(0.1, 0.0)  # executed: the wheels turn at (12, 12), the "d" comes late
        time.sleep(max(0.0, t0 + stop_after * t - time.monotonic()))
        if robot_hears_the_stop:
            try:
                driver.stop()
            except DriverError:  # the probe may time out on a slow machine: the retry must work
                driver.stop()
            assert emu.wheel_pulses == (0, 0)  # returned only once the robot had stopped
            assert emu.received[-2] in (b"E\r", b"H\r", b"B\r") and emu.received[-1] == b"D,0,0\r"
        else:
            emu.drop_link(60.0)  # the robot ignores every command from now on
            with pytest.raises(DriverError, match="not resynchronised"):
                driver.stop()
            assert b"D,0,0\r" not in emu.received  # not sent on an unsynchronised link
            assert emu.wheel_pulses == (12, 12)
            emu.restore_link()
            driver.stop()
            assert emu.received[-2] in (b"E\r", b"H\r", b"B\r") and emu.received[-1] == b"D,0,0\r"
            assert emu.wheel_pulses == (0, 0)
        assert driver.stats.resyncs >= 1


def test_a_probe_never_reuses_the_letter_of_a_reply_still_due():
    # the reply of an earlier, unanswered probe of the same letter could pass for the new one's
    t = 0.02
    with KheperaEmulator([0.0, 0.0, 0.0]) as emu, \
            KheperaDriver(SerialSettings(emu.port, timeout_s=t)) as driver:
        emu.drop_link(60.0)
        with pytest.raises(DriverError, match="no reply"):
            driver.read_speeds()  # an "e" is due
        with pytest.raises(DriverError, match="not resynchronised: no reply to the probe H"):
            driver.send(0.0, 0.0)
        with pytest.raises(DriverError, match="not resynchronised: no reply to the probe B"):
            driver.send(0.0, 0.0)
        written = emu.commands_received
        with pytest.raises(DriverError, match=r"no reply to B, E, H, still due \(no probe letter is free\)"):
            driver.send(0.0, 0.0)  # no letter left that no late reply can carry: it only listens
        assert emu.commands_received == written  # nothing was written
        assert len(driver._due) == 3  # bounded: one reply due per probe letter at most
        emu.restore_link()
        time.sleep(LATE_REPLY_TIMEOUTS * t)  # the replies still missing are now taken as lost
        driver.send(0.0, 0.0)
        assert emu.received == [b"E\r", b"H\r", b"B\r", b"E\r", b"D,0,0\r"]
        s = driver.stats
        assert (s.commands, s.replies, s.resyncs, s.resync_failures, s.timeouts) == (2, 1, 3, 3, 1)


@pytest.mark.parametrize("before", [b"#" * 250, b"#" * 1000, b"d\r\n#", b"h,1,2\r\nxx"])
def test_the_probe_reply_is_found_at_the_end_of_a_garbage_line(before):
    # the unterminated tail of a garbled reply runs into the probe's reply, even across the
    # MAX_REPLY_BYTES cut (250 bytes: the cut falls between "e,1,2\r" and "\n")
    settings_ = SerialSettings("loop://", 115200, timeout_s=TIMEOUT_S, write_timeout_s=1.0)
    with KheperaDriver(settings_) as driver:  # loop:// reads back what is written
        driver._due = [("d", time.monotonic()), ("e", time.monotonic())]  # a "D", then a probe "E"
        driver._port.write(before + b"e,1,2\r\n")
        assert driver._await_due(driver._port, "d") and driver._due == []
        driver._due = [("e", time.monotonic())]
        driver._port.write(before + b"e,1\r\n")  # no reply of the probe: it times out
        assert not driver._await_due(driver._port, "d") and len(driver._due) == 1


def test_a_reply_of_an_earlier_probe_settles_what_was_sent_before_it():
    with KheperaDriver(SerialSettings("loop://", 115200, timeout_s=TIMEOUT_S)) as driver:
        now = time.monotonic()
        driver._due = [("d", now), ("e", now), ("h", now)]  # "D", probes "E" then "H"
        driver._port.write(b"d\r\ne,0,0\r\n")  # the reply to "H" has not come (yet)
        assert driver._await_due(driver._port, "d")  # no "d" can come but the next command's
        assert [due for due, _ in driver._due] == ["h"]
        driver._due = [("d", now), ("e", now), ("h", now)]
        driver._port.write(b"d\r\ne,0,0\r\n")
        assert not driver._await_due(driver._port, "h")  # the late "h" may come: not in step


def test_a_reply_line_of_another_command_is_skipped_and_counted(emu, driver):
    emu.corrupt_next_reply(b"e,5,5\r\nd\r\nh,1,2\r\n")  # two stale lines before the reply
    assert driver.read_odometry() == (1, 2)
    assert driver.stats.stale_replies == 2 and driver.stats.replies == 1
    assert driver.read_speeds() == (0, 0)  # next exchange fine


def test_the_error_reply_z_is_not_skipped_as_stale(emu, driver):
    emu.corrupt_next_reply(b"z\r\n")
    with pytest.raises(DriverError, match="unexpected reply 'z'"):
        driver.read_odometry()
    assert driver.stats.stale_replies == 0


# ---------------------------------------------------------------- floods and garbage
@pytest.mark.parametrize("garbage", [b"#" * 20_000, b"\x15\xff\x00" * 7_000, b"d" + b"x" * 20_000])
def test_a_20kB_garbage_reply_gives_a_short_error_and_the_link_recovers(emu, driver, garbage):
    emu.corrupt_next_reply(garbage)
    t0 = time.perf_counter()
    with pytest.raises(DriverError, match=rf"overlong reply .*\(over {MAX_REPLY_BYTES} bytes\)") as info:
        driver.read_odometry()
    assert time.perf_counter() - t0 < 0.5
    message = str(info.value)
    assert len(message) <= MESSAGE_MAX and re.search(r"\.\.\.\(\+\d+ bytes\)", message)
    assert driver.read_odometry() == emu.counters  # the rest was drained
    assert (driver.stats.resyncs, driver.stats.resync_failures) == (1, 0)  # the probe's reply came


def test_a_long_garbage_line_is_quoted_with_at_most_200_characters(emu, driver):
    emu.corrupt_next_reply(b"d" + b"x" * 240 + b"\r\n")  # one line, under the size bound
    with pytest.raises(DriverError, match=r"unexpected reply 'dx+'\.\.\.\(\+41 bytes\)") as info:
        driver.send(0.0, 0.0)
    quoted = re.search(r"'(.*)'\.\.\.", str(info.value))
    assert quoted is not None and len(quoted.group(1)) == 200


def flood(emu: KheperaEmulator, data: bytes, done: threading.Event) -> threading.Thread:
    """A thread sending ``data`` again and again until ``done`` (a babbling robot)."""
    def run() -> None:
        while not done.is_set() and emu.inject(data):
            pass

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


@pytest.mark.parametrize("data", [b"e,1,1\r\n" * 64, b"\r\n" * 64, b"d\r\n" * 64])
def test_a_line_flood_without_the_reply_fails_within_about_the_timeout(data):
    done = threading.Event()
    with KheperaEmulator([0.0, 0.0, 0.0]) as emu, \
            KheperaDriver(SerialSettings(emu.port, timeout_s=TIMEOUT_S)) as driver:
        emu.drop_link(60.0)  # the robot never answers, it only babbles
        thread = flood(emu, data, done)
        try:
            for _ in range(3):  # the first may catch a cut line; then the link is dirty
                t0 = time.perf_counter()
                with pytest.raises(DriverError) as info:
                    driver.read_odometry()
                elapsed = time.perf_counter() - t0
                assert elapsed < 2 * TIMEOUT_S + 0.2  # at most the probe's timeout and the command's
                assert len(str(info.value)) <= MESSAGE_MAX
            assert "no reply" in str(info.value)  # the last one: only stale lines came
            assert driver.stats.stale_replies > 0
        finally:
            done.set()
            emu.restore_link()
    thread.join(timeout=1.0)
    assert not thread.is_alive()


def test_a_garbage_flood_without_line_ends_does_not_hang(emu, driver):
    done = threading.Event()
    emu.drop_link(60.0)
    thread = flood(emu, b"#" * 4096, done)
    try:
        for _ in range(3):
            t0 = time.perf_counter()
            with pytest.raises(DriverError) as info:
                driver.read_speeds()
            assert time.perf_counter() - t0 < 2 * TIMEOUT_S + 0.2
            assert len(str(info.value)) <= MESSAGE_MAX
    finally:
        done.set()
    thread.join(timeout=1.0)


@settings(max_examples=25, deadline=None)
@given(st.binary(max_size=3000))
def test_any_garbage_reply_gives_a_bounded_error_or_a_genuine_ack(garbage):
    with KheperaEmulator([0.0, 0.0, 0.0]) as emu, \
            KheperaDriver(SerialSettings(emu.port, timeout_s=TIMEOUT_S)) as driver:
        emu.corrupt_next_reply(garbage)
        t0 = time.perf_counter()
        try:
            driver.send(0.0, 0.0)
        except DriverError as exc:
            assert len(str(exc)) <= MESSAGE_MAX
        else:  # accepted only when a "d" line came before any other non-stale line
            lines = [line.strip() for line in garbage.split(b"\n")]
            assert b"d" in lines
        assert time.perf_counter() - t0 < TIMEOUT_S + 0.2
