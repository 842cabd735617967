"""Headless runs of the detector and tracker alone along a scripted camera approach, scored
against the simulator's ground truth (``orchard-servo track`` and the tracker benchmarks).

The camera follows a scripted path (no controller): from the scenario's start pose to its
inspection pose in ``approach_s`` seconds (smooth in and out), then holds for ``hold_s``. Each
frame's tracked ellipse is matched to the true ellipses to tell which apple it really is.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from server.clock import ManualClock
from server.engine.detector import DetectorConfig, detect_candidates, plain_hough_baseline
from server.engine.features import Ellipse
from server.engine.kinematics import MicoKinematics
from server.engine.spatial import interpolate_pose, look_at_rotation, make_transform
from server.engine.tracker import AppleTracker, TrackerConfig, TrackerState
from server.hardware.sim_camera import SimulatedXtion
from server.scenario import SimWorld

MIN_WORKING_DISTANCE_M = 0.1
MAX_WORKING_DISTANCE_M = 1.0


@dataclass(frozen=True)
class ApproachScript:
    """How the camera moves: start pose to inspection pose in approach_s, then hold (s)."""

    approach_s: float = 4.0
    hold_s: float = 1.0

    @property
    def duration_s(self) -> float:
        """Length of the whole run (s)."""
        return self.approach_s + self.hold_s


@dataclass
class TrackingRun:
    """Per-frame records and the summary of one run."""

    summary: dict
    series: dict[str, list] = field(default_factory=dict)


def inspection_pose(world: SimWorld, T_start: np.ndarray) -> np.ndarray:
    """T_base_cam at the inspection view: on the inspection normal through the apple's centre,
    ``inspection_distance_m`` away, looking at the centre, with the start pose's image up."""
    centre = world.target.center_m
    position = centre + world.inspection_direction * world.inspection_distance_m
    up_hint = -T_start[:3, 1]
    return make_transform(look_at_rotation(centre - position, up_hint), position)


def scripted_path(
    T_start: np.ndarray, T_end: np.ndarray, script: ApproachScript
) -> Callable[[float], np.ndarray]:
    """T_base_cam(t): cosine-eased interpolation from T_start to T_end, then hold."""

    def pose(t_s: float) -> np.ndarray:
        s = min(1.0, max(0.0, t_s / script.approach_s))
        eased = 0.5 - 0.5 * np.cos(np.pi * s)
        return interpolate_pose(T_start, T_end, eased)

    return pose


def identify(ellipse: Ellipse, truth) -> int | None:
    """The true apple a tracked ellipse is on (centre within half its true radius), or None."""
    best, best_distance = None, np.inf
    for apple in truth.apples:
        if apple.ellipse_px is None:
            continue
        distance = np.hypot(ellipse.xc - apple.ellipse_px.xc, ellipse.yc - apple.ellipse_px.yc)
        radius = np.sqrt(apple.ellipse_px.semi_major * apple.ellipse_px.semi_minor)
        if distance < 0.5 * radius and distance < best_distance:
            best, best_distance = apple.apple_id, distance
    return best


def _mean_radius(ellipse: Ellipse) -> float:
    return float(np.sqrt(ellipse.semi_major * ellipse.semi_minor))


def detector_config_for(world: SimWorld) -> DetectorConfig:
    """Radius range of apples between the camera's working distances."""
    return DetectorConfig.for_camera(
        world.intrinsics.fx_px,
        MIN_WORKING_DISTANCE_M,
        MAX_WORKING_DISTANCE_M,
        apple_radius_m=world.target.radius_m,
    )


def _camera(world: SimWorld, kinematics: MicoKinematics, script: ApproachScript):
    kin = kinematics.clone()
    kin.T_ee_cam = world.T_ee_cam
    T_start = kin.camera_pose(world.start_joints_rad)
    path = scripted_path(T_start, inspection_pose(world, T_start), script)
    clock = ManualClock()
    camera = SimulatedXtion(
        world.scene,
        clock,
        path,
        intrinsics=world.intrinsics,
        fps=world.scenario.camera.fps,
        seed=world.scenario.seed,
    )
    return camera, clock, T_start


def _frames(world, kinematics, script, progress):
    """Yield the scripted run's frames in order (rendering is not timed)."""
    camera, clock, _ = _camera(world, kinematics, script)
    n_frames = round(script.duration_s * camera.fps)
    for index in range(n_frames):
        clock.set(index / camera.fps)
        frame = camera.read()
        if progress is not None:
            progress(index + 1, n_frames)
        if frame is not None:
            yield frame


def run_tracking(
    world: SimWorld,
    kinematics: MicoKinematics,
    script: ApproachScript | None = None,
    tracker_config: TrackerConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
    reference: Callable[[np.ndarray], object] | None = None,
) -> TrackingRun:
    """Run the paper's tracker along the script and score it against ground truth.

    ``reference``, if given, is a fixed workload timed on every frame right after the tracker:
    on a shared machine whose speed drifts, the tracker's time over the reference's, measured
    side by side, is the figure that does not drift.

    The detector runs once on the first frame before the timed cycles: the first call in a
    process pays OpenCV's and NumPy's one-off set-up (160 ms against 21 ms for the next on a
    bottom-up frame), which a live server pays at start, before any job."""
    script = script or ApproachScript()
    start_distance = world.scenario.target.start_distance_m
    expected_radius = world.intrinsics.fx_px * world.target.radius_m / start_distance
    tracker = AppleTracker(
        world.intrinsics,
        detector_config_for(world),
        expected_radius,
        tracker_config or TrackerConfig(seed=world.scenario.seed),
    )
    if world.scenario.target.start_image_uv_px is not None:
        tracker.restart(*world.scenario.target.start_image_uv_px)
    series: dict[str, list] = {key: [] for key in _SERIES_KEYS}
    for index, frame in enumerate(_frames(world, kinematics, script, progress)):
        if index == 0:
            detect_candidates(frame.image_bgr, tracker.detector_config)
        acquiring = tracker.state in ACQUIRING_STATES
        started = time.perf_counter()
        result = tracker.process(frame.image_bgr, frame.stamp_s)
        elapsed_ms = (time.perf_counter() - started) * 1e3
        _record(series, frame, result, elapsed_ms, world.target_id)
        series["cycle"].append("acquisition" if acquiring else "tracking")
        series["reference_ms"].append(_timed_ms(reference, frame.image_bgr))
    return TrackingRun(_summarise(series, world), series)


ACQUIRING_STATES = (TrackerState.SEARCHING, TrackerState.SELECTING)
"""States in which a cycle searches the whole image (the detector and the decision matrix): a
cycle is timed as an acquisition cycle when it starts in one of them, including the cycle
whose selection hands over to the first ROI fit."""

_SERIES_KEYS = (
    "t_s",
    "state",
    "cycle",
    "ms",
    "identity",
    "centre_err_px",
    "radius_err_pct",
    "true_visible_fraction",
    "cycles",
    "reference_ms",
)


def _timed_ms(workload: Callable[[np.ndarray], object] | None, image: np.ndarray) -> float:
    """Wall time (ms) of the workload on the image; NaN without a workload."""
    if workload is None:
        return float("nan")
    started = time.perf_counter()
    workload(image)
    return (time.perf_counter() - started) * 1e3


def _record(series, frame, result, elapsed_ms, target_id) -> None:
    truth = frame.truth.apple(target_id)
    identity = identify(result.ellipse_px, frame.truth) if result.tracked else None
    centre_err = radius_err = float("nan")
    if result.tracked and truth.ellipse_px is not None:
        centre_err = float(
            np.hypot(
                result.ellipse_px.xc - truth.ellipse_px.xc,
                result.ellipse_px.yc - truth.ellipse_px.yc,
            )
        )
        true_radius = _mean_radius(truth.ellipse_px)
        radius_err = 100.0 * abs(_mean_radius(result.ellipse_px) - true_radius) / true_radius
    series["t_s"].append(frame.stamp_s)
    series["state"].append(result.state.value)
    series["ms"].append(elapsed_ms)
    series["identity"].append(identity)
    series["centre_err_px"].append(centre_err)
    series["radius_err_pct"].append(radius_err)
    series["true_visible_fraction"].append(truth.visible_fraction)
    series["cycles"].append(result.cycles)


def _identity_switches(identities: list[int | None]) -> int:
    """Changes of the tracked apple between consecutive tracked frames."""
    tracked = [i for i in identities if i is not None]
    return sum(1 for a, b in itertools.pairwise(tracked) if a != b)


def _percentile(values: list[float], q: float) -> float | None:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.percentile(finite, q)) if finite else None


def _summarise(series: dict[str, list], world: SimWorld) -> dict:
    states = series["state"]
    tracked = [
        s == TrackerState.TRACKING.value and e is not None
        for s, e in zip(states, series["identity"], strict=True)
    ]
    first_tracked = next(
        (i for i, s in enumerate(states) if s == TrackerState.TRACKING.value), None
    )
    on_target = [i for i, identity in enumerate(series["identity"]) if identity == world.target_id]
    cycles = zip(series["ms"], series["cycle"], states, strict=True)
    tracking_ms, acquiring_ms = [], []
    for ms, cycle, state in cycles:
        if cycle == "acquisition":
            acquiring_ms.append(ms)
        elif state == TrackerState.TRACKING.value:
            tracking_ms.append(ms)
    wrong = sum(1 for identity in series["identity"] if identity not in (None, world.target_id))
    return {
        "scenario": world.scenario.name,
        "seed": world.scenario.seed,
        "frames": len(states),
        "frames_tracked": int(sum(tracked)),
        "frames_on_target": len(on_target),
        "frames_on_wrong_apple": wrong,
        "selected_correct_target": bool(
            first_tracked is not None and series["identity"][first_tracked] == world.target_id
        ),
        "identity_switches": _identity_switches(series["identity"]),
        "cycles_to_select": None if first_tracked is None else series["cycles"][first_tracked],
        "lost_frames": sum(1 for s in states if s == TrackerState.LOST.value),
        "centre_err_px_median": _percentile(series["centre_err_px"], 50),
        "radius_err_pct_median": _percentile(series["radius_err_pct"], 50),
        "ms_per_frame_p50": _percentile(tracking_ms, 50),
        "ms_per_frame_p99": _percentile(tracking_ms, 99),
        "acquisition_ms_p50": _percentile(acquiring_ms, 50),
        "reference_ms_p50": _percentile(series["reference_ms"], 50),
        "min_true_visible_fraction": float(np.min(series["true_visible_fraction"])),
    }


def run_baseline(
    world: SimWorld, kinematics: MicoKinematics, script: ApproachScript | None = None
) -> dict:
    """Per-frame plain HoughCircles, keeping the circle nearest to the last position (started
    on the true target): the baseline the tracker is compared with."""
    script = script or ApproachScript()
    detector = detector_config_for(world)
    last = None
    identities, errors = [], []
    for frame in _frames(world, kinematics, script, None):
        truth = frame.truth.apple(world.target_id)
        if last is None and truth.ellipse_px is not None:
            last = (truth.ellipse_px.xc, truth.ellipse_px.yc)
        circles = plain_hough_baseline(
            frame.image_bgr, detector.min_radius_px, detector.max_radius_px
        )
        if not circles or last is None:
            identities.append(None)
            errors.append(float("nan"))
            continue
        best = min(circles, key=lambda c: np.hypot(c.x_px - last[0], c.y_px - last[1]))
        last = (best.x_px, best.y_px)
        ellipse = Ellipse(best.x_px, best.y_px, best.r_px, best.r_px, 0.0)
        identities.append(identify(ellipse, frame.truth))
        errors.append(
            float(np.hypot(best.x_px - truth.ellipse_px.xc, best.y_px - truth.ellipse_px.yc))
            if identities[-1] == world.target_id
            else float("nan")
        )
    return {
        "frames": len(identities),
        "frames_on_target": sum(1 for i in identities if i == world.target_id),
        "identity_switches": _identity_switches(identities),
        "centre_err_px_median": _percentile(errors, 50),
    }
