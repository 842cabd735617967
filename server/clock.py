"""The one clock abstraction: simulated drivers and the loop take a Clock, never read time.

``ManualClock`` is stepped by tests, benchmarks and headless runs (faster than real time);
``WallClock`` follows the monotonic wall clock for the live server.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """A monotonic time source in seconds."""

    def now(self) -> float:
        """Current time (s)."""
        ...


class ManualClock:
    """A clock that only moves when told to: deterministic and as fast as the computation."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = float(start_s)

    def now(self) -> float:
        return self._now_s

    def advance(self, dt_s: float) -> float:
        """Move time forward by dt_s (s) and return the new time."""
        if dt_s < 0:
            raise ValueError(f"time cannot go backwards (dt_s={dt_s})")
        self._now_s += dt_s
        return self._now_s

    def set(self, t_s: float) -> None:
        """Jump forward to t_s (s)."""
        if t_s < self._now_s:
            raise ValueError(f"time cannot go backwards ({t_s} < {self._now_s})")
        self._now_s = float(t_s)


class WallClock:
    """Monotonic wall time (s) since the clock was created."""

    def __init__(self) -> None:
        self._origin = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._origin
