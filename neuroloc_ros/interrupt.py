"""SIGINT held back while a file is written, so that Ctrl-C never leaves half a checkpoint."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["Interrupted", "deferred_sigint"]


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, with what was kept (the CLI prints the message and exits 130)."""


@contextmanager
def deferred_sigint() -> Iterator[None]:
    """Run the block to its end even if SIGINT arrives; then raise the KeyboardInterrupt it meant.

    Outside the main thread (where no signal handler can be set) the block runs as it is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []

    def hold(number: int, _frame: FrameType | None) -> None:
        received.append(number)

    previous = signal.signal(signal.SIGINT, hold)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if received:
        raise KeyboardInterrupt
