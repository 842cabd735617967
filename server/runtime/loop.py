"""The real-time loop: a vision stage at camera rate and a control stage at the arm's 100 Hz.

The loop owns the engine objects (tracker, controller state) and the drivers; it is the only
place that mutates them. Other threads talk to it through :meth:`ServoLoop.submit` (a queue of
commands, applied at the next control tick) and :meth:`ServoLoop.stop` (bypasses the queue: the
next tick sends a zero command and aborts the job), and read what it publishes
(:class:`~server.runtime.snapshot.Publisher`).

The same code runs stepped on a :class:`~server.clock.ManualClock` (:meth:`ServoLoop.step`, for
tests, benchmarks and headless runs faster than real time) and in real-time threads
(:class:`RealtimeRunner`, for the server). In stepped mode a tracker result becomes visible to
the control stage ``vision_latency_s`` after its frame's capture, a deterministic stand-in for
the processing time.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from server.clock import Clock
from server.engine.camera import CameraIntrinsics
from server.engine.controller import (
    ControllerConfig,
    ControlOutput,
    ConvergenceMonitor,
    apple_center_base,
    camera_to_tool_twist_map,
    camera_twist_to_tool_twist,
    compute_control,
    desired_features,
)
from server.engine.detector import Candidate, DetectorConfig
from server.engine.kinematics import MicoKinematics
from server.engine.planning import AppleModel, joint_move_rates_deg_s, solve_ik, view_pose
from server.engine.tracker import (
    DECISION_DISPLAY_CELL_PX,
    AppleTracker,
    TrackerConfig,
    TrackerState,
    TrackResult,
)
from server.hardware.protocols import ArmDriver, ArmState, CameraDriver, Frame
from server.runtime.snapshot import (
    ACTIVE_STATES,
    CandidateView,
    EngineState,
    Publisher,
    Snapshot,
    frozen,
)

CONTROL_PERIOD_S = 0.01
GIL_SWITCH_INTERVAL_S = 0.0002
CONTROL_THREAD_PRIORITY = 10
"""SCHED_FIFO priority of the control thread (1-99; low, above every normal thread)."""


@dataclass(frozen=True)
class JobSpec:
    """A servo job: which apple, how to approach it, and the goal.

    The target is an image point the operator tapped (``target_point_px``), a candidate (the
    circle of one of the published candidates, resolved from its id when the job was
    requested), or, with neither, the decision matrix's choice near the principal point. With
    ``apple_model`` (the planner's sphere) the arm first moves in joint space to the initial
    view pose on its normal at ``view_distance_m``; the model's normal (or
    ``inspection_normal_base``) then drives the secondary task.
    """

    job_id: str
    inspection_distance_m: float = 0.2
    apple_diameter_m: float = 0.076
    target_point_px: tuple[float, float] | None = None
    candidate: Candidate | None = None
    apple_model: AppleModel | None = None
    view_distance_m: float = 0.5
    """Initial view distance (m); without a model, the expected distance of the apple at the
    start (it sets the expected image radius for the decision matrix)."""
    inspection_normal_base: np.ndarray | None = None
    require_confirmation: bool = False
    timeout_s: float = 30.0


@dataclass(frozen=True)
class LoopConfig:
    """The loop's timing, watchdogs and the controller template for jobs."""

    controller: ControllerConfig = field(default_factory=ControllerConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    command_space: str = "cartesian"
    """"cartesian" (the arm's in/cartesian_velocity) or "joint" (damped least squares to joint
    rates, in/joint_velocity)."""
    camera_fps: float = 30.0
    vision_latency_s: float = 0.02
    stale_frames: int = 3
    """No new tracker result for this many frame periods stops the arm."""
    stale_arm_s: float = 0.3
    """An arm state older than this stops the arm."""
    lost_timeout_s: float = 2.0
    """Target not tracked (or features stale) this long while servoing fails the job."""
    idle_view_distance_m: float = 0.5
    """Expected apple distance (m) for the tracker that runs before any job."""
    view_move_max_deg_s: float = 20.0
    view_reached_deg: float = 0.5
    dls_damping: float = 0.02

    def __post_init__(self) -> None:
        if self.command_space not in ("cartesian", "joint"):
            raise ValueError(f"command_space must be cartesian or joint, not {self.command_space}")


@dataclass(frozen=True)
class StartJob:
    """Start a job (refused while one runs)."""

    spec: JobSpec


@dataclass(frozen=True)
class CancelJob:
    """Cancel the running job: the arm stops, the state becomes ABORTED."""

    reason: str = "cancelled"


@dataclass(frozen=True)
class SelectCandidate:
    """The operator chose a candidate of a published snapshot: its circle, not its index, so
    that a candidate list renewed before the command is applied cannot swap the apple."""

    candidate: Candidate


@dataclass(frozen=True)
class PickPoint:
    """The operator tapped the image at (u, v) px."""

    u_px: float
    v_px: float


@dataclass(frozen=True)
class Confirm:
    """The operator confirmed the automatic selection."""


Command = StartJob | CancelJob | SelectCandidate | PickPoint | Confirm


@dataclass
class _Job:
    spec: JobSpec
    controller: ControllerConfig
    started_s: float
    view_joints_rad: np.ndarray | None = None
    servo_started_s: float | None = None
    converged_at_s: float | None = None
    untracked_since_s: float | None = None


@dataclass
class TickRecord:
    """What one control tick did (the recorder keeps these)."""

    t_s: float
    state: EngineState
    features: np.ndarray | None
    desired: np.ndarray | None
    error: np.ndarray | None
    error_norm: float | None
    v_cam: np.ndarray
    v_base: np.ndarray
    joints_rad: np.ndarray
    lifted: bool


class ServoLoop:
    """Vision and control stages over one arm and one camera."""

    def __init__(
        self,
        kinematics: MicoKinematics,
        arm: ArmDriver,
        camera: CameraDriver,
        clock: Clock,
        intrinsics: CameraIntrinsics,
        detector_config: DetectorConfig,
        config: LoopConfig | None = None,
        publisher: Publisher | None = None,
        on_tick: Callable[[TickRecord], None] | None = None,
        on_frame: Callable[[Frame, TrackResult], None] | None = None,
        on_capture: Callable[[Frame], None] | None = None,
    ) -> None:
        self.kinematics = kinematics.clone()
        self.arm = arm
        self.camera = camera
        self.clock = clock
        self.intrinsics = intrinsics
        self.detector_config = detector_config
        self.config = config or LoopConfig()
        self.publisher = publisher or Publisher()
        self.on_tick = on_tick
        self.on_frame = on_frame
        self.on_capture = on_capture
        """Called with each frame as soon as it is read, before tracking (live video)."""
        self._commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self._stop_requested = threading.Event()
        self._stop_reason = ""
        self._stop_state = EngineState.ABORTED
        self._vision_lock = threading.Lock()
        self._pending_vision: list[Callable[[AppleTracker], None]] = []
        self._pending_results: list[tuple[float, TrackResult, Frame]] = []
        self._result: TrackResult | None = None
        self._result_frame: Frame | None = None
        self._tracked: TrackResult | None = None
        self._tracked_visible_s: float | None = None
        """The latest result with features and when it became visible: servoing coasts on it
        through a few untracked frames (``stale_frames``), then stops the arm."""
        self.tracker: AppleTracker | None = None
        """Runs from the start, so the operator sees candidates and the automatic choice (and
        can pick another) before a job starts."""
        self.state = EngineState.IDLE
        self.reason = "no job"
        self._job: _Job | None = None
        self._monitor = ConvergenceMonitor(1.0, 0.0)
        self._seq = 0
        self._last_output: ControlOutput | None = None
        self._last_v_cam = np.zeros(6)
        self._last_v_base = np.zeros(6)
        self.tracker = self._new_tracker(
            self.config.controller.apple_diameter_m, self.config.idle_view_distance_m, False
        )
        self._log("INFO", "loop ready")

    # ----- thread-safe entry points -------------------------------------------------------

    def submit(self, command: Command) -> None:
        """Queue a command for the next control tick (any thread)."""
        self._commands.put(command)

    def stop(self, reason: str = "STOP", fail: bool = False) -> None:
        """Stop the arm at the next tick from any state (any thread; bypasses the queue).

        The job ends ABORTED, or FAILED with ``fail`` (a safety stop such as the deadman)."""
        self._stop_reason = reason
        self._stop_state = EngineState.FAILED if fail else EngineState.ABORTED
        self._stop_requested.set()

    @property
    def job_id(self) -> str | None:
        """The current (or last) job's id."""
        return None if self._job is None else self._job.spec.job_id

    # ----- stepped mode ---------------------------------------------------------------------

    def step(self, dt_s: float = CONTROL_PERIOD_S) -> Snapshot:
        """Advance a ManualClock by dt_s and run both stages once (stepped mode)."""
        advance = getattr(self.clock, "advance", None)
        if advance is None:
            raise TypeError("step() needs a ManualClock; use RealtimeRunner for live time")
        advance(dt_s)
        self.vision_step(stepped=True)
        return self.control_step()

    # ----- vision stage -------------------------------------------------------------------

    def vision_step(self, stepped: bool = False) -> TrackResult | None:
        """Process the newest frame, if any (camera rate). Never raises for a bad frame."""
        try:
            frame = self.camera.read()
        except Exception as error:  # a broken driver must not kill the loop
            self._log("ERROR", f"camera read failed: {error}")
            return None
        with self._vision_lock:
            actions, self._pending_vision = self._pending_vision, []
            tracker = self.tracker
        assert tracker is not None
        for action in actions:
            action(tracker)
        if frame is None:
            return None
        if self.on_capture is not None:
            self.on_capture(frame)
        try:
            result = tracker.process(frame.image_bgr, frame.stamp_s)
        except Exception as error:
            self._log("ERROR", f"tracker failed on frame {frame.seq}: {error}")
            return None
        self._deliver(frame, result, stepped)
        if self.on_frame is not None:
            self.on_frame(frame, result)
        return result

    def _deliver(self, frame: Frame, result: TrackResult, stepped: bool) -> None:
        visible_s = frame.stamp_s + self.config.vision_latency_s if stepped else self.clock.now()
        with self._vision_lock:
            self._pending_results.append((visible_s, result, frame))

    def _take_visible_results(self, now_s: float) -> None:
        with self._vision_lock:
            due = [item for item in self._pending_results if item[0] <= now_s + 1e-9]
            self._pending_results = [i for i in self._pending_results if i[0] > now_s + 1e-9]
        for visible_s, result, frame in due:
            self._result_frame = frame
            self._result = result
            if result.tracked:
                self._tracked, self._tracked_visible_s = result, visible_s

    def _vision(self, action: Callable[[AppleTracker], None]) -> None:
        with self._vision_lock:
            self._pending_vision.append(action)

    # ----- control stage ------------------------------------------------------------------

    def control_step(self) -> Snapshot:
        """One control tick (100 Hz): commands, watchdogs, the state machine, the arm command."""
        now = self.clock.now()
        self._take_visible_results(now)
        self._drain_commands(now)
        arm_state = self._read_arm(now)
        v_cam = np.zeros(6)
        if self._stop_requested.is_set():
            self._stop_requested.clear()
            self._halt(now, self._stop_state, self._stop_reason or "STOP")
        elif arm_state is not None and self.state in ACTIVE_STATES:
            v_cam = self._run_state(now, arm_state)
        if self.state in ACTIVE_STATES and self.state is not EngineState.MOVING_TO_VIEW:
            self._send(v_cam, arm_state)
        snapshot = self._snapshot(now, arm_state)
        self.publisher.publish(snapshot)
        if self.on_tick is not None and arm_state is not None:
            self.on_tick(self._tick_record(now, arm_state))
        return snapshot

    def _read_arm(self, now: float) -> ArmState | None:
        try:
            state = self.arm.read_state()
        except Exception as error:
            if self.state in ACTIVE_STATES:
                self._halt(now, EngineState.FAILED, f"arm state unavailable: {error}")
            return None
        stale = now - state.stamp_s > self.config.stale_arm_s
        bad = not (np.all(np.isfinite(state.joints_rad)) and state.connected)
        if (stale or bad) and self.state in ACTIVE_STATES:
            why = "arm disconnected" if not state.connected else "arm state stale or non-finite"
            self._halt(now, EngineState.FAILED, why)
        if stale or bad:
            return None
        return state

    def _drain_commands(self, now: float) -> None:
        while True:
            try:
                command = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                self._apply(command, now)
            except ValueError as error:
                self._log("WARNING", f"{type(command).__name__} refused: {error}")

    def _apply(self, command: Command, now: float) -> None:
        if isinstance(command, StartJob):
            self._start(command.spec, now)
        elif isinstance(command, CancelJob):
            if self.state in ACTIVE_STATES:
                self._halt(now, EngineState.ABORTED, command.reason)
        elif isinstance(command, PickPoint):
            u, v = command.u_px, command.v_px
            if not (0 <= u < self.intrinsics.width_px and 0 <= v < self.intrinsics.height_px):
                raise ValueError(f"point ({u}, {v}) px is outside the image")
            self._vision(lambda tracker: tracker.pick(u, v))
            self._log("INFO", f"operator picked ({u:.0f}, {v:.0f}) px")
        elif isinstance(command, SelectCandidate):
            chosen = command.candidate
            self._vision(lambda tracker: tracker.select_candidate(chosen))
            self._log(
                "INFO",
                f"operator selected the candidate at ({chosen.x_px:.0f}, {chosen.y_px:.0f}) px, "
                f"r {chosen.r_px:.0f} px",
            )
        elif isinstance(command, Confirm):
            self._vision(lambda tracker: tracker.confirm())
            self._log("INFO", "operator confirmed the selection")

    def _start(self, spec: JobSpec, now: float) -> None:
        if self.state in ACTIVE_STATES:
            raise ValueError(f"job {self.job_id} is running ({self.state})")
        controller = replace(
            self.config.controller,
            apple_diameter_m=spec.apple_diameter_m,
            inspection_distance_m=spec.inspection_distance_m,
        )
        self._job = _Job(spec, controller, now)
        self._monitor = ConvergenceMonitor(
            controller.convergence_threshold,
            controller.settle_s,
            controller.convergence_depth_tolerance_m,
        )
        self._last_output = None
        self._result = None
        self._tracked = self._tracked_visible_s = None
        self._log("INFO", f"job {spec.job_id} started")
        if spec.apple_model is not None:
            self._plan_view(spec, now)
        else:
            self._begin_acquiring(now, spec.view_distance_m)

    def _plan_view(self, spec: JobSpec, now: float) -> None:
        assert spec.apple_model is not None
        joints = self.arm.read_state().joints_rad
        T_now = self.kinematics.camera_pose(joints)
        T_view = view_pose(spec.apple_model, spec.view_distance_m, up_hint=-T_now[:3, 1])
        result = solve_ik(self.kinematics, T_view, joints)
        if not result.reachable:
            self._set_state(now, EngineState.FAILED, f"unreachable: {result.reason}")
            return
        assert self._job is not None
        self._job.view_joints_rad = result.joints_rad
        self._set_state(now, EngineState.MOVING_TO_VIEW, "moving to the initial view pose")

    def _new_tracker(
        self, diameter_m: float, distance_m: float, require_confirmation: bool
    ) -> AppleTracker:
        expected_r = self.intrinsics.fx_px * diameter_m / 2 / distance_m
        config = replace(self.config.tracker, require_confirmation=require_confirmation)
        return AppleTracker(self.intrinsics, self.detector_config, expected_r, config)

    def _begin_acquiring(self, now: float, expected_distance_m: float) -> None:
        """Track the job's apple: the one the idle tracker already follows (what the operator
        saw selected) when the job names no target, else a fresh search for the named one."""
        assert self._job is not None
        spec = self._job.spec
        explicit = (
            spec.target_point_px is not None
            or spec.candidate is not None
            or spec.apple_model is not None
            or spec.require_confirmation
        )
        current = self.tracker
        if explicit or current is None or current.state is not TrackerState.TRACKING:
            tracker = self._new_tracker(
                spec.apple_diameter_m, expected_distance_m, spec.require_confirmation
            )
            if spec.target_point_px is not None:
                tracker.restart(*spec.target_point_px)
            if spec.candidate is not None:
                tracker.select_candidate(spec.candidate)
            with self._vision_lock:
                self.tracker = tracker
                self._pending_results = []
            self._result = None
            self._tracked = self._tracked_visible_s = None
        self._set_state(now, EngineState.ACQUIRING, "looking for the target apple")

    def _run_state(self, now: float, arm_state: ArmState) -> np.ndarray:
        job = self._job
        assert job is not None
        if arm_state.faults:
            self._halt(now, EngineState.FAILED, f"limit: {'; '.join(arm_state.faults)}")
            return np.zeros(6)
        if now - job.started_s > job.spec.timeout_s and self.state is not EngineState.CONVERGED:
            self._halt(now, EngineState.FAILED, f"timeout after {job.spec.timeout_s:.0f} s")
            return np.zeros(6)
        if self.state is EngineState.MOVING_TO_VIEW:
            self._move_to_view(now, arm_state)
            return np.zeros(6)
        result = self._result
        if self.state in (EngineState.ACQUIRING, EngineState.AWAITING_CONFIRMATION):
            self._await_target(now, result)
            return np.zeros(6)
        return self._servo(now, arm_state, result)

    def _move_to_view(self, now: float, arm_state: ArmState) -> None:
        job = self._job
        assert job is not None and job.view_joints_rad is not None
        error = job.view_joints_rad - arm_state.joints_rad
        if np.max(np.abs(np.degrees(error))) < self.config.view_reached_deg:
            self.arm.send_joint_velocity(np.zeros(6))
            self._begin_acquiring(now, job.spec.view_distance_m)
            return
        rates = joint_move_rates_deg_s(
            arm_state.joints_rad, job.view_joints_rad, self.config.view_move_max_deg_s
        )
        self.arm.send_joint_velocity(rates)

    def _await_target(self, now: float, result: TrackResult | None) -> None:
        if result is None:
            return
        if result.state is TrackerState.TRACKING:
            assert self._job is not None
            self._job.servo_started_s = now
            self._set_state(now, EngineState.SERVOING, f"target selected: {result.reason}")
        elif result.awaiting_confirmation and self.state is EngineState.ACQUIRING:
            self._set_state(
                now, EngineState.AWAITING_CONFIRMATION, "operator to confirm the selected apple"
            )

    def _features_fresh(self, now: float) -> bool:
        if self._tracked_visible_s is None:
            return False
        max_age = self.config.stale_frames / self.config.camera_fps
        return now - self._tracked_visible_s <= max_age + 1e-9

    def _servo(self, now: float, arm_state: ArmState, result: TrackResult | None) -> np.ndarray:
        job = self._job
        assert job is not None
        if not self._features_fresh(now):
            if job.untracked_since_s is None:
                job.untracked_since_s = now
                why = "target lost" if result is None or not result.tracked else "features stale"
                self._log("WARNING", f"{why}: holding the arm")
            if now - job.untracked_since_s > self.config.lost_timeout_s:
                self._halt(now, EngineState.FAILED, "target lost")
            self._monitor.reset()
            self._last_output = None
            return np.zeros(6)
        if job.untracked_since_s is not None:
            self._log("INFO", "target tracked again")
            job.untracked_since_s = None
        T_base_cam = self.kinematics.camera_pose(arm_state.joints_rad)
        normal_cam = self._normal_cam(job, T_base_cam)
        try:
            assert self._tracked is not None
            command_map = camera_to_tool_twist_map(arm_state.T_base_ee, self.kinematics.T_ee_cam)
            output = compute_control(
                self._tracked.features, job.controller, normal_cam, command_map
            )
        except ValueError as error:
            self._halt(now, EngineState.FAILED, f"non-finite or degenerate features: {error}")
            return np.zeros(6)
        if not np.all(np.isfinite(output.v_cam)):
            self._halt(now, EngineState.FAILED, "non-finite velocity command")
            return np.zeros(6)
        self._last_output = output
        converged = self._monitor.update(output.error_norm, now, output.depth_error_m)
        if converged and self.state is EngineState.SERVOING:
            job.converged_at_s = now
            self._set_state(
                now,
                EngineState.CONVERGED,
                f"error {output.error_norm:.2e} < {job.controller.convergence_threshold:.0e}, "
                f"depth off by {1e3 * output.depth_error_m:+.1f} mm, "
                f"for {job.controller.settle_s:.1f} s; holding",
            )
        return output.v_cam

    def _normal_cam(self, job: _Job, T_base_cam: np.ndarray) -> np.ndarray | None:
        normal = job.spec.inspection_normal_base
        if job.spec.apple_model is not None:
            normal = job.spec.apple_model.normal
        if normal is None:
            return None
        return T_base_cam[:3, :3].T @ np.asarray(normal, dtype=float)

    def _send(self, v_cam: np.ndarray, arm_state: ArmState | None) -> None:
        """Stream the command (zero when holding): the arm stops if the stream pauses."""
        if arm_state is None:
            v_cam = np.zeros(6)
            T_base_ee = np.eye(4)
        else:
            T_base_ee = arm_state.T_base_ee
        v_base = camera_twist_to_tool_twist(v_cam, T_base_ee, self.kinematics.T_ee_cam)
        try:
            if self.config.command_space == "joint" and arm_state is not None:
                self.arm.send_joint_velocity(np.degrees(self._joint_rates(v_cam, arm_state)))
            else:
                self.arm.send_cartesian_velocity(v_base[:3], v_base[3:])
        except Exception as error:
            self._log("ERROR", f"arm command failed: {error}")
            self._halt(self.clock.now(), EngineState.FAILED, f"arm command failed: {error}")
            v_cam, v_base = np.zeros(6), np.zeros(6)
        self._last_v_cam, self._last_v_base = v_cam, v_base

    def _joint_rates(self, v_cam: np.ndarray, arm_state: ArmState) -> np.ndarray:
        J = self.kinematics.camera_jacobian(arm_state.joints_rad)
        damping = self.config.dls_damping**2
        return J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), v_cam)

    def _halt(self, now: float, state: EngineState, reason: str) -> None:
        """Stop the arm now and end the job (if any) in ``state``."""
        try:
            self.arm.stop()
        except Exception as error:
            self._log("ERROR", f"arm stop failed: {error}")
        self._last_v_cam, self._last_v_base = np.zeros(6), np.zeros(6)
        if self.state in ACTIVE_STATES:
            self._set_state(now, state, reason, level="WARNING")
        else:
            self._log("INFO", f"arm stopped ({reason})")

    def _set_state(self, now: float, state: EngineState, reason: str, level: str = "INFO") -> None:
        previous = self.state
        self.state, self.reason = state, reason
        self._log(level, f"{previous} -> {state}: {reason}", now)

    def _log(self, level: str, message: str, now: float | None = None) -> None:
        t = self.clock.now() if now is None else now
        self.publisher.log(t, level, message, self.state.value, self.job_id)

    # ----- what is published --------------------------------------------------------------

    def _snapshot(self, now: float, arm_state: ArmState | None) -> Snapshot:
        self._seq += 1
        job = self._job
        output = self._last_output if self.state in ACTIVE_STATES else None
        result = self._result
        joints = arm_state.joints_rad if arm_state is not None else np.full(6, np.nan)
        T_base_cam = (
            self.kinematics.camera_pose(joints)
            if arm_state is not None
            else np.full((4, 4), np.nan)
        )
        desired = desired_features(job.controller) if job is not None else None
        features = None if result is None or not result.tracked else result.features
        center_base = goal = None
        if output is not None and arm_state is not None:
            center_base = apple_center_base(output.center_cam_m, T_base_cam)
            normal_cam = self._normal_cam(job, T_base_cam) if job is not None else None
            if normal_cam is not None and job is not None:
                goal = center_base + job.controller.inspection_distance_m * (
                    T_base_cam[:3, :3] @ normal_cam
                )
        frame = self._result_frame
        return Snapshot(
            seq=self._seq,
            t_s=now,
            state=self.state,
            reason=self.reason,
            job_id=self.job_id,
            tracker_state=result.state.value if result is not None else "IDLE",
            tracker_reason=result.reason if result is not None else "",
            image_seq=frame.seq if frame is not None else None,
            image_stamp_s=frame.stamp_s if frame is not None else None,
            features=frozen(features),
            features_px=frozen(None if features is None else result.features_px),
            desired_features=frozen(desired),
            desired_features_px=frozen(None if desired is None else self._to_px(desired)),
            error=frozen(None if output is None else output.error),
            error_norm=None if output is None else output.error_norm,
            v_cam=frozen(self._last_v_cam),
            v_base=frozen(self._last_v_base),
            joints_rad=frozen(joints),
            T_base_cam=frozen(T_base_cam),
            apple_center_base_m=frozen(center_base),
            goal_position_base_m=frozen(goal),
            candidates=self._candidate_views(result),
            selected_candidate=self._selected_view(result),
            roi_px=None
            if result is None or result.roi is None
            else (result.roi.x_px, result.roi.y_px, result.roi.radius_px),
            gain=None if output is None else output.gain,
            lifted=bool(output is not None and output.lifted),
            arm_connected=arm_state is not None,
            arm_stamp_s=None if arm_state is None else arm_state.stamp_s,
            converged_at_s=None if job is None else job.converged_at_s,
            decision_map=None if result is None else result.decision_map,
            decision_cell_px=DECISION_DISPLAY_CELL_PX,
        )

    def _to_px(self, features: np.ndarray) -> np.ndarray:
        uv = self.intrinsics.to_pixels(features[:2])
        return np.concatenate([uv, self.intrinsics.moments_to_pixels(*features[2:])])

    @staticmethod
    def _candidate_views(result: TrackResult | None) -> tuple[CandidateView, ...]:
        if result is None:
            return ()
        return tuple(
            CandidateView(i, c.x_px, c.y_px, c.r_px, c.score)
            for i, c in enumerate(result.candidates)
        )

    @staticmethod
    def _selected_view(result: TrackResult | None) -> CandidateView | None:
        """The candidate the decision matrix chose (id -1 once it is no longer a candidate)."""
        if result is None or result.selection is None:
            return None
        chosen = result.selection
        index = next((i for i, c in enumerate(result.candidates) if c == chosen), -1)
        return CandidateView(index, chosen.x_px, chosen.y_px, chosen.r_px, chosen.score)

    def _tick_record(self, now: float, arm_state: ArmState) -> TickRecord:
        output = self._last_output if self.state in ACTIVE_STATES else None
        result = self._result
        return TickRecord(
            t_s=now,
            state=self.state,
            features=None if result is None or not result.tracked else result.features.copy(),
            desired=None if self._job is None else desired_features(self._job.controller),
            error=None if output is None else output.error.copy(),
            error_norm=None if output is None else output.error_norm,
            v_cam=self._last_v_cam.copy(),
            v_base=self._last_v_base.copy(),
            joints_rad=arm_state.joints_rad.copy(),
            lifted=bool(output is not None and output.lifted),
        )


def _raise_thread_priority() -> bool:
    """Give the calling thread (the control stage) a real-time scheduling priority where the OS
    allows it (Linux, root or CAP_SYS_NICE); False where it does not (the loop runs anyway)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(CONTROL_THREAD_PRIORITY))
    except (AttributeError, OSError):
        return False
    return True


class RealtimeRunner:
    """Runs a loop's stages in two real-time threads on a wall clock (the live server).

    The control thread ticks at absolute deadlines every ``CONTROL_PERIOD_S`` (no drift); the
    vision thread processes frames as the camera delivers them. ``close`` stops both and leaves
    the arm stopped.
    """

    def __init__(self, loop: ServoLoop) -> None:
        self.loop = loop
        self._running = threading.Event()
        self._threads: list[threading.Thread] = []
        self.periods_s: list[float] = []
        self.realtime_priority = False
        """Whether the control thread got a real-time scheduling priority."""

    def start(self) -> None:
        """Start the vision and control threads.

        Shortens the interpreter's thread switch interval (process-wide) to
        ``GIL_SWITCH_INTERVAL_S``: with the default 5 ms, pure-Python stretches of the vision
        stage would delay control ticks by up to that much."""
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        self._running.set()
        self._threads = [
            threading.Thread(target=self._vision, name="vision", daemon=True),
            threading.Thread(target=self._control, name="control", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def close(self) -> None:
        """Stop the threads, then the arm."""
        self._running.clear()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.loop.stop("server shutting down")
        self.loop.control_step()
        self.loop.arm.stop()

    def _vision(self) -> None:
        while self._running.is_set():
            if self.loop.vision_step() is None:
                time.sleep(0.002)

    def _control(self) -> None:
        self.realtime_priority = _raise_thread_priority()
        next_tick = time.monotonic()
        last = None
        while self._running.is_set():
            now = time.monotonic()
            if last is not None and len(self.periods_s) < 100_000:
                self.periods_s.append(now - last)
            last = now
            try:
                self.loop.control_step()
            except Exception as error:  # the control thread must survive and keep the arm safe
                self.loop.stop(f"control error: {error}")
            next_tick += CONTROL_PERIOD_S
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                next_tick = time.monotonic()
