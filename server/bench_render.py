"""Benchmark of the simulated camera's image pipeline: orchard renderer plus sensor model.

The target is 60 frames/s at 640x480 on one core for 10 apples and 50 leaves, so OpenCV is pinned
to one thread while timing. The world moves a little every frame (apples and leaves are displaced
by up to 3 mm and turned by up to 30 mrad) so that nothing can be cached between frames.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.progress import Progress

from server.engine.camera import CameraIntrinsics, XTION_640x480
from server.engine.spatial import look_at_rotation, make_transform, rotation_from_axis_angle
from server.hardware.orchard.render import OrchardRenderer
from server.hardware.orchard.scene import (
    AppleSpec,
    BranchSpec,
    DiseaseSpec,
    LeafSpec,
    SceneSpec,
    WorldState,
    rest_state,
)
from server.hardware.orchard.sensor import SensorModel

FRAME_PERIOD_S = 1.0 / 30.0
JITTER_M = 0.003
JITTER_RAD = 0.03
BENCH_CAMERA_M = np.array([0.25, 0.0, 0.45])


def run_render_benchmark(
    scene: SceneSpec,
    T_base_cam: np.ndarray,
    intrinsics: CameraIntrinsics,
    n_frames: int = 300,
    warmup: int = 10,
    progress: bool = True,
) -> dict:
    """Time renderer + sensor per frame on one thread; returns rates, percentiles, machine info.

    States are built before timing starts; each timed frame is one ``render`` and one ``apply``.
    """
    previous_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        renderer = OrchardRenderer(scene, intrinsics)
        sensor = SensorModel(scene.noise, (intrinsics.height_px, intrinsics.width_px), scene.seed)
        states = [jittered_state(scene, k) for k in range(warmup + n_frames)]
        for state in states[:warmup]:
            sensor.apply(renderer.render(state, T_base_cam).radiance, state.t_s)
        durations_s = _timed_frames(renderer, sensor, states[warmup:], T_base_cam, progress)
    finally:
        cv2.setNumThreads(previous_threads)
    durations_ms = np.array(durations_s) * 1e3
    return {
        "fps": float(len(durations_s) / max(sum(durations_s), 1e-12)),
        "ms_per_frame_mean": float(durations_ms.mean()),
        "ms_per_frame_p50": float(np.percentile(durations_ms, 50)),
        "ms_per_frame_p99": float(np.percentile(durations_ms, 99)),
        "ms_per_frame_max": float(durations_ms.max()),
        "n_frames": len(durations_s),
        "n_apples": len(scene.apples),
        "n_leaves": len(scene.leaves),
        "n_branches": len(scene.branches),
        "width": intrinsics.width_px,
        "height": intrinsics.height_px,
        "threads": 1,
        "machine": machine_info(),
    }


def _timed_frames(
    renderer: OrchardRenderer,
    sensor: SensorModel,
    states: list[WorldState],
    T_base_cam: np.ndarray,
    progress: bool,
) -> list[float]:
    """Per-frame wall time (s) of render + sensor; progress goes to stderr, outside the timing."""
    durations_s = []
    console = Console(stderr=True)
    with Progress(console=console, disable=not progress, auto_refresh=False) as bar:
        task = bar.add_task("render + sensor", total=len(states))
        for state in states:
            start = time.perf_counter()
            sensor.apply(renderer.render(state, T_base_cam).radiance, state.t_s)
            durations_s.append(time.perf_counter() - start)
            bar.advance(task)
            if len(durations_s) % 10 == 0:
                bar.refresh()
    return durations_s


def machine_info() -> dict:
    """Platform, CPU model (from /proc/cpuinfo when there is one) and library versions."""
    return {
        "platform": platform.platform(),
        "cpu_model": _cpu_model(),
        "cpu_count": _cpu_count(),
        "python_version": platform.python_version(),
        "numpy_version": np.__version__,
        "opencv_version": cv2.__version__,
    }


def _cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what the platform reports."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def _cpu_count() -> int:
    """CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def jittered_state(scene: SceneSpec, frame: int) -> WorldState:
    """The rest state with every apple and leaf displaced by up to JITTER_M (m) and turned by up
    to JITTER_RAD (rad), differently every frame."""
    rng = np.random.default_rng([scene.seed, frame])
    rest = rest_state(scene, t_s=frame * FRAME_PERIOD_S)

    def turns(count: int) -> np.ndarray:
        axes = rng.normal(size=(count, 3))
        angles = rng.uniform(-JITTER_RAD, JITTER_RAD, count)
        return np.array([rotation_from_axis_angle(a, t) for a, t in zip(axes, angles, strict=True)])

    n_apples, n_leaves = len(scene.apples), len(scene.leaves)
    return WorldState(
        t_s=rest.t_s,
        apple_centers_m=rest.apple_centers_m + rng.uniform(-JITTER_M, JITTER_M, (n_apples, 3)),
        apple_rotations=turns(n_apples).reshape(n_apples, 3, 3),
        leaf_centers_m=rest.leaf_centers_m + rng.uniform(-JITTER_M, JITTER_M, (n_leaves, 3)),
        leaf_rotations=turns(n_leaves).reshape(n_leaves, 3, 3),
    )


def bench_camera_pose() -> np.ndarray:
    """T_base_cam of the benchmark camera: 0.45 m up, looking along the base's +X at the tree."""
    return make_transform(
        look_at_rotation(np.array([1.0, 0, 0]), np.array([0, 0, 1.0])), BENCH_CAMERA_M
    )


def build_benchmark_scene(seed: int = 0, n_apples: int = 10, n_leaves: int = 50) -> SceneSpec:
    """A hand-made tree in front of :func:`bench_camera_pose`: apples 0.2-1 m from the camera.

    Apples hang on twigs off three boughs that cross the view; two leaves in three sprout from
    the fruit twigs, the rest from the boughs. Deterministic for a seed.
    """
    rng = np.random.default_rng(seed)
    boughs = _boughs()
    apples, twigs = [], []
    distances = np.linspace(0.25, 0.95, n_apples)
    varieties = ("red", "bicolour", "red", "yellow", "bicolour")
    for i, distance in enumerate(distances):
        spread = 0.65 * distance
        centre = BENCH_CAMERA_M + np.array(
            [distance, rng.uniform(-0.5, 0.5) * spread, rng.uniform(-0.45, 0.35) * spread]
        )
        stem_dir = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 1.0])
        stem_dir /= np.linalg.norm(stem_dir)
        apple = AppleSpec(
            apple_id=i,
            center_m=centre,
            radius_m=float(rng.uniform(0.035, 0.045)),
            variety=varieties[i % len(varieties)],
            stem_dir=stem_dir,
            texture_seed=seed * 100 + i,
            disease=DiseaseSpec() if i == 2 else None,
        )
        apples.append(apple)
        twig_end = apple.pivot_m + np.array(
            [rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), 0.07]
        )
        twigs.append(BranchSpec(start_m=apple.pivot_m, end_m=twig_end, radius_m=0.004))
    branches = (*boughs, *twigs)
    hosts = [twigs[j % len(twigs)] if j % 3 else boughs[j % len(boughs)] for j in range(n_leaves)]
    leaves = [_leaf_on(host, j, rng) for j, host in enumerate(hosts)]
    return SceneSpec(apples=tuple(apples), leaves=tuple(leaves), branches=branches, seed=seed)


def _boughs() -> tuple[BranchSpec, ...]:
    """Three boughs crossing the view at 0.35, 0.6 and 0.9 m from the camera."""
    ends = (
        ((0.60, -0.45, 0.62), (0.58, 0.40, 0.55)),
        ((0.85, 0.55, 0.70), (0.85, -0.50, 0.52)),
        ((1.15, -0.80, 0.25), (1.15, 0.75, 0.80)),
    )
    return tuple(
        BranchSpec(start_m=np.array(a), end_m=np.array(b), radius_m=0.018) for a, b in ends
    )


def _leaf_on(branch: BranchSpec, index: int, rng: np.random.Generator) -> LeafSpec:
    """A leaf sprouting from a random point of a branch, blade pointing outwards, facing up-ish."""
    pivot = branch.start_m + rng.uniform(0.05, 0.95) * (branch.end_m - branch.start_m)
    axis = rng.normal(size=3)
    axis[2] = abs(axis[2]) * 0.3 - 0.2
    axis /= np.linalg.norm(axis)
    normal = np.array([0.0, 0.0, 1.0]) + rng.normal(scale=0.6, size=3)
    normal -= (normal @ axis) * axis
    normal /= np.linalg.norm(normal)
    length = float(rng.uniform(0.07, 0.1))
    return LeafSpec(
        leaf_id=index,
        pivot_m=pivot,
        center_m=pivot + axis * (0.012 + 0.5 * length),
        normal=normal,
        axis=axis,
        length_m=length,
        width_m=0.5 * length,
        texture_seed=index,
    )


if __name__ == "__main__":
    frames = int(sys.argv[1]) if len(sys.argv) > 1 else 300
    result = run_render_benchmark(
        build_benchmark_scene(), bench_camera_pose(), XTION_640x480, frames
    )
    print(json.dumps(result, indent=2))
