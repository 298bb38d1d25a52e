"""Frame reads with a deadline: a camera that stops sending must never stall the loop.

A capture device or a network stream can block inside its read for as long as it likes
(an IP camera that stops sending blocks ``cv2.VideoCapture.read`` with no timeout). The
loop must still command the robot every period and act on signals at once, so the read
runs in a worker thread and the loop waits for its result with a timeout: a wait on a lock,
which a signal interrupts (its handler runs, and what it raises reaches the loop).

At most one read is outstanding: when a wait times out, the read goes on in the worker, and
the next wait takes its frame when it comes (a source is never read by two threads at
once). The worker is a daemon thread, so a read that never returns cannot keep the process
alive after the command has ended.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Generic, Protocol, TypeVar

T_co = TypeVar("T_co", covariant=True)
T = TypeVar("T")


class Grabbing(Protocol[T_co]):
    """A frame source: ``grab`` returns the next frame (or None: none came)."""

    def grab(self) -> T_co | None: ...


class Stalled:
    """No frame arrived within the deadline (the read is still outstanding)."""

    def __repr__(self) -> str:
        return "STALLED"


#: The value ``FrameGrabber.grab`` returns when its deadline passed.
STALLED = Stalled()


class FrameGrabber(Generic[T]):
    """Reads ``source`` in one worker thread; ``grab(timeout_s)`` waits for a frame at most
    ``timeout_s`` seconds of wall time.

    What the source's ``grab`` raises is raised by the ``grab`` that receives it.
    """

    def __init__(self, source: Grabbing[T]) -> None:
        self.source = source
        self._requests: queue.SimpleQueue[bool] = queue.SimpleQueue()
        self._results: queue.SimpleQueue[tuple[T | None, BaseException | None]] = \
            queue.SimpleQueue()
        self._outstanding = False
        self._worker = threading.Thread(target=self._work, name="flatvpc-frame-grab", daemon=True)
        self._worker.start()

    @property
    def outstanding(self) -> bool:
        """A read is under way (after a deadline passed, it may never return)."""
        return self._outstanding

    def _work(self) -> None:
        while self._requests.get():
            try:
                self._results.put((self.source.grab(), None))
            except BaseException as exc:  # handed to the waiting loop, which decides
                self._results.put((None, exc))

    def grab(self, timeout_s: float) -> T | Stalled | None:
        """The next frame, None when the source has none, or ``STALLED`` when nothing came
        within ``timeout_s``."""
        if not self._outstanding:
            self._requests.put(True)
            self._outstanding = True
        try:
            frame, error = self._results.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return STALLED
        self._outstanding = False
        if error is not None:
            raise error
        return frame

    def grab_until(self, timeout_s: float, give_up: Callable[[], bool],
                   slice_s: float = 0.05) -> T | Stalled | None:
        """``grab`` in slices of ``slice_s``, checking ``give_up()`` between them (signals
        recorded but deferred, for example): ``STALLED`` when it says so or the time is up."""
        end = time.monotonic() + timeout_s
        while True:
            left = end - time.monotonic()
            got = self.grab(min(slice_s, max(left, 0.0)))
            if got is not STALLED or left <= 0.0 or give_up():
                return got

    def close(self) -> None:
        """Let the worker end after its current read (it never ends if that read never
        returns: it is a daemon)."""
        self._requests.put(False)
