"""What the loop publishes: immutable, sequence-numbered snapshots (latest wins) and log entries.

Readers in other threads (the API, the 3D view, the recorder) only ever see a finished
snapshot: the loop builds a new one each control tick and swaps a reference under a lock.
Arrays in a snapshot are read-only copies.
"""

from __future__ import annotations

import enum
import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np


class EngineState(enum.StrEnum):
    """The servo job's states (each transition is logged with its reason)."""

    IDLE = "IDLE"
    MOVING_TO_VIEW = "MOVING_TO_VIEW"
    ACQUIRING = "ACQUIRING"
    AWAITING_CONFIRMATION = "AWAITING_CONFIRMATION"
    SERVOING = "SERVOING"
    CONVERGED = "CONVERGED"
    ABORTED = "ABORTED"
    FAILED = "FAILED"


ACTIVE_STATES = frozenset(
    {
        EngineState.MOVING_TO_VIEW,
        EngineState.ACQUIRING,
        EngineState.AWAITING_CONFIRMATION,
        EngineState.SERVOING,
        EngineState.CONVERGED,
    }
)
"""States in which a job runs and the command stream must not pause."""


def frozen(array: np.ndarray | None) -> np.ndarray | None:
    """A read-only copy (None stays None)."""
    if array is None:
        return None
    out = np.array(array, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class CandidateView:
    """An apple candidate as the UI shows it (px)."""

    candidate_id: int
    x_px: float
    y_px: float
    r_px: float
    score: float


@dataclass(frozen=True)
class Snapshot:
    """Everything the UI needs about one control tick."""

    seq: int
    t_s: float
    state: EngineState
    reason: str
    job_id: str | None
    tracker_state: str
    tracker_reason: str
    image_seq: int | None
    image_stamp_s: float | None
    features: np.ndarray | None
    """Observed (xg, yg, n20, n11, n02), normalised."""
    features_px: np.ndarray | None
    desired_features: np.ndarray | None
    desired_features_px: np.ndarray | None
    error: np.ndarray | None
    error_norm: float | None
    v_cam: np.ndarray
    """Commanded camera twist (camera frame, m/s and rad/s)."""
    v_base: np.ndarray
    """Commanded tool twist (base frame) as sent to the arm."""
    joints_rad: np.ndarray
    T_base_cam: np.ndarray
    apple_center_base_m: np.ndarray | None
    goal_position_base_m: np.ndarray | None
    candidates: tuple[CandidateView, ...] = ()
    selected_candidate: CandidateView | None = None
    roi_px: tuple[float, float, float] | None = None
    gain: float | None = None
    lifted: bool = False
    arm_connected: bool = True
    arm_stamp_s: float | None = None
    converged_at_s: float | None = None
    decision_map: np.ndarray | None = None
    """The decision matrix D / T of the latest processed frame, on cells of
    ``decision_cell_px`` px (>= 1 where an apple would be selected)."""
    decision_cell_px: int = 0


@dataclass(frozen=True)
class LogEntry:
    """One structured log line."""

    seq: int
    t_s: float
    level: str
    message: str
    state: str
    job_id: str | None = None


@dataclass
class Publisher:
    """Latest-wins snapshot slot and a bounded log, shared between the loop and its readers."""

    log_capacity: int = 5000
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _snapshot: Snapshot | None = None
    _log: deque = field(default_factory=deque)
    _log_seq: int = 0

    def publish(self, snapshot: Snapshot) -> None:
        """Replace the latest snapshot."""
        with self._lock:
            self._snapshot = snapshot

    def latest(self) -> Snapshot | None:
        """The newest snapshot, or None before the first tick."""
        with self._lock:
            return self._snapshot

    def log(self, t_s: float, level: str, message: str, state: str, job_id: str | None) -> LogEntry:
        """Append a log line (the oldest are dropped beyond the capacity)."""
        with self._lock:
            self._log_seq += 1
            entry = LogEntry(self._log_seq, t_s, level, message, state, job_id)
            self._log.append(entry)
            while len(self._log) > self.log_capacity:
                self._log.popleft()
            return entry

    def log_entries(self, since_seq: int = 0) -> list[LogEntry]:
        """Log lines with a sequence number above since_seq, oldest first."""
        with self._lock:
            return [entry for entry in self._log if entry.seq > since_seq]
