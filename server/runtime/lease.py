"""The control lease: one holder at a time commands the arm, kept alive by heartbeats.

Everyone else observes. Take-over is explicit (and audited by the caller). The deadman: when
the holder's heartbeat has been missing for longer than ``deadman_s`` while the arm moves on
their behalf, the host stops the arm. A lease whose heartbeat is missing for ``expiry_s`` lapses
and may be acquired by anyone.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Holder:
    """Who holds the lease."""

    token_id: str
    role: str
    label: str
    acquired_s: float
    heartbeat_s: float


class LeaseConflictError(Exception):
    """The lease is held by someone else."""

    def __init__(self, holder: Holder) -> None:
        super().__init__(f"the control lease is held by {holder.label} ({holder.role})")
        self.holder = holder


class LeaseManager:
    """Thread-safe lease state on the monotonic clock."""

    def __init__(self, deadman_s: float = 0.5, expiry_s: float = 10.0) -> None:
        if not 0 < deadman_s <= expiry_s:
            raise ValueError("need 0 < deadman_s <= expiry_s")
        self.deadman_s = deadman_s
        self.expiry_s = expiry_s
        self._lock = threading.Lock()
        self._holder: Holder | None = None

    def holder(self) -> Holder | None:
        """The current holder (None if free or lapsed)."""
        with self._lock:
            return self._live_holder(time.monotonic())

    def acquire(self, token_id: str, role: str, label: str, take_over: bool = False) -> Holder:
        """Acquire (or re-acquire) the lease; LeaseConflictError if someone else holds it and
        ``take_over`` is not set."""
        now = time.monotonic()
        with self._lock:
            current = self._live_holder(now)
            if current is not None and current.token_id != token_id and not take_over:
                raise LeaseConflictError(current)
            self._holder = Holder(token_id, role, label, now, now)
            return self._holder

    def heartbeat(self, token_id: str) -> Holder:
        """Renew the caller's lease; LeaseConflictError (or KeyError if free) otherwise."""
        now = time.monotonic()
        with self._lock:
            current = self._live_holder(now)
            if current is None:
                raise KeyError("no control lease is held")
            if current.token_id != token_id:
                raise LeaseConflictError(current)
            self._holder = Holder(
                current.token_id, current.role, current.label, current.acquired_s, now
            )
            return self._holder

    def release(self, token_id: str) -> bool:
        """Release the caller's lease; False if they did not hold it."""
        with self._lock:
            if self._holder is None or self._holder.token_id != token_id:
                return False
            self._holder = None
            return True

    def holds(self, token_id: str) -> bool:
        """Whether this token holds the live lease."""
        holder = self.holder()
        return holder is not None and holder.token_id == token_id

    def heartbeat_missing(self) -> Holder | None:
        """The holder whose heartbeat is older than the deadman time, if any."""
        now = time.monotonic()
        with self._lock:
            holder = self._live_holder(now)
            if holder is not None and now - holder.heartbeat_s > self.deadman_s:
                return holder
            return None

    def _live_holder(self, now: float) -> Holder | None:
        if self._holder is not None and now - self._holder.heartbeat_s > self.expiry_s:
            self._holder = None
        return self._holder
