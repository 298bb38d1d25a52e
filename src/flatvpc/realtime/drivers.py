"""Robot drivers: the Khepera II over RS232 (ASCII protocol) and a simulated robot.

Khepera II protocol: a command is a capital letter, optional comma-separated integer
arguments and a carriage return; the robot answers with the lower-case letter, its values
and ``"\\r\\n"``. ``D,l,r`` sets the wheel speeds in pulses per 10 ms (1 pulse = 8 mm/s),
``E`` reads them, ``H`` reads the position counters (1 pulse = 0.08 mm of wheel travel),
``G,l,r`` sets the counters; an unknown command is answered ``z``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import re
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
import serial
from numpy.typing import NDArray

from flatvpc.models.khepera import KheperaActuator

if TYPE_CHECKING:  # the simulated robot only needs the process's interface
    from flatvpc.sim.process import Process

FloatArray = NDArray[np.float64]

_PAIR_REPLY = re.compile(r"^([a-z]),(-?\d+),(-?\d+)$")
_LINK_ERRORS: tuple[type[Exception], ...] = (serial.SerialException, OSError)
try:  # pyserial lets termios errors through on POSIX (e.g. flushing a vanished pty)
    import termios

    _LINK_ERRORS += (termios.error,)
except ImportError:  # pragma: no cover - Windows
    pass


class DriverError(RuntimeError):
    """The robot could not be driven: no reply, a wrong reply or a lost serial link."""


@runtime_checkable
class RobotDriver(Protocol):
    """What the real-time loop needs from a robot."""

    def send(self, v_mps: float, w_radps: float) -> FloatArray:
        """Command (v, w); returns the (v, w) the robot will execute after conversion."""
        ...

    def stop(self) -> None:
        """Stop the wheels."""
        ...

    def read_odometry(self) -> tuple[int, int] | None:
        """(left, right) position counters in pulses of 0.08 mm, or None if there are none."""
        ...

    def close(self) -> None:
        """Stop the robot (best effort) and release the link."""
        ...


@dataclass(frozen=True)
class SerialSettings:
    """RS232 link to the Khepera II: 9600 baud, 8N2 by default; timeouts in s."""

    port: str
    baudrate: int = 9600
    bytesize: int = 8
    parity: str = "N"
    stopbits: int = 2
    timeout_s: float = 0.05
    write_timeout_s: float = 0.05

    def __post_init__(self) -> None:
        if not isinstance(self.port, str) or not self.port:
            raise ValueError(f"port must be a non-empty string, got {self.port!r}")
        if isinstance(self.baudrate, bool) or not isinstance(self.baudrate, int) or self.baudrate <= 0:
            raise ValueError(f"baudrate must be a positive integer, got {self.baudrate!r}")
        if self.bytesize not in (5, 6, 7, 8):
            raise ValueError(f"bytesize must be 5, 6, 7 or 8, got {self.bytesize!r}")
        if self.parity not in serial.PARITY_NAMES:
            raise ValueError(f"parity must be one of {''.join(serial.PARITY_NAMES)}, got {self.parity!r}")
        if self.stopbits not in (1, 2):
            raise ValueError(f"stopbits must be 1 or 2, got {self.stopbits!r}")
        for name in ("timeout_s", "write_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


@dataclass
class LinkStats:
    """Diagnostics of a serial link (counts since the driver was opened)."""

    commands: int = 0  # commands written
    replies: int = 0  # well-formed replies received
    timeouts: int = 0  # commands without any reply within the timeout
    bad_replies: int = 0  # wrong, garbled or incomplete replies
    link_errors: int = 0  # serial exceptions (port gone, I/O error)
    reconnects: int = 0  # successful reopenings of the port


def speed_command(pulses: tuple[int, int]) -> bytes:
    """``D,l,r\\r``: the Khepera II command setting the wheel speeds in pulses per 10 ms."""
    left, right = pulses
    for value in (left, right):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise TypeError(f"wheel speeds must be integer pulses, got {value!r}")
    return f"D,{int(left)},{int(right)}\r".encode("ascii")


class KheperaDriver:
    """Khepera II over a serial port: (v, w) -> ``D,l,r`` with the actuator's conversion.

    Every command flushes the input buffer first, so a late reply to an earlier command
    cannot be taken for the reply to this one. A serial exception (port gone) makes the
    driver reopen the port up to ``reconnect_attempts`` times, resending the command.
    """

    def __init__(self, settings: SerialSettings, actuator: KheperaActuator | None = None,
                 reconnect_attempts: int = 1) -> None:
        if isinstance(reconnect_attempts, bool) or not isinstance(reconnect_attempts, int) \
                or reconnect_attempts < 0:
            raise ValueError(f"reconnect_attempts must be an integer >= 0, got {reconnect_attempts!r}")
        actuator = actuator or KheperaActuator()
        if not actuator.quantise:
            raise ValueError("the Khepera takes whole speed pulses: the actuator must quantise")
        self.settings = settings
        self.actuator = actuator
        self.reconnect_attempts = reconnect_attempts
        self._stats = LinkStats()
        self._closed = False
        self._port: serial.SerialBase | None = None
        try:
            self._port = self._open()
        except (*_LINK_ERRORS, ValueError) as exc:
            raise DriverError(f"cannot open serial port {settings.port}: {exc}") from exc

    # ------------------------------------------------------------------ public API
    @property
    def port(self) -> str:
        return self.settings.port

    @property
    def stats(self) -> LinkStats:
        """A copy of the link diagnostics."""
        return dataclasses.replace(self._stats)

    @property
    def is_open(self) -> bool:
        return not self._closed

    def send(self, v_mps: float, w_radps: float) -> FloatArray:
        """Send (v [m/s], w [rad/s]); returns the (v, w) the robot executes (whole pulses)."""
        u = np.array([v_mps, w_radps], dtype=float)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"command (v, w) must be finite, got ({v_mps}, {w_radps})")
        self._expect_ack(speed_command(self.actuator.pulses(u)), "d")
        return self.actuator.executed(u)

    def stop(self) -> None:
        """Set both wheel speeds to zero (``D,0,0``); raises DriverError if it cannot."""
        self._expect_ack(speed_command((0, 0)), "d")

    def read_odometry(self) -> tuple[int, int]:
        """(left, right) position counters (``H``), in pulses of 0.08 mm."""
        return self._expect_pair(b"H\r", "h")

    def read_speeds(self) -> tuple[int, int]:
        """(left, right) wheel speeds (``E``), in pulses per 10 ms."""
        return self._expect_pair(b"E\r", "e")

    def reset_odometry(self, left: int = 0, right: int = 0) -> None:
        """Set the position counters (``G,l,r``), in pulses of 0.08 mm."""
        self._expect_ack(f"G,{int(left)},{int(right)}\r".encode("ascii"), "g")

    def close(self) -> None:
        """Try to stop the robot, then close the port; idempotent."""
        if self._closed:
            return
        with contextlib.suppress(DriverError):
            self.stop()
        self._closed = True
        self._drop_port()

    def __enter__(self) -> KheperaDriver:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _open(self) -> serial.SerialBase:
        s = self.settings
        return serial.serial_for_url(
            s.port, baudrate=s.baudrate, bytesize=s.bytesize, parity=s.parity, stopbits=s.stopbits,
            timeout=s.timeout_s, write_timeout=s.write_timeout_s,
        )

    def _drop_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(*_LINK_ERRORS):
                port.close()

    def _transact(self, command: bytes) -> str:
        """Write ``command``, return its reply line (stripped); reopens the port on link errors."""
        if self._closed:
            raise DriverError(f"the Khepera driver on {self.port} is closed")
        errors: list[Exception] = []
        for attempt in range(self.reconnect_attempts + 1):
            try:
                if self._port is None or attempt > 0:
                    self._drop_port()
                    self._port = self._open()
                    self._stats.reconnects += 1
                return self._exchange(self._port, command)
            except _LINK_ERRORS as exc:
                self._stats.link_errors += 1
                errors.append(exc)
                self._drop_port()
        first, last = errors[0], errors[-1]
        detail = f"{first}" if last is first else f"{first}; reopening failed: {last}"
        raise DriverError(f"serial link to {self.port} lost: {detail}")

    def _exchange(self, port: serial.SerialBase, command: bytes) -> str:
        port.reset_input_buffer()
        port.write(command)
        self._stats.commands += 1
        raw = port.read_until(b"\n")
        if not raw:
            self._stats.timeouts += 1
            raise DriverError(
                f"no reply from the Khepera on {self.port} within {1000 * self.settings.timeout_s:.0f} ms")
        text = raw.decode("ascii", errors="replace").strip()
        if not raw.endswith(b"\n"):
            self._stats.bad_replies += 1
            raise DriverError(
                f"incomplete reply {text!r} from the Khepera on {self.port} to {_label(command)}")
        return text

    def _bad_reply(self, reply: str, command: bytes) -> DriverError:
        self._stats.bad_replies += 1
        return DriverError(f"unexpected reply {reply!r} from the Khepera on {self.port} to {_label(command)}")

    def _expect_ack(self, command: bytes, ack: str) -> None:
        reply = self._transact(command)
        if reply != ack:
            raise self._bad_reply(reply, command)
        self._stats.replies += 1

    def _expect_pair(self, command: bytes, letter: str) -> tuple[int, int]:
        reply = self._transact(command)
        match = _PAIR_REPLY.match(reply)
        if match is None or match.group(1) != letter:
            raise self._bad_reply(reply, command)
        self._stats.replies += 1
        return int(match.group(2)), int(match.group(3))


def _label(command: bytes) -> str:
    return command.decode("ascii", errors="replace").strip()


class SimulatedRobot:
    """A driver over a simulated ``Process``: ``send`` only stores the command.

    The process owner advances the process with ``command`` (``process.advance(robot.command)``);
    the process applies its own actuator, so ``send`` returns what the process will execute.
    """

    def __init__(self, process: Process) -> None:
        self.process = process
        self._command = np.zeros(2)
        self._closed = False

    @property
    def command(self) -> FloatArray:
        """The last (v, w) sent, as the process should receive it (copy)."""
        return self._command.copy()

    def send(self, v_mps: float, w_radps: float) -> FloatArray:
        if self._closed:
            raise DriverError("the simulated robot is closed")
        u = np.array([v_mps, w_radps], dtype=float)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"command (v, w) must be finite, got ({v_mps}, {w_radps})")
        self._command = u
        actuator = self.process.actuator
        return actuator.executed(u) if actuator is not None else u.copy()

    def stop(self) -> None:
        self._command = np.zeros(2)

    def read_odometry(self) -> None:
        return None

    def close(self) -> None:
        self.stop()
        self._closed = True
