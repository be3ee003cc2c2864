"""The hand-over between the image callback and the inference worker, and the worker's rate limit."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

__all__ = ["FrameSlot"]

T = TypeVar("T")
# The longest single wait: a deadline further away is waited for in steps (no timeout overflows).
MAX_WAIT_S = 60.0


class FrameSlot(Generic[T]):
    """A one-frame mailbox: `put` replaces the waiting frame, `take` blocks for the next one.

    `pause_until` is the worker's rate limit; `wake` (a parameter change) and `close` (deactivate,
    shutdown) end any wait at once, so no setting can keep the worker asleep.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: T | None = None
        self.closed = False

    def put(self, msg: T) -> bool:
        """Store `msg`; True when it replaced a frame nobody took."""
        with self._cond:
            replaced = self._frame is not None
            self._frame = msg
            self._cond.notify_all()
        return replaced

    def take(self, timeout: float) -> T | None:
        """The newest frame, or None after `timeout` s or once closed."""
        with self._cond:
            self._cond.wait_for(lambda: self._frame is not None or self.closed, timeout)
            frame, self._frame = self._frame, None
        return frame

    def pause_until(self, deadline: Callable[[], float]) -> None:
        """Wait until time.monotonic() reaches `deadline()`, read again after every wake-up."""
        with self._cond:
            while not self.closed:
                remaining = deadline() - time.monotonic()
                if remaining <= 0.0:
                    return
                self._cond.wait(min(remaining, MAX_WAIT_S))

    def wake(self) -> None:
        """Make a pausing worker look at its deadline again (the rate changed)."""
        with self._cond:
            self._cond.notify_all()

    def close(self) -> None:
        """Wake and stop the taker."""
        with self._cond:
            self.closed = True
            self._cond.notify_all()
