"""Serial framing of the Khepera driver: late replies, stale lines, floods, bounded messages."""

import re
import threading
import time
from collections.abc import Iterator

import pytest
from hypothesis import given, settings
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
    with pytest.raises(DriverError, match="no reply"):
        driver.send(0.08, 0.0) if first == "send" else driver.read_odometry()
    emu.advance(0.3)  # after the late reply was computed: counters (300, 300)
    return driver.read_odometry()


# ---------------------------------------------------------------- late replies
@pytest.mark.parametrize("first", ["send", "odometry"])
def test_a_reply_just_after_the_timeout_is_not_returned_by_the_next_command(emu, driver, first):
    # before the fix, the late "d" made read_odometry fail and the late "h,0,0" was returned as
    # the counters of the next read_odometry
    assert late_then_read(emu, driver, TIMEOUT_S * 1.2, first) == emu.counters == (300, 300)
    assert driver.stats.drained_bytes > 0  # the late reply was drained before the command


@settings(max_examples=12, deadline=None)
@given(st.floats(1.02 * TIMEOUT_S, (LATE_REPLY_TIMEOUTS - 0.3) * TIMEOUT_S))
def test_a_same_letter_late_reply_is_never_taken_for_the_next_one(delay_s):
    with KheperaEmulator([0.0, 0.0, 0.0]) as emu, \
            KheperaDriver(SerialSettings(emu.port, timeout_s=TIMEOUT_S)) as driver:
        try:
            counters = late_then_read(emu, driver, delay_s, "odometry")
        except DriverError:
            counters = None
        assert counters in (None, emu.counters)
        assert counters != (0, 0)  # the stale counters
        assert driver.read_odometry() == emu.counters  # and the link is in step again


@settings(max_examples=12, deadline=None)
@given(st.floats(1.02 * TIMEOUT_S, 6 * TIMEOUT_S))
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
                assert elapsed < (LATE_REPLY_TIMEOUTS + 2) * TIMEOUT_S + 0.2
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
            assert time.perf_counter() - t0 < (LATE_REPLY_TIMEOUTS + 2) * TIMEOUT_S + 0.2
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
