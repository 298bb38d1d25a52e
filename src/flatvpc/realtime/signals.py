"""Terminating signals turned into one exception, raised once, then only recorded.

A bench must end with the robot stopped whatever ends the process: Ctrl-C (SIGINT), a
``kill`` (SIGTERM), a closed terminal (SIGHUP) or Ctrl-\\ (SIGQUIT). ``SignalGuard``
installs one handler for all four. The first signal raises ``Interrupted`` where the
program is (a blocking grab, a solve, a sleep), so the shutdown starts at once; from then
on every further signal is only recorded, so that a second Ctrl-C cannot break the stop
that is under way. ``hold()`` enters that recording-only state without a signal (a fault
or the normal end has begun the shutdown).

The exit code of an interrupted command is the shell's ``128 + signal number``: 130 for
SIGINT, 143 for SIGTERM, 129 for SIGHUP, 131 for SIGQUIT.

Every other catchable signal whose default ends the process (SIGUSR1, SIGALRM, SIGXCPU
...: ``TERMINATING``) is handled the same way.

Ctrl-Z (SIGTSTP), and SIGTTIN/SIGTTOU (a background job using its terminal), do not end a
command, but a suspended process cannot command its robot: the last command would go on
being executed. While a loop drives a robot it calls
``suspend_point()`` (``accept_suspend``): a SIGTSTP is then only recorded by the handler and
acted on by the loop at its next safe point (between two periods), which stops the robot,
has the stop acknowledged, and only then suspends the process (SIGSTOP, which cannot be
caught); after SIGCONT the loop restarts its clock. Outside such a loop nothing is driven,
and the process is suspended at once, as the shell's default would. A SIGSTOP cannot be
caught: the robot keeps its last command while the process is stopped, but the SIGCONT
that resumes it is seen (``take_continued``), and the loop restarts on a fresh clock
rather than sending the missed periods in a burst.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from types import FrameType, TracebackType
from typing import TypeAlias

#: The signals a user or a terminal sends to end a command (the signal matrix's).
USER_TERMINATING: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP,
                                                signal.SIGQUIT)
#: Every catchable signal whose default action ends the process (Python already ignores
#: SIGPIPE and SIGXFSZ): each leads to a stop and an exit code 128 + number, never to a
#: process killed with the robot on its last command.
TERMINATING: tuple[signal.Signals, ...] = USER_TERMINATING + tuple(
    getattr(signal, name) for name in ("SIGUSR1", "SIGUSR2", "SIGALRM", "SIGVTALRM", "SIGPROF",
                                       "SIGXCPU", "SIGPWR") if hasattr(signal, name))
#: The delay before a signal swallowed by a finalizer is delivered again (s).
REDELIVER_S = 0.01
#: The signals that suspend a process (Ctrl-Z, a background job reading or writing its
#: terminal): the robot is stopped first.
STOPPING: tuple[signal.Signals, ...] = (signal.SIGTSTP, signal.SIGTTIN, signal.SIGTTOU)

#: A signal's disposition as ``signal.signal`` returns it: a handler, SIG_DFL, SIG_IGN, or
#: None (set outside Python).
_Disposition: TypeAlias = Callable[[int, FrameType | None], object] | int | signal.Handlers | None


class Interrupted(BaseException):
    """A terminating signal arrived. A ``BaseException``, like ``KeyboardInterrupt``, so that
    no ``except Exception`` on the way can take it for a fault and swallow it."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def interruption(exc: BaseException) -> Interrupted | None:
    """``exc`` as an ``Interrupted`` (``KeyboardInterrupt`` is SIGINT), else None.

    An error *caused* by one counts as it: a signal that arrives while a C extension
    initialises (an import) comes back as ``ImportError: initialization failed`` with the
    ``Interrupted`` as its cause."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        if isinstance(cur, Interrupted):
            return cur
        if isinstance(cur, KeyboardInterrupt):
            return Interrupted(signal.SIGINT)
        seen.add(id(cur))
        # the chain Python would print: the cause, else the context unless suppressed
        cur = cur.__cause__ if cur.__cause__ is not None else (
            None if cur.__suppress_context__ else cur.__context__)
    return None


class SignalGuard:
    """Context manager: while inside, the terminating signals raise ``Interrupted`` once.

    Outside the main thread no handler can be installed (Python's rule); the guard then
    only keeps its state, and Ctrl-C still arrives as ``KeyboardInterrupt`` in the main
    thread. Guards nest: an inner guard sees the signals first and leaves the outer
    handlers in place when it exits.
    """

    def __init__(self) -> None:
        self._holding = False
        self._deferred = False
        self._received: list[int] = []
        self._previous: dict[int, _Disposition] = {}
        self._lock = threading.Lock()
        self._loop_suspends = False  # a loop acts on SIGTSTP at its safe points
        self._suspend_pending = False
        self._continued = False  # a SIGCONT came (after any stop, SIGSTOP included)
        self._unraisable: Callable[[sys.UnraisableHookArgs], object] | None = None

    # ------------------------------------------------------------------ state
    @property
    def received(self) -> tuple[str, ...]:
        """Names of every terminating signal received, in order."""
        return tuple(signal.Signals(s).name for s in self._received)

    @property
    def first(self) -> Interrupted | None:
        """The first signal received, as an ``Interrupted``; None if there was none."""
        return Interrupted(self._received[0]) if self._received else None

    @property
    def holding(self) -> bool:
        return self._holding

    def hold(self) -> None:
        """From now on, record signals without raising: a shutdown is under way."""
        self._holding = True

    @contextlib.contextmanager
    def defer(self) -> Iterator[None]:
        """Record signals without raising inside the block (a start-up that must not be torn
        half-way, a rename that must be whole); a signal received there starts the shutdown
        after it (``first`` is set and the guard holds)."""
        with self._lock:
            was = self._deferred
            self._deferred = True
        try:
            yield
        finally:
            with self._lock:
                self._deferred = was
                if self._received:
                    self._holding = True

    @contextlib.contextmanager
    def accept_suspend(self) -> Iterator[None]:
        """Inside the block a SIGTSTP is left to the caller's ``suspend_pending`` checks (a
        loop that must stop its robot before the process is suspended)."""
        was = self._loop_suspends
        self._loop_suspends = True
        try:
            yield
        finally:
            self._loop_suspends = was

    def take_suspend(self) -> bool:
        """True once for each SIGTSTP received inside ``accept_suspend``."""
        pending, self._suspend_pending = self._suspend_pending, False
        return pending

    def take_continued(self) -> bool:
        """True once after each SIGCONT: the process was stopped, perhaps by a SIGSTOP that
        no handler sees, and a loop must not send the periods it missed in a burst."""
        continued, self._continued = self._continued, False
        return continued

    def record(self, exc: BaseException) -> None:
        """Count an interruption that reached the program another way (KeyboardInterrupt)."""
        it = interruption(exc)
        if it is not None and not self._received:
            self._received.append(it.signum)

    # ------------------------------------------------------------------ handler
    def _handler(self, signum: int, _frame: FrameType | None) -> None:
        with self._lock:
            self._received.append(signum)
            if self._holding or self._deferred:
                return
            self._holding = True  # raise once: the shutdown it starts must not be broken
        raise Interrupted(signum)

    def _suspend_handler(self, _signum: int, _frame: FrameType | None) -> None:
        if self._loop_suspends:
            self._suspend_pending = True  # the loop stops the robot, then suspends
        else:
            suspend_now()

    def _continue_handler(self, _signum: int, _frame: FrameType | None) -> None:
        self._continued = True

    def _unraisable_hook(self, args: sys.UnraisableHookArgs) -> None:
        """A signal whose ``Interrupted`` was raised inside a finalizer (a ``__del__``: numba's
        and llvmlite's objects have them) cannot propagate: Python would print "Exception
        ignored ... Traceback" and the command would go on. It is delivered again instead,
        to be raised where the program is, once."""
        # an error a signal caused inside the finalizer (its cause or context is the
        # ``Interrupted``: llvmlite's close() failing half-way) is that signal too; but not
        # the signal being handled now, which Python sets as the context of any error
        # raised meanwhile (the shutdown it started must not get it a second time)
        it = interruption(args.exc_value) if args.exc_value is not None else None
        if it is None or it is sys.exc_info()[1]:
            if self._unraisable is not None:
                self._unraisable(args)
            return
        with self._lock:
            if self._received and self._received[-1] == it.signum:
                self._received.pop()  # counted again when it comes back
            self._holding = False
        # from another thread, a moment later: the handler must run after this hook has
        # returned (a handler that raised inside the hook would be ignored again)
        timer = threading.Timer(REDELIVER_S, os.kill, (os.getpid(), it.signum))
        timer.daemon = True
        timer.start()

    def __enter__(self) -> SignalGuard:
        if threading.current_thread() is not threading.main_thread():
            return self
        for sig in TERMINATING:
            with contextlib.suppress(ValueError, OSError):
                self._previous[sig] = signal.signal(sig, self._handler)
        for sig in STOPPING:
            with contextlib.suppress(ValueError, OSError):
                self._previous[sig] = signal.signal(sig, self._suspend_handler)
        with contextlib.suppress(ValueError, OSError):
            self._previous[signal.SIGCONT] = signal.signal(signal.SIGCONT, self._continue_handler)
        self._unraisable, sys.unraisablehook = sys.unraisablehook, self._unraisable_hook
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for sig, handler in self._previous.items():
            with contextlib.suppress(ValueError, OSError, TypeError):
                signal.signal(sig, handler)
        self._previous.clear()
        if self._unraisable is not None:
            sys.unraisablehook, self._unraisable = self._unraisable, None


def suspend_now() -> None:
    """Suspend this process as Ctrl-Z would (SIGSTOP: it cannot be caught); returns after
    SIGCONT."""
    os.kill(os.getpid(), signal.SIGSTOP)
