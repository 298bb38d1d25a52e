"""A Khepera II emulator behind a pseudo-terminal, for testing the serial driver.

The emulator owns both ends of a pty; a driver opens ``port`` (the slave's device path)
with pyserial like a real RS232 port. A daemon thread parses the ASCII commands on the
master side and replies per the protocol; ``advance`` moves the robot (exact unicycle).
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
from types import TracebackType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.models import unicycle
from flatvpc.models.khepera import KheperaActuator

FloatArray = NDArray[np.float64]

#: Wheel travel per position-counter pulse, m.
POSITION_PULSE_M = 8e-5
#: Reply sent instead of the real one after ``corrupt_next_reply``.
GARBAGE_REPLY = b"\x15#?\r\n"

_COMMAND = re.compile(rb"^([A-Z])((?:,-?\d+)*)$")
_POLL_S = 0.02  # how often the thread checks for close()


class KheperaEmulator:
    """Emulated Khepera II on a pty: wheel speeds (pulses per 10 ms), posture, position counters.

    Fault injection: ``drop_link`` ignores commands (no reply) for a while,
    ``corrupt_next_reply`` garbles one reply and ``delay_next_reply`` sends one late.
    All state is guarded by a lock.
    """

    def __init__(self, x0_m_rad: ArrayLike, actuator: KheperaActuator | None = None) -> None:
        x0 = np.asarray(x0_m_rad, dtype=float).reshape(3).copy()
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"initial posture must be finite, got {x0}")
        self.actuator = actuator or KheperaActuator()
        self._lock = threading.Lock()
        self._x = x0
        self._speeds = (0, 0)  # pulses per 10 ms
        self._counters = np.zeros(2)  # position pulses, continuous
        self._received: list[bytes] = []
        self._ignored = 0
        self._replies = 0
        self._drop_until = 0.0  # time.monotonic() until which the link is down
        self._corrupt_next = False
        self._delay_next_s = 0.0
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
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
        """Every command line received, with its terminator (e.g. ``b"D,3,-3\\r"``)."""
        with self._lock:
            return list(self._received)

    @property
    def commands_received(self) -> int:
        with self._lock:
            return len(self._received)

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
    def link_up(self) -> bool:
        with self._lock:
            return time.monotonic() >= self._drop_until

    # ------------------------------------------------------------------ control
    def advance(self, dt_s: float) -> FloatArray:
        """Move the robot for ``dt_s`` s at the current wheel speeds; returns the new posture."""
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        with self._lock:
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

    def corrupt_next_reply(self) -> None:
        """Send garbage (``GARBAGE_REPLY``) instead of the next reply."""
        with self._lock:
            self._corrupt_next = True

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
        pending = b""
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], _POLL_S)
                if not ready:
                    continue
                pending += os.read(self._master, 1024)
            except OSError:
                return
            *lines, pending = re.split(rb"(?<=[\r\n])", pending)
            for line in lines:
                reply, delay_s = self._handle(line)
                if delay_s > 0 and self._stop.wait(delay_s):
                    return
                if reply:
                    with contextlib.suppress(OSError):
                        os.write(self._master, reply)

    def _handle(self, line: bytes) -> tuple[bytes, float]:
        """Reply to one command line (terminator included), b"" for none, and its delay in s."""
        body = line.rstrip(b"\r\n")
        if not body:
            return b"", 0.0  # an empty line, e.g. the \n of \r\n
        with self._lock:
            self._received.append(line)
            if time.monotonic() < self._drop_until:
                self._ignored += 1
                return b"", 0.0
            reply = self._execute(body)
            if self._corrupt_next:
                self._corrupt_next = False
                reply = GARBAGE_REPLY
            delay_s, self._delay_next_s = self._delay_next_s, 0.0
            self._replies += 1
            return reply, delay_s

    def _execute(self, body: bytes) -> bytes:
        match = _COMMAND.match(body)
        if match is None:
            return b"z\r\n"
        letter = match.group(1).decode()
        args = [int(a) for a in match.group(2).split(b",")[1:]]
        if letter == "D" and len(args) == 2:
            self._speeds = (args[0], args[1])
            return b"d\r\n"
        if letter == "E" and not args:
            return f"e,{self._speeds[0]},{self._speeds[1]}\r\n".encode()
        if letter == "H" and not args:
            left, right = self._counter_ints()
            return f"h,{left},{right}\r\n".encode()
        if letter == "G" and len(args) == 2:
            self._counters = np.array(args, dtype=float)
            return b"g\r\n"
        return b"z\r\n"
