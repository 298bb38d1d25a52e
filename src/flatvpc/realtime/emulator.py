"""A Khepera II emulator behind a pseudo-terminal, for testing the serial driver.

The emulator owns both ends of a pty; a driver opens ``port`` (the slave's device path)
with pyserial like a real RS232 port. A daemon thread parses the ASCII commands on the
master side and replies per the protocol; ``advance`` moves the robot (exact unicycle).
Input is split into lines incrementally (only new bytes are searched for terminators) and an
unterminated line is capped at ``MAX_LINE_BYTES``, so a babbling host cannot make the emulator
slow (quadratic rescans) or big; an overlong line is answered ``z`` like any malformed command.
Per-command memory is bounded too: only the last ``RECEIVED_KEPT`` command lines are kept (a
30-minute soak run sends 90,000), while ``commands_received`` counts them all.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import select
import threading
import time
import tty
from collections import deque
from types import TracebackType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.models import unicycle
from flatvpc.models.khepera import KheperaActuator
from flatvpc.sim import plant as plant_model
from flatvpc.sim.plant import PlantModel

FloatArray = NDArray[np.float64]

#: Wheel travel per position-counter pulse, m.
POSITION_PULSE_M = 8e-5
#: Reply sent instead of the real one after ``corrupt_next_reply``.
GARBAGE_REPLY = b"\x15#?\r\n"

#: Longest command line kept (a valid one is under 30 bytes); the rest of a longer one is dropped.
MAX_LINE_BYTES = 256
#: The protocol's error reply: unknown, malformed, overlong or out-of-range command.
ERROR_REPLY = b"z\r\n"
#: Most recent command lines kept for ``received`` (older ones are dropped, still counted).
RECEIVED_KEPT = 10_000
#: (BIOS, protocol) versions that ``B`` reports (emulated values).
SOFTWARE_VERSION = (5, 2)

_COMMAND = re.compile(rb"^([A-Z])((?:,-?\d{1,10})*)$")  # 10 digits: no absurd numbers
_TERMINATOR = re.compile(rb"[\r\n]")
_INT32 = 2**31  # the position counters are 32-bit
_POLL_S = 0.02  # how often the thread checks for close()


class _LineBuffer:
    """Splits a byte stream into terminated lines in linear time and bounded memory.

    Only the tail after the last terminator is kept, capped at ``MAX_LINE_BYTES``: the bytes of a
    longer line are dropped up to its terminator, and the line is flagged overlong.
    """

    def __init__(self) -> None:
        self._tail = bytearray()
        self._overflow = False
        self.peak = 0  # the most bytes ever held, for tests of the bound

    def __len__(self) -> int:
        return len(self._tail)

    def feed(self, chunk: bytes) -> list[tuple[bytes, bool]]:
        """The lines (terminator included, overlong ones cut) that ``chunk`` completes."""
        lines: list[tuple[bytes, bool]] = []
        start = 0
        for match in _TERMINATOR.finditer(chunk):  # new bytes only: no rescans
            line = bytes(self._tail) + chunk[start:match.end()]
            overlong = self._overflow or len(line) > MAX_LINE_BYTES + 1
            lines.append((line[:MAX_LINE_BYTES] + line[-1:] if overlong else line, overlong))
            self._tail.clear()
            self._overflow = False
            start = match.end()
        if not self._overflow:
            self._tail += chunk[start:]
            if len(self._tail) > MAX_LINE_BYTES:
                del self._tail[MAX_LINE_BYTES:]
                self._overflow = True
        self.peak = max(self.peak, len(self._tail))
        return lines


class KheperaEmulator:
    """Emulated Khepera II on a pty: wheel speeds (pulses per 10 ms), posture, position counters.

    Commands: ``D,l,r`` / ``E`` set / read the wheel speeds, ``G,l,r`` / ``H`` set / read the
    position counters, ``B`` reads the software version; anything else is answered ``z``.

    Fault injection: ``drop_link`` ignores commands (no reply) for a while,
    ``corrupt_next_reply`` garbles one reply, ``delay_next_reply`` sends one late and ``inject``
    sends unsolicited bytes (a babbling robot). Wheel speeds beyond the actuator's maximum are
    refused with ``z``, as the robot's firmware bounds them. All state is guarded by a lock.
    """

    def __init__(self, x0_m_rad: ArrayLike, actuator: KheperaActuator | None = None,
                 plant: PlantModel | None = None) -> None:
        """``plant``: the robot off its unicycle on the floor (slip, lag, delay: a scenario's
        ``[plant]``); its wheels are still commanded and counted as the firmware does."""
        x0 = np.asarray(x0_m_rad, dtype=float).reshape(3).copy()
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"initial posture must be finite, got {x0}")
        self.actuator = actuator or KheperaActuator()
        self.plant = plant
        self._plant_state = plant.initial_state() if plant is not None else None
        self._lock = threading.Lock()
        self._x = x0
        self._speeds = (0, 0)  # pulses per 10 ms
        self._counters = np.zeros(2)  # position pulses, continuous
        self._received: deque[bytes] = deque(maxlen=RECEIVED_KEPT)
        self._commands = 0  # every command line received, also those no longer kept
        self._ignored = 0
        self._replies = 0
        self._drop_until = 0.0  # time.monotonic() until which the link is down
        self._corrupt_next: bytes | None = None
        self._delay_next_s = 0.0
        self._lines = _LineBuffer()
        self._write_lock = threading.Lock()  # replies and injected bytes are not interleaved
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)  # a host that stops reading must not hang the thread
        self._port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="khepera-emulator", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ state
    @property
    def port(self) -> str:
        """Device path of the pty slave, to open with pyserial."""
        return self._port

    @property
    def state(self) -> FloatArray:
        """Posture (x [m], y [m], theta [rad]), copy."""
        with self._lock:
            return self._x.copy()

    @property
    def wheel_pulses(self) -> tuple[int, int]:
        """Current (left, right) wheel speeds in pulses per 10 ms."""
        with self._lock:
            return self._speeds

    @property
    def counters(self) -> tuple[int, int]:
        """(left, right) position counters in pulses of 0.08 mm, as ``H`` reports them."""
        with self._lock:
            return self._counter_ints()

    @property
    def command(self) -> FloatArray:
        """Unicycle command (v [m/s], w [rad/s]) of the current wheel speeds."""
        with self._lock:
            return self._unicycle()

    @property
    def received(self) -> list[bytes]:
        """The last ``RECEIVED_KEPT`` command lines received, oldest first, with their
        terminator (e.g. ``b"D,3,-3\\r"``)."""
        with self._lock:
            return list(self._received)

    @property
    def commands_received(self) -> int:
        """Every command line received (not only those kept in ``received``)."""
        with self._lock:
            return self._commands

    @property
    def commands_ignored(self) -> int:
        """Commands received while the link was dropped."""
        with self._lock:
            return self._ignored

    @property
    def replies_sent(self) -> int:
        with self._lock:
            return self._replies

    @property
    def max_pulses(self) -> int:
        """Largest |wheel speed| ``D`` accepts, in whole pulses per 10 ms (the actuator's maximum)."""
        return math.floor(self.actuator.wheel_max_mps / self.actuator.pulse_mps + 1e-9)

    @property
    def buffered_bytes(self) -> int:
        """Bytes of an unterminated command line held now (at most ``MAX_LINE_BYTES``)."""
        return len(self._lines)

    @property
    def peak_buffered_bytes(self) -> int:
        """The most bytes of an unterminated line ever held: the input buffer's bound."""
        return self._lines.peak

    @property
    def link_up(self) -> bool:
        with self._lock:
            return time.monotonic() >= self._drop_until

    # ------------------------------------------------------------------ control
    def advance(self, dt_s: float) -> FloatArray:
        """Move the robot for ``dt_s`` s at the current wheel speeds; returns the new posture."""
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        with self._lock:
            if self.plant is not None and self._plant_state is not None:
                self._x, self._plant_state, _ = plant_model.advance(
                    self.plant, self._plant_state, self._x, self._unicycle(), dt_s)
            else:
                self._x = unicycle.step_exact(self._x, self._unicycle(), dt_s)
            travel_m = np.array(self._speeds, dtype=float) * self.actuator.pulse_mps * dt_s
            self._counters += travel_m / POSITION_PULSE_M
            return self._x.copy()

    def drop_link(self, duration_s: float) -> None:
        """Ignore every command (no reply) for ``duration_s`` s of wall-clock time."""
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"duration_s must be finite and >= 0, got {duration_s}")
        with self._lock:
            self._drop_until = time.monotonic() + duration_s

    def restore_link(self) -> None:
        """End a ``drop_link`` now."""
        with self._lock:
            self._drop_until = 0.0

    def corrupt_next_reply(self, garbage: bytes = GARBAGE_REPLY) -> None:
        """Send ``garbage`` instead of the next reply (a noisy line, a confused robot)."""
        with self._lock:
            self._corrupt_next = bytes(garbage)

    def inject(self, data: bytes) -> bool:
        """Send ``data`` unsolicited now, as a babbling robot; blocks while the host does not
        read. Returns False if the emulator closed before all of it was sent."""
        return self._write(bytes(data))

    def delay_next_reply(self, delay_s: float) -> None:
        """Send the next reply ``delay_s`` s late (a slow robot: the reply arrives after a timeout)."""
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise ValueError(f"delay_s must be finite and >= 0, got {delay_s}")
        with self._lock:
            self._delay_next_s = delay_s

    def close(self) -> None:
        """Stop the thread and close both ends of the pty; idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> KheperaEmulator:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _unicycle(self) -> FloatArray:
        left, right = (p * self.actuator.pulse_mps for p in self._speeds)
        return np.array([0.5 * (left + right), (right - left) / self.actuator.wheel_base_m])

    def _counter_ints(self) -> tuple[int, int]:
        # whole pulses travelled; the tolerance keeps float round-off (-100.00000000000003) at -100
        left, right = (math.floor(c + 1e-6) for c in self._counters)
        return left, right

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], _POLL_S)
                chunk = os.read(self._master, 1024) if ready else b""
            except BlockingIOError:
                continue
            except OSError:
                return
            for line, overlong in self._lines.feed(chunk):
                reply, delay_s = self._handle(line, overlong)
                if delay_s > 0 and self._stop.wait(delay_s):
                    return
                if reply and not self._write(reply):
                    return

    def _write(self, data: bytes) -> bool:
        """Write all of ``data`` to the master, waiting for room; False once closed or gone."""
        view = memoryview(data)
        with self._write_lock:
            while view:
                if self._stop.is_set():
                    return False
                try:
                    _, ready, _ = select.select([], [self._master], [], _POLL_S)
                    if ready:
                        view = view[os.write(self._master, view):]
                except BlockingIOError:
                    continue
                except (OSError, ValueError):
                    return False
        return True

    def _handle(self, line: bytes, overlong: bool = False) -> tuple[bytes, float]:
        """Reply to one command line (terminator included), b"" for none, and its delay in s."""
        body = line.rstrip(b"\r\n")
        if not body:
            return b"", 0.0  # an empty line, e.g. the \n of \r\n
        with self._lock:
            self._received.append(line)
            self._commands += 1
            if time.monotonic() < self._drop_until:
                self._ignored += 1
                return b"", 0.0
            reply = ERROR_REPLY if overlong else self._execute(body)
            if self._corrupt_next is not None:
                reply, self._corrupt_next = self._corrupt_next, None
            delay_s, self._delay_next_s = self._delay_next_s, 0.0
            self._replies += 1
            return reply, delay_s

    def _execute(self, body: bytes) -> bytes:
        match = _COMMAND.match(body)
        if match is None:
            return ERROR_REPLY
        letter = match.group(1).decode()
        args = [int(a) for a in match.group(2).split(b",")[1:]]
        if letter == "D" and len(args) == 2:
            if any(abs(a) > self.max_pulses for a in args):
                return ERROR_REPLY  # beyond the motors' range: refused, speeds unchanged
            self._speeds = (args[0], args[1])
            return b"d\r\n"
        if letter == "B" and not args:
            return "b,{},{}\r\n".format(*SOFTWARE_VERSION).encode()
        if letter == "E" and not args:
            return f"e,{self._speeds[0]},{self._speeds[1]}\r\n".encode()
        if letter == "H" and not args:
            left, right = self._counter_ints()
            return f"h,{left},{right}\r\n".encode()
        if letter == "G" and len(args) == 2:
            if any(not -_INT32 <= a < _INT32 for a in args):
                return ERROR_REPLY  # the counters are 32-bit
            self._counters = np.array(args, dtype=float)
            return b"g\r\n"
        return ERROR_REPLY
