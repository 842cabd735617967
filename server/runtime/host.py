"""The engine host of the live server: the drivers, the loop in its real-time threads, jobs,
the run recorder, the log forwarder and the deadman, behind a small thread-safe interface.

The API talks only to this object: it reads snapshots and frames, and sends commands (which
the loop applies at its next tick). A monitor thread at 50 Hz turns the loop's states into job
states and run records in the store, forwards the loop's log lines to the store, and stops the
arm when the control lease holder's heartbeat goes missing while the arm moves.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from server.clock import WallClock
from server.engine.controller import ControllerConfig
from server.engine.detector import Candidate
from server.engine.kinematics import MicoKinematics
from server.engine.planning import AppleModel
from server.engine.tracker import TrackResult
from server.hardware.mico_description import urdf_xml
from server.hardware.protocols import Frame
from server.hardware.simulation import build_rig
from server.runtime.lease import LeaseManager
from server.runtime.loop import (
    CancelJob,
    Confirm,
    JobSpec,
    PickPoint,
    RealtimeRunner,
    SelectCandidate,
    StartJob,
    TickRecord,
)
from server.runtime.snapshot import ACTIVE_STATES, CandidateView, EngineState, Snapshot
from server.scenario import load_world
from server.servo_run import loop_on_rig
from server.store import Store

MOVING_STATES = frozenset({EngineState.MOVING_TO_VIEW, EngineState.SERVOING, EngineState.CONVERGED})
"""States in which the arm moves on the lease holder's behalf (the deadman applies)."""

JPEG_QUALITY = 80
RECORD_TICK_EVERY = 4
"""The recorder keeps every 4th control tick (25 Hz)."""
RECORD_FRAME_EVERY = 6
"""and every 6th camera frame (5 frames/s) as JPEG for replay."""


class ConflictError(Exception):
    """The request conflicts with the engine's state (HTTP 409)."""


@dataclass(frozen=True)
class HostSettings:
    """How the live engine is assembled."""

    scenario: str = "outdoor-wind"
    robot: str = "sim"
    camera: str = "sim"
    deadman_s: float = 0.5
    view3d: bool = True
    """Run the viser 3-D arm view (served at /viser/)."""
    controller: ControllerConfig = field(default_factory=ControllerConfig)


@dataclass(frozen=True)
class EncodedFrame:
    """A camera frame as JPEG with its capture time and number."""

    seq: int
    stamp_s: float
    jpeg: bytes


class _RunRecorder:
    """Collects one job's ticks and frames from the loop threads; writes them at the end."""

    def __init__(self, run_id: str, job_id: str, directory: Path) -> None:
        self.run_id, self.job_id, self.directory = run_id, job_id, directory
        self.started = time.time()
        self.ticks: list[TickRecord] = []
        self.replay: list[dict] = []
        self.key_frames: dict[str, dict] = {}
        self._tick_count = itertools.count()
        self._frame_count = itertools.count()
        self._lock = threading.Lock()
        self._last: tuple[Frame, dict] | None = None
        directory.mkdir(parents=True, exist_ok=True)

    def on_tick(self, tick: TickRecord) -> None:
        if next(self._tick_count) % RECORD_TICK_EVERY == 0:
            with self._lock:
                self.ticks.append(tick)

    def on_frame(self, frame: Frame, result: TrackResult, desired_px: np.ndarray | None) -> None:
        count = next(self._frame_count)
        observed = None if not result.tracked else [float(v) for v in result.features_px]
        entry = {
            "seq": frame.seq,
            "t_s": frame.stamp_s,
            "observed_px": observed,
            "desired_px": None if desired_px is None else [float(v) for v in desired_px],
            "tracker_state": result.state.value,
        }
        keep = count % RECORD_FRAME_EVERY == 0
        first_tracked = observed is not None and "initial" not in self.key_frames
        if not (keep or first_tracked):
            with self._lock:
                self._last = (frame, entry)
            return
        name = f"frame_{frame.seq:06d}.jpg"
        cv2.imwrite(str(self.directory / name), frame.image_bgr, [cv2.IMWRITE_JPEG_QUALITY, 85])
        with self._lock:
            self._last = (frame, entry)
            if keep:
                self.replay.append({**entry, "file": name})
            if first_tracked:
                self.key_frames["initial"] = {**entry, "file": name, "label": "initial"}

    def mark(self, label: str) -> None:
        """Keep the latest frame as a key frame (e.g. "converged", "final")."""
        with self._lock:
            last = self._last
        if last is None or label in self.key_frames:
            return
        frame, entry = last
        name = f"frame_{label}.png"
        cv2.imwrite(str(self.directory / name), frame.image_bgr)
        self.key_frames[label] = {**entry, "file": name, "label": label}

    def finish(self, summary: dict) -> None:
        """Write series.json, frames.json, replay.json and summary.json."""
        with self._lock:
            ticks = list(self.ticks)
            replay = list(self.replay)
        series = {
            "t_s": [t.t_s for t in ticks],
            "state": [t.state.value for t in ticks],
            "features": [_listed(t.features) for t in ticks],
            "desired": [_listed(t.desired) for t in ticks],
            "error": [_listed(t.error) for t in ticks],
            "error_norm": [t.error_norm for t in ticks],
            "v_cam": [t.v_cam.tolist() for t in ticks],
            "v_base": [t.v_base.tolist() for t in ticks],
            "q": [t.joints_rad.tolist() for t in ticks],
            "lifted": [t.lifted for t in ticks],
        }
        (self.directory / "series.json").write_text(
            json.dumps({"format": "orchard-servo-run/1", "series": series})
        )
        frames = [
            {
                "label": key["label"],
                "t_s": key["t_s"],
                "file": key["file"],
                "observed_px": key["observed_px"],
                "desired_px": key["desired_px"],
            }
            for key in self.key_frames.values()
        ]
        (self.directory / "frames.json").write_text(json.dumps(frames, indent=1))
        (self.directory / "replay.json").write_text(json.dumps(replay))
        (self.directory / "summary.json").write_text(json.dumps(summary, indent=1))


def _listed(array: np.ndarray | None) -> list | None:
    return None if array is None else [float(v) for v in array]


def job_state_of(engine_state: EngineState) -> tuple[str, str]:
    """The planner-facing (state, phase) of an engine state."""
    if engine_state is EngineState.CONVERGED:
        return "succeeded", "holding"
    if engine_state is EngineState.ABORTED:
        return "canceled", "stopped"
    if engine_state is EngineState.FAILED:
        return "failed", "stopped"
    return "running", engine_state.value.lower()


PENDING_JOB_TIMEOUT_S = 2.0
"""How long (s) a submitted job may wait for the control loop (100 Hz: 200 ticks) before it is
counted as refused."""


class EngineHost:
    """The live engine: start, command, read, close."""

    def __init__(self, settings: HostSettings, store: Store) -> None:
        if settings.robot != "sim" or settings.camera != "sim":
            raise ValueError(
                "only the simulated arm and camera are available in this build "
                "(--robot sim --camera sim); the kinova-ros driver is on the roadmap"
            )
        self.settings = settings
        self.store = store
        self.lease = LeaseManager(deadman_s=settings.deadman_s)
        self.kinematics = MicoKinematics(urdf_xml())
        self.world = load_world(settings.scenario, self.kinematics)
        self.clock = WallClock()
        self.rig = build_rig(self.world, self.kinematics, self.clock)
        self.loop = loop_on_rig(self.rig, controller=settings.controller)
        self.loop.on_tick = self._on_tick
        self.loop.on_frame = self._on_frame
        self.loop.on_capture = self._on_capture
        self.runner = RealtimeRunner(self.loop)
        self.view = None
        if settings.view3d:
            from server.runtime.view3d import ArmView

            self.view = ArmView(
                self.loop.publisher, self.world.intrinsics, self.world.target.radius_m
            )
        self.started_wall = time.time()
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._encoded: EncodedFrame | None = None
        self._frame_listeners: list[Callable[[], None]] = []
        self._recorder: _RunRecorder | None = None
        self._job_id: str | None = None
        self._start_lock = threading.Lock()
        self._pending_job: tuple[str, float] | None = None
        self._last_state: EngineState | None = None
        self._log_seq = 0
        self._monitor_running = threading.Event()
        self._monitor: threading.Thread | None = None
        self.events: list[dict] = []
        self._event_seq = itertools.count(1)

    # ----- lifecycle ----------------------------------------------------------------------

    def start(self) -> None:
        """Mark interrupted jobs failed, then start the loop and the monitor."""
        reason = "server stopped while the job ran"
        self.store.fail_interrupted_jobs(reason)
        self.store.fail_interrupted_runs(reason)
        self.runner.start()
        if self.view is not None:
            self.view.start()
        self._monitor_running.set()
        self._monitor = threading.Thread(target=self._monitor_loop, name="monitor", daemon=True)
        self._monitor.start()

    def close(self) -> None:
        """Stop the arm and the threads; finish the active job and run; flush the logs."""
        self.loop.stop("server shutting down")
        time.sleep(0.05)
        self.runner.close()
        self._monitor_running.clear()
        if self._monitor is not None:
            self._monitor.join(timeout=2.0)
        self._observe_state()
        self._forward_logs()
        if self.view is not None:
            self.view.close()

    # ----- reads --------------------------------------------------------------------------

    def snapshot(self) -> Snapshot | None:
        """The latest snapshot."""
        return self.loop.publisher.latest()

    def latest_frame(self) -> EncodedFrame | None:
        """The newest camera frame as JPEG (encoded once, shared by every viewer)."""
        with self._lock:
            frame, encoded = self._frame, self._encoded
        if frame is None:
            return None
        if encoded is not None and encoded.seq == frame.seq:
            return encoded
        ok, data = cv2.imencode(".jpg", frame.image_bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            return None
        encoded = EncodedFrame(frame.seq, frame.stamp_s, data.tobytes())
        with self._lock:
            if self._encoded is None or self._encoded.seq < encoded.seq:
                self._encoded = encoded
        return encoded

    def frame_age_s(self) -> float | None:
        """Seconds since the last camera frame was captured."""
        with self._lock:
            frame = self._frame
        return None if frame is None else max(0.0, self.clock.now() - frame.stamp_s)

    def events_since(self, seq: int) -> list[dict]:
        """Job and state events with a sequence number above seq."""
        with self._lock:
            return [e for e in self.events if e["seq"] > seq]

    # ----- commands -----------------------------------------------------------------------

    def stop(self, reason: str) -> None:
        """STOP: the arm halts at the next control tick."""
        self.loop.stop(reason)

    def start_job(
        self, request: dict, owner: str, idempotency_key: str | None
    ) -> tuple[dict, bool]:
        """Start a servo job (request as the API's JobRequest dict): the stored job and whether
        it is a replay of the job already started with this Idempotency-Key.

        Starts are serialised: two requests racing with one key get one job (the second is the
        replay), and a start while another job is queued (submitted, not yet taken up by the
        control loop) is a ConflictError like a start while one runs."""
        with self._start_lock:
            if idempotency_key:
                existing = self.store.job_by_idempotency_key(idempotency_key)
                if existing is not None:
                    return existing, True
            snapshot = self.snapshot()
            state = snapshot.state if snapshot is not None else EngineState.IDLE
            if state in ACTIVE_STATES and state is not EngineState.CONVERGED:
                raise ConflictError(f"job {snapshot.job_id} is running ({state.value})")
            if self._pending_job is not None:
                raise ConflictError(f"job {self._pending_job[0]} is queued")
            spec = self._job_spec(request, snapshot)
            job = {
                "id": spec.job_id,
                "spec": request,
                "state": "queued",
                "phase": "queued",
                "reason": "waiting for the next control tick",
                "created": time.time(),
                "owner": owner,
                "idempotency_key": idempotency_key,
            }
            self.store.insert_job(job)
            self._pending_job = (spec.job_id, time.monotonic())
            if state is EngineState.CONVERGED:
                self.loop.submit(CancelJob(f"superseded by job {spec.job_id}"))
            self.loop.submit(StartJob(spec))
            return self.store.job(spec.job_id) or job, False

    def cancel_job(self, job_id: str) -> dict:
        """Cancel a job; ConflictError if it is not the active one."""
        job = self.store.job(job_id)
        if job is None:
            raise KeyError(job_id)
        if job["state"] not in ("queued", "running", "succeeded") or self._job_id != job_id:
            raise ConflictError(f"job {job_id} is {job['state']}, not active")
        self.loop.submit(CancelJob("cancelled by request"))
        return job

    def select_candidate(self, candidate_id: int) -> Candidate:
        """The operator chose a candidate of the latest snapshot by its id: the loop is handed
        the candidate's circle, since its candidate list may be renewed before the command is
        applied. Returns the circle selected."""
        candidate = self._candidate(candidate_id, self.snapshot())
        self.loop.submit(SelectCandidate(candidate))
        return candidate

    def pick(self, u_px: float, v_px: float) -> Candidate | None:
        """The operator tapped the image at (u, v) px: the candidate of the latest snapshot
        whose disc holds the point is selected (the nearest centre if several do; returned),
        else the tracker searches for an apple there (None)."""
        intrinsics = self.world.intrinsics
        if not (0 <= u_px < intrinsics.width_px and 0 <= v_px < intrinsics.height_px):
            raise ValueError(f"point ({u_px}, {v_px}) px is outside the image")
        snapshot = self.snapshot()
        under = [
            view
            for view in (snapshot.candidates if snapshot is not None else ())
            if np.hypot(view.x_px - u_px, view.y_px - v_px) <= view.r_px
        ]
        if not under:
            self.loop.submit(PickPoint(u_px, v_px))
            return None
        view = min(under, key=lambda c: np.hypot(c.x_px - u_px, c.y_px - v_px))
        candidate = _as_candidate(view)
        self.loop.submit(SelectCandidate(candidate))
        return candidate

    @staticmethod
    def _candidate(candidate_id: int, snapshot: Snapshot | None) -> Candidate:
        """The circle of a candidate of a snapshot, by id; KeyError if it has none such."""
        views = {c.candidate_id: c for c in snapshot.candidates} if snapshot is not None else {}
        if candidate_id not in views:
            raise KeyError(f"no candidate {candidate_id} in the latest frame")
        return _as_candidate(views[candidate_id])

    def confirm(self) -> None:
        """Confirm the automatic selection; ConflictError if nothing awaits confirmation."""
        snapshot = self.snapshot()
        if snapshot is None or snapshot.state is not EngineState.AWAITING_CONFIRMATION:
            raise ConflictError("no selection is waiting for confirmation")
        self.loop.submit(Confirm())

    def _job_spec(self, request: dict, snapshot: Snapshot | None) -> JobSpec:
        target = request.get("target") or {}
        model = None
        if target.get("apple_model") is not None:
            m = target["apple_model"]
            model = AppleModel(
                np.asarray(m["center_base_m"], dtype=float),
                float(m["radius_m"]),
                np.asarray(m["inspect_point_base_m"], dtype=float),
            )
        candidate_id = target.get("candidate_id")
        candidate = None if candidate_id is None else self._candidate(candidate_id, snapshot)
        point = target.get("point_px")
        diameter = request.get("apple_diameter_m") or (
            2 * model.radius_m if model is not None else 2 * self.world.target.radius_m
        )
        return JobSpec(
            job_id=uuid.uuid4().hex[:12],
            inspection_distance_m=request.get("inspection_distance_m", 0.2),
            apple_diameter_m=diameter,
            target_point_px=None if point is None else (float(point[0]), float(point[1])),
            candidate=candidate,
            apple_model=model,
            view_distance_m=request.get("view_distance_m", 0.5),
            inspection_normal_base=None if model is not None else self._default_normal(),
            require_confirmation=bool(request.get("require_confirmation", False)),
            timeout_s=request.get("timeout_s", 60.0),
        )

    def _default_normal(self) -> np.ndarray:
        """Without a model, inspect the side the camera sees now: the normal toward it."""
        snapshot = self.snapshot()
        if snapshot is None or not np.all(np.isfinite(snapshot.T_base_cam)):
            return np.asarray(self.world.inspection_direction)
        return -np.asarray(snapshot.T_base_cam)[:3, 2]

    # ----- loop callbacks (loop threads) --------------------------------------------------

    def _on_tick(self, tick: TickRecord) -> None:
        recorder = self._recorder
        if recorder is not None:
            recorder.on_tick(tick)

    def add_frame_listener(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` (from the vision thread: keep it tiny) on every new frame."""
        with self._lock:
            self._frame_listeners.append(listener)

    def _on_capture(self, frame: Frame) -> None:
        """Viewers get the frame before tracking: video latency does not wait for vision."""
        with self._lock:
            self._frame = frame
            listeners = list(self._frame_listeners)
        for listener in listeners:
            listener()

    def _on_frame(self, frame: Frame, result: TrackResult) -> None:
        recorder = self._recorder
        if recorder is not None:
            snapshot = self.snapshot()
            desired = None if snapshot is None else snapshot.desired_features_px
            recorder.on_frame(frame, result, desired)

    # ----- monitor ------------------------------------------------------------------------

    def _monitor_loop(self) -> None:
        last_logs = 0.0
        while self._monitor_running.is_set():
            try:
                self._check_deadman()
                self._observe_state()
                if time.monotonic() - last_logs > 0.2:
                    self._forward_logs()
                    last_logs = time.monotonic()
            except Exception as error:  # the monitor must keep the arm safe whatever happens
                self.loop.stop(f"monitor error: {error}")
            time.sleep(0.02)

    def _check_deadman(self) -> None:
        snapshot = self.snapshot()
        if snapshot is None or snapshot.state not in MOVING_STATES:
            return
        holder = self.lease.heartbeat_missing()
        if holder is not None:
            self.loop.stop(
                f"deadman: no heartbeat from the lease holder {holder.label} for more than "
                f"{self.lease.deadman_s:.1f} s",
                fail=True,
            )
            self.store.audit(holder.label, holder.role, "deadman", "arm stopped, job failed")

    def _observe_state(self) -> None:
        snapshot = self.snapshot()
        if snapshot is None:
            return
        self._settle_pending_job(snapshot)
        job_changed = snapshot.job_id is not None and snapshot.job_id != self._job_id
        if job_changed:
            self._begin_run(snapshot)
        if snapshot.state is not self._last_state or job_changed:
            self._on_state(snapshot)
            self._last_state = snapshot.state

    def _settle_pending_job(self, snapshot: Snapshot) -> None:
        """Forget the queued job once the loop has taken it up; fail it if the loop has not
        within PENDING_JOB_TIMEOUT_S (the loop refused it: the log says why), so a refused
        start never leaves a job queued for ever nor blocks the next start."""
        with self._start_lock:
            if self._pending_job is None:
                return
            job_id, submitted = self._pending_job
            if snapshot.job_id == job_id:
                self._pending_job = None
            elif time.monotonic() - submitted > PENDING_JOB_TIMEOUT_S:
                self._pending_job = None
                reason = "the control loop did not start the job (see the log for why)"
                fields = {"state": "failed", "phase": "refused", "reason": reason}
                self.store.update_job(job_id, ended=time.time(), **fields)
                self._event("job", {"job_id": job_id, **fields})

    def _begin_run(self, snapshot: Snapshot) -> None:
        if self._recorder is not None:
            self._end_run(self._last_state or EngineState.ABORTED, "superseded")
        self._job_id = snapshot.job_id
        run_id = uuid.uuid4().hex[:12]
        directory = self.store.runs_dir / run_id
        self._recorder = _RunRecorder(run_id, snapshot.job_id, directory)
        self.store.insert_run(run_id, snapshot.job_id, time.time(), directory)
        self.store.update_job(snapshot.job_id, run_id=run_id, started=time.time())

    def _on_state(self, snapshot: Snapshot) -> None:
        state, phase = job_state_of(snapshot.state)
        self._event("state", {"state": snapshot.state.value, "reason": snapshot.reason})
        if self._job_id is None or snapshot.job_id != self._job_id:
            return
        fields = {"state": state, "phase": phase, "reason": snapshot.reason}
        stored = self.store.job(self._job_id)
        ended = snapshot.state in (EngineState.ABORTED, EngineState.FAILED)
        if ended and stored is not None and stored["state"] == "succeeded":
            # the inspection pose was reached: ending the hold does not undo that
            fields = {"state": "succeeded", "phase": "released", "reason": snapshot.reason}
        if ended:
            fields["ended"] = time.time()
        self.store.update_job(self._job_id, **fields)
        self._event("job", {"job_id": self._job_id, **fields})
        if snapshot.state is EngineState.CONVERGED and self._recorder is not None:
            self._recorder.mark("converged")
        if snapshot.state in (EngineState.ABORTED, EngineState.FAILED):
            self._end_run(snapshot.state, snapshot.reason)

    def _end_run(self, state: EngineState, reason: str) -> None:
        recorder, self._recorder = self._recorder, None
        if recorder is None:
            return
        recorder.mark("final")
        summary = self._summary(recorder, state, reason)
        recorder.finish(summary)
        try:
            from server.report import draw_report

            draw_report(recorder.directory)
        except Exception as error:  # a figure must never cost the record
            self.loop.publisher.log(
                self.clock.now(), "WARNING", f"run {recorder.run_id}: no figure: {error}", "", None
            )
        self.store.finish_run(recorder.run_id, state.value, summary)

    def _summary(self, recorder: _RunRecorder, state: EngineState, reason: str) -> dict:
        ticks = recorder.ticks
        errors = [t.error_norm for t in ticks if t.error_norm is not None]
        converged = [t.t_s for t in ticks if t.state is EngineState.CONVERGED]
        start = ticks[0].t_s if ticks else 0.0
        return {
            "run_id": recorder.run_id,
            "job_id": recorder.job_id,
            "scenario": self.world.scenario.name,
            "seed": self.world.scenario.seed,
            "state": state.value,
            "reason": reason,
            "converged": bool(converged),
            "time_to_converge_s": (converged[0] - start) if converged else None,
            "final_error": errors[-1] if errors else None,
            "ticks_recorded": len(ticks),
            "frames_recorded": len(recorder.replay),
            "duration_s": (ticks[-1].t_s - start) if ticks else 0.0,
        }

    def _event(self, kind: str, body: dict) -> None:
        with self._lock:
            self.events.append({"seq": next(self._event_seq), "type": kind, **body})
            del self.events[:-500]

    def _forward_logs(self) -> None:
        entries = self.loop.publisher.log_entries(self._log_seq)
        if not entries:
            return
        self._log_seq = entries[-1].seq
        offset = time.time() - self.clock.now()
        self.store.add_logs(
            [(e.t_s + offset, e.t_s, e.level, e.message, e.state, e.job_id) for e in entries]
        )


def _as_candidate(view: CandidateView) -> Candidate:
    """The detector's candidate behind a published candidate view."""
    return Candidate(view.x_px, view.y_px, view.r_px, view.score)
