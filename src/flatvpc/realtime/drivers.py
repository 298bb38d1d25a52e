"""Robot drivers: the Khepera II over RS232 (ASCII protocol) and a simulated robot.

Khepera II protocol: a command is a capital letter, optional comma-separated integer
arguments and a carriage return; the robot answers with the lower-case letter, its values
and ``"\\r\\n"``. ``D,l,r`` sets the wheel speeds in pulses per 10 ms (1 pulse = 8 mm/s),
``E`` reads them, ``H`` reads the position counters (1 pulse = 0.08 mm of wheel travel),
``G,l,r`` sets the counters; an unknown command is answered ``z``.

The protocol has no sequence numbers, so the driver keeps replies matched to commands itself:
a reply must carry the lower-case letter of its command (other letters are stale replies of
earlier commands and are skipped), and after a timeout or a bad reply the link is "dirty": the
next command is preceded by a read-only *resync probe* whose letter no reply still due can
carry, and is only sent once the probe's reply came (the robot answers in order, so every
earlier reply has then been consumed). A late reply of the same letter as the next command
(the ``d`` of a timed-out ``D`` before the final stop ``D,0,0``) thus never passes for its ack.
Reads are bounded in bytes and in total time, so a flooding or babbling robot gives a short
``DriverError`` within about the timeout (two with the probe).
"""

from __future__ import annotations

import contextlib
import dataclasses
import re
import time
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
import serial
from numpy.typing import NDArray

from flatvpc.models.checks import check_int, check_real
from flatvpc.models.khepera import KheperaActuator

if TYPE_CHECKING:  # the simulated robot only needs the process's interface
    from flatvpc.sim.process import Process

FloatArray = NDArray[np.float64]

_PAIR_REPLY = re.compile(r"^([a-z]),(-?\d{1,10}),(-?\d{1,10})$")
_REPLY_LETTER = re.compile(r"^([a-z])(?:,|$)")

#: Most characters of the robot's reply quoted in a ``DriverError`` (the rest is counted).
REPLY_QUOTE_CHARS = 200
#: Longest reply line read (a valid one is under 30 bytes): bounds memory and time on garbage.
MAX_REPLY_BYTES = 256
#: Most late bytes discarded while waiting for a resync probe's reply (a babbling robot).
MAX_DRAIN_BYTES = 65536
#: A reply not come this many timeouts after its line was written is taken as lost, so that its
#: letter may serve as a resync probe again (a lost link would else use up the probe letters for
#: good). Only a reply later than that could fool a probe.
LATE_REPLY_TIMEOUTS = 6.0
#: Read-only commands used as resync probes, in order of preference (``B``: software version).
PROBE_COMMANDS = ("E", "H", "B")
#: The end of a probe's reply line (a reply to ``E`` or ``H`` too): its letter and two integers.
_PROBE_REPLY = {p.lower(): re.compile(rb"%s,-?\d{1,10},-?\d{1,10}$" % p.lower().encode())
                for p in PROBE_COMMANDS}
_PROBE_TAIL_BYTES = 32  # longer than any probe reply
_LINK_ERRORS: tuple[type[Exception], ...] = (serial.SerialException, OSError)
try:  # pyserial lets termios errors through on POSIX (e.g. flushing a vanished pty)
    import termios

    _LINK_ERRORS += (termios.error,)
except ImportError:  # pragma: no cover - Windows
    pass
#: What opening the port may raise (a bad setting: ValueError).
_OPEN_ERRORS: tuple[type[Exception], ...] = (*_LINK_ERRORS, ValueError)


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
    """RS232 link to the Khepera II: 9600 baud, 8N2 by default; timeouts in s.

    A value of the wrong type (a ``bool`` or a ``str`` for a number, a ``float`` for an
    integer) raises ``TypeError``, one out of range ``ValueError``; both name the field.
    """

    port: str
    baudrate: int = 9600
    bytesize: int = 8
    parity: str = "N"
    stopbits: int = 2
    timeout_s: float = 0.05
    write_timeout_s: float = 0.05

    def __post_init__(self) -> None:
        for name in ("port", "parity"):
            if not isinstance(getattr(self, name), str):
                raise TypeError(f"{name} must be a str, got {_type_of(getattr(self, name))}")
        if not self.port:
            raise ValueError(f"port must be a non-empty string, got {self.port!r}")
        object.__setattr__(self, "baudrate", check_int("baudrate", self.baudrate, 1))
        if check_int("bytesize", self.bytesize) not in (5, 6, 7, 8):
            raise ValueError(f"bytesize must be 5, 6, 7 or 8, got {self.bytesize!r}")
        if self.parity not in serial.PARITY_NAMES:
            raise ValueError(f"parity must be one of {''.join(serial.PARITY_NAMES)}, got {self.parity!r}")
        if check_int("stopbits", self.stopbits) not in (1, 2):
            raise ValueError(f"stopbits must be 1 or 2, got {self.stopbits!r}")
        for name in ("bytesize", "stopbits"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("timeout_s", "write_timeout_s"):
            value = check_real(name, getattr(self, name))  # bool, str: TypeError naming it
            if not value > 0:
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
            object.__setattr__(self, name, value)


@dataclass
class LinkStats:
    """Diagnostics of a serial link (counts since the driver was opened)."""

    commands: int = 0  # commands written
    replies: int = 0  # well-formed replies received
    timeouts: int = 0  # commands without any reply within the timeout
    bad_replies: int = 0  # wrong, garbled or incomplete replies
    link_errors: int = 0  # serial exceptions (port gone, I/O error)
    reconnects: int = 0  # successful reopenings of the port
    stale_replies: int = 0  # reply lines of an earlier command, skipped
    drained_bytes: int = 0  # bytes discarded from a dirty link before a command (probe's reply too)
    resyncs: int = 0  # resync probes written (not counted in ``commands``)
    resync_failures: int = 0  # dirty links not resynchronised: the command was not sent


def speed_command(pulses: tuple[int, int]) -> bytes:
    """``D,l,r\\r``: the Khepera II command setting the wheel speeds in pulses per 10 ms."""
    left, right = pulses
    for value in (left, right):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise TypeError(f"wheel speeds must be integer pulses, got {value!r}")
    return f"D,{int(left)},{int(right)}\r".encode("ascii")


class KheperaDriver:
    """Khepera II over a serial port: (v, w) -> ``D,l,r`` with the actuator's conversion.

    A late reply to an earlier command must never pass for the reply to this one: every
    command flushes the input buffer; a reply line whose letter is not the command's is skipped
    as stale; and after a timeout or a bad reply the link is dirty: the next command is sent only
    after a resync probe (see ``_resync``) was answered, else it raises ``DriverError`` unsent.
    Only a reply more than ``LATE_REPLY_TIMEOUTS`` timeouts late, or a babbling robot, could
    still fool the probe. A serial exception (port gone) makes the driver reopen the port up to
    ``reconnect_attempts`` times, resending the command.
    """

    def __init__(self, settings: SerialSettings, actuator: KheperaActuator | None = None,
                 reconnect_attempts: int = 1) -> None:
        if not isinstance(settings, SerialSettings):
            hint = f" (SerialSettings({settings!r}))" if isinstance(settings, str) else ""
            raise TypeError(f"settings must be a SerialSettings, got {_type_of(settings)}{hint}")
        if actuator is not None and not isinstance(actuator, KheperaActuator):
            raise TypeError(f"actuator must be a KheperaActuator or None, got {_type_of(actuator)}")
        reconnect_attempts = check_int("reconnect_attempts", reconnect_attempts, 0)
        actuator = KheperaActuator() if actuator is None else actuator
        if not actuator.quantise:
            raise ValueError("the Khepera takes whole speed pulses: the actuator must quantise")
        self.settings = settings
        self.actuator = actuator
        self.reconnect_attempts = reconnect_attempts
        self._stats = LinkStats()
        self._closed = False
        self._port: serial.Serial | None = None
        self._dirty = False  # late bytes of an earlier exchange may still arrive
        # (reply letter, time.monotonic() written) of the lines whose reply has not come, oldest
        # first; no two share a letter, so a reply of one of them is known for that one's
        self._due: list[tuple[str, float]] = []
        try:
            self._port = self._open()
        except _OPEN_ERRORS as exc:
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
        u = _command(v_mps, w_radps)
        self._expect_ack(speed_command(self.actuator.pulses(u)), "d")
        return self.actuator.executed(u)

    def stop(self) -> None:
        """Set both wheel speeds to zero (``D,0,0``); raises DriverError if it cannot.

        Returns only on the stop's own ``d``: on a dirty link the late ``d`` of an earlier
        speed command is consumed by the resync probe before ``D,0,0`` is written.
        """
        self._expect_ack(speed_command((0, 0)), "d")

    def read_odometry(self) -> tuple[int, int]:
        """(left, right) position counters (``H``), in pulses of 0.08 mm."""
        return self._expect_pair(b"H\r", "h")

    def read_speeds(self) -> tuple[int, int]:
        """(left, right) wheel speeds (``E``), in pulses per 10 ms."""
        return self._expect_pair(b"E\r", "e")

    def reset_odometry(self, left: int = 0, right: int = 0) -> None:
        """Set the position counters (``G,l,r``), in pulses of 0.08 mm (integers)."""
        left, right = check_int("left", left), check_int("right", right)
        self._expect_ack(f"G,{left},{right}\r".encode("ascii"), "g")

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
    def _open(self) -> serial.Serial:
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

    def _exchange(self, port: serial.Serial, command: bytes) -> str:
        """Resynchronise a dirty link, write ``command``, return its reply line (stripped)."""
        letter = command[:1].decode("ascii", errors="replace").lower()
        if self._dirty:
            self._resync(port, letter)  # raises, with ``command`` unsent, if the link is not in step
        else:
            port.reset_input_buffer()  # unsolicited bytes
        # until a reply is read, the link is dirty: this command's reply may still come late
        self._dirty = True
        self._due.append((letter, time.monotonic()))
        port.write(command)
        self._stats.commands += 1
        text, stale = self._read_reply(port, command)
        answered = _REPLY_LETTER.match(text)
        if answered is not None and answered.group(1) == letter:  # and so every earlier line too
            self._due.clear()  # (not on "z": that may answer an earlier line, e.g. an unknown probe)
        self._dirty = stale > 0  # stale lines mean more may be on their way
        return text

    def _resync(self, port: serial.Serial, letter: str) -> None:
        """Bring a dirty link back in step before a command answered by ``letter``, or raise.

        Writes a read-only probe whose letter is neither the command's nor that of a reply still
        due, and discards lines until a reply of a line still due: the robot answers in order,
        so every earlier line has then been answered or lost. The link is in step once no reply
        of the command's letter is due any more (at once when the probe's reply comes). Letters
        are never shared, as a late reply of an earlier unanswered probe of the same letter
        could pass for the new one's; when all are due, no probe is written and the driver
        only listens for their replies, until they are ``LATE_REPLY_TIMEOUTS`` timeouts old.
        """
        now = time.monotonic()
        horizon = LATE_REPLY_TIMEOUTS * self.settings.timeout_s
        self._due = [(due, written) for due, written in self._due if now - written < horizon]
        busy = {due for due, _ in self._due} | {letter}
        probe = next((p for p in PROBE_COMMANDS if p.lower() not in busy), None)
        if probe is not None:
            self._due.append((probe.lower(), now))
            port.write(f"{probe}\r".encode("ascii"))
            self._stats.resyncs += 1
        if not self._await_due(port, letter):
            self._stats.resync_failures += 1
            awaited = ", ".join(sorted({due.upper() for due, _ in self._due if due in _PROBE_REPLY}))
            what = f"the probe {probe}" if probe else f"{awaited}, still due (no probe letter is free)"
            raise DriverError(f"link to the Khepera on {self.port} not resynchronised: no reply to "
                              f"{what} within {1000 * self.settings.timeout_s:.0f} ms")
        self._dirty = False

    def _await_due(self, port: serial.Serial, letter: str) -> bool:
        """Discard lines until no reply of ``letter`` is due (see ``_settle``); False on timeout.

        Reads what is buffered in one go (a byte-wise ``read_until`` is too slow for a 20 kB
        garbage burst); lines after the settling one are unsolicited and dropped. A line *ending*
        in a reply counts: the unterminated tail of a garbled reply runs into the next one.
        Bounded by one timeout and ``MAX_DRAIN_BYTES`` (a babbling robot).
        """
        deadline = time.monotonic() + self.settings.timeout_s
        discarded, tail = 0, b""
        while (remaining := deadline - time.monotonic()) > 0 and discarded <= MAX_DRAIN_BYTES:
            port.timeout = remaining
            chunk = port.read(max(1, min(port.in_waiting, MAX_DRAIN_BYTES)))
            if not chunk:
                break
            discarded += len(chunk)
            *lines, rest = (tail + chunk).split(b"\n")
            for line in lines:
                if self._settle(line.rstrip(b"\r"), letter):
                    if rest:  # babble cut mid-line: resume reading at a line end
                        port.timeout = max(0.0, deadline - time.monotonic())
                        discarded += len(port.read_until(b"\n", MAX_REPLY_BYTES))
                    self._stats.drained_bytes += discarded
                    return True
                self._stats.stale_replies += 1
            tail = rest[-_PROBE_TAIL_BYTES:]  # enough of an unterminated line to find a reply in
        self._stats.drained_bytes += discarded
        return False

    def _settle(self, line: bytes, letter: str) -> bool:
        """Account for ``line``: if it is the reply of a line still due (a probe, ``E`` or ``H``),
        that line and all earlier ones are no longer due. True once no reply of ``letter`` is."""
        for index, (due, _) in enumerate(self._due):
            pattern = _PROBE_REPLY.get(due)
            if pattern is not None and pattern.search(line):
                del self._due[:index + 1]
                return all(due != letter for due, _ in self._due)
        return False

    def _read_reply(self, port: serial.Serial, command: bytes) -> tuple[str, int]:
        """The first reply line not stale for ``command`` and the stale lines skipped before it.

        The whole read is bounded by one timeout (each ``read_until`` gets what is left of it)
        and each line by ``MAX_REPLY_BYTES``, so a flood cannot block or fill memory.
        """
        letter = command[:1].decode("ascii", errors="replace").lower()
        deadline = time.monotonic() + self.settings.timeout_s
        stale = 0
        while (remaining := deadline - time.monotonic()) > 0:
            port.timeout = remaining
            raw = port.read_until(b"\n", MAX_REPLY_BYTES)
            if not raw:
                break
            text = raw.decode("ascii", errors="replace").strip()
            complete = raw.endswith(b"\n")
            if len(raw) >= MAX_REPLY_BYTES and not complete:
                raise self._broken_reply("overlong", raw, command, f" (over {MAX_REPLY_BYTES} bytes)")
            if not _is_stale(text, letter):  # a cut stale line at the deadline is no reply either
                if not complete:
                    raise self._broken_reply("incomplete", raw, command)
                return text, stale
            stale += 1
            self._stats.stale_replies += 1
        self._stats.timeouts += 1
        skipped = f" ({stale} stale replies skipped)" if stale else ""
        raise DriverError(f"no reply from the Khepera on {self.port} within "
                          f"{1000 * self.settings.timeout_s:.0f} ms{skipped}")

    def _broken_reply(self, kind: str, raw: bytes, command: bytes, detail: str = "") -> DriverError:
        """Count a reply cut by the deadline or the size bound; the link stays dirty."""
        self._stats.bad_replies += 1
        return DriverError(f"{kind} reply {_quote(raw)}{detail} from the Khepera on {self.port} "
                           f"to {_label(command)}")

    def _bad_reply(self, reply: str, command: bytes) -> DriverError:
        """Count a wrong reply and mark the link dirty: its real reply may still be coming."""
        self._stats.bad_replies += 1
        self._dirty = True
        return DriverError(
            f"unexpected reply {_quote(reply)} from the Khepera on {self.port} to {_label(command)}")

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


def _type_of(value: object) -> str:
    """``value``'s type and a short repr, for a ``TypeError``."""
    return f"{type(value).__name__} {repr(value)[:60]}"


def _command(v_mps: float, w_radps: float) -> FloatArray:
    """``(v, w)`` as a finite float array; a bool, a str or an array raises ``TypeError``
    naming ``v_mps`` or ``w_radps``."""
    return np.array([check_real("v_mps", v_mps), check_real("w_radps", w_radps)])


def _label(command: bytes) -> str:
    return command.decode("ascii", errors="replace").strip()


def _is_stale(text: str, letter: str) -> bool:
    """A reply line of another command: a lower-case letter other than ``letter`` (and not the
    error reply ``z``, which answers this command), or an empty line."""
    if not text:
        return True
    match = _REPLY_LETTER.match(text)
    return match is not None and match.group(1) not in (letter, "z")


def _quote(reply: bytes | str) -> str:
    """``reply`` quoted for an error message: at most ``REPLY_QUOTE_CHARS`` characters of it
    (escapes included), so a babbling robot cannot produce a huge message."""
    text = reply.decode("ascii", errors="replace") if isinstance(reply, bytes) else reply
    text = text.strip()
    shown = repr(text)
    if len(shown) <= REPLY_QUOTE_CHARS + 2:
        return shown
    pieces: list[str] = []
    size = 0
    for char in text:
        piece = repr(char)[1:-1] if char != "'" else "\\'"
        if size + len(piece) > REPLY_QUOTE_CHARS:
            break
        pieces.append(piece)
        size += len(piece)
    return f"'{''.join(pieces)}'...(+{len(text) - len(pieces)} bytes)"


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
        u = _command(v_mps, w_radps)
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
