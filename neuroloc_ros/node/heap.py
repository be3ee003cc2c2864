"""Python's cycle collector kept off the frame path of the node and of the processes that time it.

After loading, the heap holds the model, the site map, torch, OpenCV and rclpy: hundreds of
thousands of objects that live as long as the process. Left in the collector's oldest generation,
every full collection walks all of them (here 80-90 ms in one go, measured during live replays on
the 2-core AMD EPYC), and it runs on whichever thread happens to allocate: the worker between two
layers of the network, or the replaying side between sending an image and stamping a pose's
arrival. `settle` moves what is alive into the permanent generation (`gc.freeze`), so later
collections walk only what was allocated since; collecting first keeps garbage out of it, and
unfreezing first lets a swapped-out model be collected.

`release` is for what a refused swap leaves: the model and map it loaded are garbage by then, in
reference cycles that only a full collection finds, and their freed memory sits in the C
allocator's arenas until `malloc_trim` hands it back to the system.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["release", "settle", "settled"]


def settle() -> None:
    """Collect everything (frozen objects too), then freeze what survived."""
    gc.unfreeze()
    gc.collect()
    gc.freeze()


def release() -> None:
    """`settle`, then give the C heap's free memory back to the system (glibc; elsewhere a no-op)."""
    settle()
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.malloc_trim(0)
    except (OSError, AttributeError):
        pass


@contextmanager
def settled() -> Iterator[None]:
    """`settle` for the time of a measurement; the frozen objects go back to the collector after it."""
    settle()
    try:
        yield
    finally:
        gc.unfreeze()
