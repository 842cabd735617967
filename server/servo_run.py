"""Headless servo runs in simulation (``orchard-servo run`` and the paper's experiments).

One job on a scenario's simulated Mico and orchard, stepped on a ManualClock faster than real
time, scored against the simulator's ground truth: where the camera really ended relative to
the true apple (which sways in the wind), which apple the tracker really followed, and how fast
the tool really moved.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from server.clock import ManualClock
from server.engine.controller import ControllerConfig
from server.engine.kinematics import MicoKinematics
from server.engine.planning import AppleModel
from server.engine.spatial import transform_points
from server.engine.tracker import TrackerConfig, TrackResult
from server.hardware.protocols import Frame
from server.hardware.simulation import build_rig
from server.runtime.loop import (
    CONTROL_PERIOD_S,
    JobSpec,
    LoopConfig,
    ServoLoop,
    StartJob,
    TickRecord,
)
from server.runtime.snapshot import ACTIVE_STATES, EngineState
from server.scenario import SimWorld
from server.track_run import detector_config_for, identify

SERIES_FORMAT = "orchard-servo-run/1"


@dataclass(frozen=True)
class RunOptions:
    """How a headless run is driven."""

    controller: ControllerConfig = field(default_factory=ControllerConfig)
    hold_s: float = 2.0
    """Simulated time to keep holding after convergence (wind oscillation is measured here)."""
    from_model: bool = False
    """Start with the paper's initialization: move to the initial view pose computed from the
    true apple as the planner's sphere model, then servo."""
    command_space: str = "cartesian"
    duration_s: float | None = None
    """Give up after this much simulated time (default: the scenario's duration)."""


@dataclass
class KeyFrame:
    """An image kept for the run's figure, with the ellipses to draw on it (px features)."""

    label: str
    t_s: float
    image_bgr: np.ndarray
    observed_px: np.ndarray | None
    desired_px: np.ndarray | None


@dataclass
class ServoRun:
    """The summary, the time series and the key frames of one run."""

    summary: dict
    series: dict[str, list]
    key_frames: list[KeyFrame]


class _Scorer:
    """Ground truth per frame and per tick, collected while the loop runs."""

    def __init__(self, world: SimWorld, rig, loop: ServoLoop) -> None:
        self.world = world
        self.rig = rig
        self.loop = loop
        self.series: dict[str, list] = {key: [] for key in _SERIES_KEYS}
        self.identities: list[int | None] = []
        self.selected_identity: int | None = None
        self.track_losses = 0
        self.frames = 0
        self._was_tracked = False
        self._true_center_base = world.target.center_m.copy()
        self.key_frames: list[KeyFrame] = []
        self._first_tracked = False
        self._last_frame: tuple[Frame, TrackResult] | None = None

    def on_frame(self, frame: Frame, result: TrackResult) -> None:
        self.frames += 1
        truth = frame.truth
        T_base_cam = self.rig.camera_pose()
        target_truth = truth.apple(self.world.target_id)
        self._true_center_base = transform_points(T_base_cam, target_truth.center_cam_m)
        if result.tracked:
            identity = identify(result.ellipse_px, truth)
            self.identities.append(identity)
            if self.selected_identity is None:
                self.selected_identity = identity
        if self._was_tracked and not result.tracked:
            self.track_losses += 1
        self._was_tracked = result.tracked
        if result.tracked and not self._first_tracked:
            self._first_tracked = True
            self._keep("initial", frame, result)
        self._last_frame = (frame, result)

    def _keep(self, label: str, frame: Frame, result: TrackResult) -> None:
        snapshot = self.loop.publisher.latest()
        desired_px = None if snapshot is None else snapshot.desired_features_px
        self.key_frames.append(
            KeyFrame(
                label,
                frame.stamp_s,
                frame.image_bgr.copy(),
                None if not result.tracked else result.features_px.copy(),
                None if desired_px is None else np.array(desired_px),
            )
        )

    def keep_last(self, label: str) -> None:
        if self._last_frame is not None:
            self._keep(label, *self._last_frame)

    def on_tick(self, tick: TickRecord) -> None:
        kin = self.rig.kinematics
        arm_state = self.rig.arm.read_state()
        T_base_cam = kin.camera_pose(tick.joints_rad)
        goal = self._true_center_base + self.world.inspection_distance_m * np.asarray(
            self.world.inspection_direction
        )
        tool_twist = kin.ee_jacobian(tick.joints_rad) @ arm_state.joint_velocities_rad_s
        viewing = T_base_cam[:3, 2]
        toward = -np.asarray(self.world.inspection_direction)
        s = self.series
        s["t_s"].append(tick.t_s)
        s["state"].append(tick.state.value)
        s["features"].append(_listed(tick.features))
        s["desired"].append(_listed(tick.desired))
        s["error"].append(_listed(tick.error))
        s["error_norm"].append(tick.error_norm)
        s["v_cam"].append(tick.v_cam.tolist())
        s["v_base"].append(tick.v_base.tolist())
        s["q"].append(tick.joints_rad.tolist())
        s["lifted"].append(tick.lifted)
        s["position_error_mm"].append(float(np.linalg.norm(T_base_cam[:3, 3] - goal) * 1e3))
        s["view_angle_deg"].append(
            float(np.degrees(np.arccos(np.clip(viewing @ toward, -1.0, 1.0))))
        )
        s["tool_linear_m_s"].append(float(np.linalg.norm(tool_twist[:3])))
        s["tool_angular_rad_s"].append(float(np.linalg.norm(tool_twist[3:])))
        s["in_deadband"].append(self._in_deadband(tick))

    def _in_deadband(self, tick: TickRecord) -> bool:
        """A non-zero command that the arm ignores entirely while the error is above the
        convergence threshold: lost in the deadband."""
        config = self.rig.arm.config
        linear = np.linalg.norm(tick.v_base[:3])
        angular = np.linalg.norm(tick.v_base[3:])
        threshold = self.loop.config.controller.convergence_threshold
        return bool(
            tick.error_norm is not None
            and tick.error_norm > threshold
            and (linear > 0 or angular > 0)
            and linear < config.linear_deadband_m_s
            and angular < config.angular_deadband_rad_s
        )


_SERIES_KEYS = (
    "t_s",
    "state",
    "features",
    "desired",
    "error",
    "error_norm",
    "v_cam",
    "v_base",
    "q",
    "lifted",
    "position_error_mm",
    "view_angle_deg",
    "tool_linear_m_s",
    "tool_angular_rad_s",
    "in_deadband",
)


def _listed(array: np.ndarray | None) -> list | None:
    return None if array is None else [float(v) for v in array]


def loop_on_rig(rig, **loop_options) -> ServoLoop:
    """The servo loop over a simulated rig, configured from its scenario (camera rate, the
    tracker's seed); ``loop_options`` override LoopConfig fields."""
    world = rig.world
    config = LoopConfig(
        tracker=TrackerConfig(seed=world.scenario.seed),
        camera_fps=world.scenario.camera.fps,
        **loop_options,
    )
    return ServoLoop(
        rig.kinematics,
        rig.arm,
        rig.camera,
        rig.clock,
        world.intrinsics,
        detector_config_for(world),
        config,
    )


def job_for(world: SimWorld, options: RunOptions) -> JobSpec:
    """The job a scenario asks for: its target near the expected image point, its inspection
    normal and distance, the apple's diameter as the planner knows it."""
    target = world.target
    model = None
    if options.from_model:
        model = AppleModel(
            target.center_m,
            target.radius_m,
            target.center_m + target.radius_m * np.asarray(world.inspection_direction),
        )
    uv = world.scenario.target.start_image_uv_px
    return JobSpec(
        job_id=f"{world.scenario.name}-{world.scenario.seed}",
        inspection_distance_m=world.inspection_distance_m,
        apple_diameter_m=2 * target.radius_m,
        target_point_px=None if uv is None or model is not None else tuple(uv),
        apple_model=model,
        view_distance_m=world.scenario.target.start_distance_m,
        inspection_normal_base=np.asarray(world.inspection_direction),
        timeout_s=options.duration_s or world.scenario.duration_s,
    )


def run_servo(
    world: SimWorld,
    kinematics: MicoKinematics,
    options: RunOptions | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> ServoRun:
    """Run one servo job on the scenario's simulated rig and score it."""
    options = options or RunOptions()
    clock = ManualClock()
    rig = build_rig(world, kinematics, clock)
    loop = loop_on_rig(
        rig,
        controller=options.controller,
        command_space=options.command_space,
    )
    scorer = _Scorer(world, rig, loop)
    loop.on_tick, loop.on_frame = scorer.on_tick, scorer.on_frame
    duration = options.duration_s or world.scenario.duration_s
    spec = job_for(world, options)
    loop.submit(StartJob(spec))
    started = time.perf_counter()
    converged_at = None
    while clock.now() < duration:
        snapshot = loop.step(CONTROL_PERIOD_S)
        if progress is not None and snapshot.seq % 10 == 0:
            progress(clock.now(), duration)
        if snapshot.state is EngineState.CONVERGED and converged_at is None:
            converged_at = clock.now()
            scorer.keep_last("converged")
        if snapshot.state not in ACTIVE_STATES:
            break
        if converged_at is not None and clock.now() - converged_at >= options.hold_s:
            break
    scorer.keep_last("final")
    wall = time.perf_counter() - started
    summary = _summarise(world, loop, scorer, spec, converged_at, wall, options)
    return ServoRun(summary, scorer.series, scorer.key_frames)


def _longest_true_run_s(flags: list[bool]) -> float:
    longest = current = 0
    for flag in flags:
        current = current + 1 if flag else 0
        longest = max(longest, current)
    return longest * CONTROL_PERIOD_S


def _summarise(world, loop, scorer, spec, converged_at, wall, options) -> dict:
    s = scorer.series
    final_error = next((e for e in reversed(s["error_norm"]) if e is not None), None)
    identities = [i for i in scorer.identities if i is not None]
    switches = sum(1 for a, b in itertools.pairwise(identities) if a != b)
    # the second half of the hold: the settled behaviour (wind oscillation), not the transient
    hold = [
        p
        for p, t in zip(s["position_error_mm"], s["t_s"], strict=True)
        if converged_at is not None and t >= converged_at + options.hold_s / 2
    ]
    return {
        "scenario": world.scenario.name,
        "seed": world.scenario.seed,
        "law": "fixed" if options.controller.fixed_gain is not None else "adaptive",
        "secondary_task": options.controller.secondary_task,
        "converged": converged_at is not None,
        "state": loop.state.value,
        "reason": loop.reason,
        "time_to_converge_s": None if converged_at is None else converged_at,
        "final_error": final_error,
        "final_position_error_mm": s["position_error_mm"][-1] if s["t_s"] else None,
        "final_view_angle_deg": s["view_angle_deg"][-1] if s["t_s"] else None,
        "hold_position_rms_mm": float(np.sqrt(np.mean(np.square(hold)))) if hold else None,
        "hold_oscillation_mm": float(np.ptp(hold) / 2) if hold else None,
        "selected_correct_target": scorer.selected_identity == world.target_id,
        "identity_switches": switches,
        "track_losses": scorer.track_losses,
        "frames": scorer.frames,
        "max_linear_speed_m_s": max(s["tool_linear_m_s"], default=0.0),
        "max_angular_speed_rad_s": max(s["tool_angular_rad_s"], default=0.0),
        "max_deadband_stall_s": _longest_true_run_s(s["in_deadband"]),
        "straight_line_s": _straight_line_time(world, loop),
        "sim_time_s": s["t_s"][-1] if s["t_s"] else 0.0,
        "wall_time_s": wall,
    }


def _straight_line_time(world: SimWorld, loop: ServoLoop) -> float:
    """Time (s) the straight line from the start position to the goal takes at the arm's
    linear speed limit: the yardstick for the time to converge."""
    start = loop.kinematics.camera_pose(world.start_joints_rad)[:3, 3]
    goal = world.target.center_m + world.inspection_distance_m * np.asarray(
        world.inspection_direction
    )
    return float(np.linalg.norm(goal - start) / loop.config.controller.max_linear_m_s)


def save_record(run: ServoRun, directory: Path) -> None:
    """Write summary.json, series.json and the key frames (PNG + their ellipses) to directory."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "summary.json").write_text(json.dumps(run.summary, indent=2))
    (directory / "series.json").write_text(
        json.dumps({"format": SERIES_FORMAT, "series": run.series})
    )
    frames = []
    for key in run.key_frames:
        name = f"frame_{key.label}.png"
        cv2.imwrite(str(directory / name), key.image_bgr)
        frames.append(
            {
                "label": key.label,
                "t_s": key.t_s,
                "file": name,
                "observed_px": _listed(key.observed_px),
                "desired_px": _listed(key.desired_px),
            }
        )
    (directory / "frames.json").write_text(json.dumps(frames, indent=2))
