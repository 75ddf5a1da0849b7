"""Rates and latencies of a live stream (the compensation node's ``~/status``)."""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

__all__ = ["RateMeter", "LatencyStats"]


class RateMeter:
    """Events per second over a sliding window (monotonic clock)."""

    def __init__(self, window_s: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.window_s = float(window_s)
        self.clock = clock
        self._events: deque[tuple[float, int]] = deque()
        self._lock = threading.Lock()

    def add(self, n: int = 1) -> None:
        now = self.clock()
        with self._lock:
            self._events.append((now, n))
            self._trim(now)

    def _trim(self, now: float) -> None:
        lo = now - self.window_s
        while self._events and self._events[0][0] < lo:
            self._events.popleft()

    def rate(self) -> float:
        now = self.clock()
        with self._lock:
            self._trim(now)
            total = sum(n for _, n in self._events)
        return total / self.window_s


@dataclass
class LatencyStats:
    """Receive-to-publish latency: running totals and a recent window (seconds)."""

    window: int = 2000
    _recent: deque = field(default_factory=deque)
    n: int = 0
    total: float = 0.0
    max: float = 0.0

    def add(self, latency_s: float) -> None:
        self.n += 1
        self.total += latency_s
        self.max = max(self.max, latency_s)
        self._recent.append(latency_s)
        while len(self._recent) > self.window:
            self._recent.popleft()

    def summary(self) -> dict[str, Any]:
        if not self._recent:
            return {"n": self.n, "mean_ms": None, "p50_ms": None, "p95_ms": None,
                    "max_ms": None, "recent_max_ms": None}
        r = np.array(self._recent)
        return {"n": self.n, "mean_ms": round(1e3 * self.total / self.n, 3),
                "p50_ms": round(1e3 * float(np.percentile(r, 50)), 3),
                "p95_ms": round(1e3 * float(np.percentile(r, 95)), 3),
                "max_ms": round(1e3 * self.max, 3),
                "recent_max_ms": round(1e3 * float(r.max()), 3)}
