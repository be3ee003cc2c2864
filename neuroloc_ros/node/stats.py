"""Thread-safe counters of the node (frames in, served, dropped, rejected, gated, latency)."""

from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field

__all__ = ["NodeStats", "StatsSnapshot"]


@dataclass(frozen=True)
class StatsSnapshot:
    """Totals since start-up and rates/latency over the window since the previous snapshot."""

    received: int
    served: int
    dropped: int
    rejected: int
    failed: int
    gated: int
    camera_info_rejected: int
    worker_restarts: int
    input_rate_hz: float
    output_rate_hz: float
    latency_mean_ms: float
    latency_max_ms: float
    window_served: int
    window_failed: int
    window_worker_restarts: int
    last_error: str
    last_gated: str
    gated_by: dict[str, int] = field(default_factory=dict)
    refined: int = 0
    fallback: int = 0
    fallback_by: dict[str, int] = field(default_factory=dict)
    last_fallback: str = ""


class NodeStats:
    """Counters written by the subscription callback and the worker, read by the diagnostics timer."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._totals = {
            "received": 0,
            "served": 0,
            "dropped": 0,
            "rejected": 0,
            "failed": 0,
            "gated": 0,
            "camera_info_rejected": 0,
            "worker_restarts": 0,
        }
        self._gated_by: Counter[str] = Counter()
        self._refinement: Counter[str] = Counter()
        self.last_fallback = ""
        self._window_start = time.monotonic()
        self._window_received = 0
        self._window_failed = 0
        self._window_worker_restarts = 0
        self._window_latencies: list[float] = []
        self.last_error = ""
        self.last_gated = ""

    def received(self, replaced_unprocessed: bool) -> None:
        """A frame arrived; the one it replaced, if never processed, is dropped."""
        with self._lock:
            self._totals["received"] += 1
            self._window_received += 1
            if replaced_unprocessed:
                self._totals["dropped"] += 1

    def served(self, latency_s: float) -> None:
        """A frame's pose was published `latency_s` after the worker took it."""
        with self._lock:
            self._totals["served"] += 1
            self._window_latencies.append(latency_s)

    def gated(self, check: str, reason: str) -> None:
        """A frame's pose failed the gate's `check` and went to ~/pose_rejected only."""
        with self._lock:
            self._totals["gated"] += 1
            self._gated_by[check] += 1
            self.last_gated = reason

    def refinement(self, status: str, reason: str) -> None:
        """A frame's refinement outcome: `refined`, or the fallback's status and reason."""
        with self._lock:
            self._refinement[status] += 1
            if reason:
                self.last_fallback = f"{status}: {reason}"

    def camera_info_rejected(self, reason: str) -> None:
        """A CameraInfo that was ignored (the last good one stays)."""
        with self._lock:
            self._totals["camera_info_rejected"] += 1
            self.last_error = f"camera_info ignored: {reason}"

    def rejected(self, reason: str) -> None:
        """A message that is not a usable image."""
        with self._lock:
            self._totals["rejected"] += 1
            self.last_error = f"rejected image: {reason}"

    def failed(self, reason: str) -> None:
        """A valid image on which inference failed."""
        with self._lock:
            self._totals["failed"] += 1
            self._window_failed += 1
            self.last_error = f"inference failed: {reason}"

    def worker_restarted(self, reason: str) -> None:
        """The inference worker stopped on an error outside any frame and was started again."""
        with self._lock:
            self._totals["worker_restarts"] += 1
            self._window_worker_restarts += 1
            self.last_error = f"inference worker stopped ({reason}); restarted"

    def snapshot(self) -> StatsSnapshot:
        """Totals, and rates and latency since the previous snapshot (which starts a new window)."""
        now = time.monotonic()
        with self._lock:
            span = max(now - self._window_start, 1e-6)
            latencies = self._window_latencies
            snap = StatsSnapshot(
                **self._totals,
                input_rate_hz=self._window_received / span,
                output_rate_hz=len(latencies) / span,
                latency_mean_ms=1000.0 * sum(latencies) / len(latencies) if latencies else 0.0,
                latency_max_ms=1000.0 * max(latencies, default=0.0),
                window_served=len(latencies),
                window_failed=self._window_failed,
                window_worker_restarts=self._window_worker_restarts,
                last_error=self.last_error,
                last_gated=self.last_gated,
                gated_by=dict(self._gated_by),
                refined=self._refinement["refined"],
                fallback=sum(n for k, n in self._refinement.items() if k != "refined"),
                fallback_by={k: n for k, n in self._refinement.items() if k != "refined"},
                last_fallback=self.last_fallback,
            )
            self._window_start, self._window_received, self._window_latencies = now, 0, []
            self._window_failed = self._window_worker_restarts = 0
        return snap
