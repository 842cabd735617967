"""The simulated Xtion: frame timing on a manual clock, determinism, attached ground truth, and a
cross-check of the renderer's labels against the analytic visibility (two independent methods)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from server.clock import ManualClock
from server.engine.camera import CameraIntrinsics, XTION_640x480
from server.engine.spatial import look_at_rotation, make_transform
from server.hardware.orchard.dynamics import OrchardDynamics
from server.hardware.orchard.populate import distractor_apples, grow_foliage, place_occluder
from server.hardware.orchard.render import OrchardRenderer
from server.hardware.orchard.scene import AppleSpec, SceneSpec, WindSpec, rest_state
from server.hardware.orchard.truth import compute_truth, limb_points_cam
from server.hardware.sim_camera import SimulatedXtion

SMALL = CameraIntrinsics(160, 120, 142.6, 142.6, 79.5, 59.5)
"""A quarter-size Xtion for the timing tests, where image content does not matter."""
TARGET = AppleSpec(0, np.array([0.55, 0.0, 0.4]), 0.04)
CAMERA_POSITION = np.array([0.25, 0.04, 0.42])


def looking_at(target_m: np.ndarray, position_m: np.ndarray) -> np.ndarray:
    rotation = look_at_rotation(target_m - position_m, np.array([0.0, 0.0, 1.0]))
    return make_transform(rotation, position_m)


START_POSE = looking_at(TARGET.center_m, CAMERA_POSITION)


@pytest.fixture(scope="module")
def orchard() -> SceneSpec:
    """A windy orchard around the target: neighbours, foliage kept off the target, and a leaf
    hiding about 35 % of the target's outline from the start pose."""
    apples = (
        TARGET,
        *distractor_apples(TARGET, 4, seed=21, first_id=1, clear_view_from=CAMERA_POSITION),
    )
    leaves, branches = grow_foliage(
        apples, 40, 2, seed=22, clear_view_from=CAMERA_POSITION, clear_target_id=0
    )
    scene = SceneSpec(
        apples=apples,
        leaves=leaves,
        branches=branches,
        wind=WindSpec(mean_speed_kmh=12.0, gust_speed_kmh=20.0, seed=23),
    )
    occluder = place_occluder(
        scene, 0, START_POSE, XTION_640x480, 0.35, seed=24, leaf_id=len(leaves)
    )
    return dataclasses.replace(scene, leaves=(*leaves, occluder))


def drifting_pose(t_s: float) -> np.ndarray:
    """The camera creeping towards the apple, as during a servo run."""
    return looking_at(TARGET.center_m, CAMERA_POSITION + np.array([0.02, 0.0, 0.0]) * t_s)


def test_frames_come_at_multiples_of_the_frame_period_and_skipped_ones_count_as_drops(orchard):
    clock = ManualClock()
    camera = SimulatedXtion(orchard, clock, drifting_pose, intrinsics=SMALL, fps=30.0)
    first = camera.read()
    assert (first.seq, first.stamp_s) == (0, 0.0)
    assert first.image_bgr.shape == (120, 160, 3) and first.image_bgr.dtype == np.uint8
    assert camera.read() is None
    clock.advance(0.02)
    assert camera.read() is None
    clock.advance(0.0134)
    second = camera.read()
    assert (second.seq, second.stamp_s) == (1, pytest.approx(1 / 30))
    clock.advance(0.25)
    late = camera.read()
    assert late.seq == 8 and late.stamp_s == pytest.approx(8 / 30)
    assert (camera.frames_produced, camera.frames_dropped) == (3, 6)
    for _ in range(30):
        clock.advance(1.0 / 30.0)
    assert camera.read().seq == 38 and camera.read() is None
    assert (camera.frames_produced, camera.frames_dropped) == (4, 35)
    assert camera.fps == 30.0 and camera.intrinsics == SMALL


def test_a_camera_started_late_numbers_its_frames_from_its_start(orchard):
    clock = ManualClock(start_s=2.01)
    camera = SimulatedXtion(orchard, clock, drifting_pose, intrinsics=SMALL, fps=15.0)
    assert camera.read() is None
    clock.set(31 / 15)
    frame = camera.read()
    assert (frame.seq, frame.stamp_s, camera.frames_dropped) == (0, pytest.approx(31 / 15), 0)


def run_stream(scene: SceneSpec, seed: int, read_times_s) -> list:
    clock = ManualClock()
    camera = SimulatedXtion(scene, clock, drifting_pose, intrinsics=SMALL, seed=seed)
    frames = []
    for t_s in read_times_s:
        clock.set(t_s)
        frames.append(camera.read())
    return frames


def test_same_scene_seed_and_poses_give_bit_identical_frames(orchard):
    times = [0.0, 0.04, 0.1, 0.5, 0.54, 1.3]
    first, second = run_stream(orchard, 5, times), run_stream(orchard, 5, times)
    for a, b in zip(first, second, strict=True):
        assert (a.seq, a.stamp_s) == (b.seq, b.stamp_s)
        np.testing.assert_array_equal(a.image_bgr, b.image_bgr)
    other_seed = run_stream(orchard, 6, times)
    assert not np.array_equal(first[-1].image_bgr, other_seed[-1].image_bgr)
    assert not np.array_equal(first[0].image_bgr, first[-1].image_bgr)


def test_the_attached_truth_is_the_analytic_truth_at_the_capture_time_and_pose(orchard):
    clock = ManualClock()
    camera = SimulatedXtion(orchard, clock, drifting_pose, intrinsics=SMALL)
    clock.set(1.25)
    frame = camera.read()
    expected = compute_truth(
        orchard,
        OrchardDynamics(orchard).state_at(frame.stamp_s),
        drifting_pose(frame.stamp_s),
        SMALL,
    )
    assert frame.truth.t_s == frame.stamp_s == pytest.approx(1.25 - 1.25 % (1 / 30))
    np.testing.assert_array_equal(frame.truth.T_base_cam, expected.T_base_cam)
    assert frame.truth.wind_speed_kmh == expected.wind_speed_kmh > 0.0
    for got, want in zip(frame.truth.apples, expected.apples, strict=True):
        assert got.apple_id == want.apple_id
        assert got.visible_fraction == want.visible_fraction
        np.testing.assert_array_equal(got.features, want.features)
    at_rest = compute_truth(orchard, rest_state(orchard), drifting_pose(frame.stamp_s), SMALL)
    assert not np.array_equal(frame.truth.apple(0).features, at_rest.apple(0).features)


def test_snapshots_are_pure_and_leave_the_stream_alone(orchard):
    clock = ManualClock()
    camera = SimulatedXtion(orchard, clock, drifting_pose, intrinsics=SMALL)
    camera.read()
    snapshot = camera.render_at(0.7, START_POSE)
    assert snapshot.seq == -1 and snapshot.stamp_s == 0.7
    again = SimulatedXtion(orchard, ManualClock(), drifting_pose, intrinsics=SMALL)
    np.testing.assert_array_equal(again.render_at(0.7, START_POSE).image_bgr, snapshot.image_bgr)
    assert camera.frames_produced == 1 and camera.frames_dropped == 0
    clock.advance(1 / 30)
    assert camera.read().seq == 1


def label_visible_fraction(labels: np.ndarray, apple, index: int, intrinsics) -> float:
    """Share of the apple's limb samples whose pixel, 1.5 px inside the ellipse, carries the
    apple's label (samples that fall outside the image count as hidden)."""
    uv = intrinsics.project(limb_points_cam(apple.center_cam_m, apple.radius_m, 180))
    inward = np.array([apple.ellipse_px.xc, apple.ellipse_px.yc]) - uv
    pixel = np.rint(uv + 1.5 * inward / np.linalg.norm(inward, axis=1, keepdims=True)).astype(int)
    inside = (
        (pixel[:, 0] >= 0)
        & (pixel[:, 0] < intrinsics.width_px)
        & (pixel[:, 1] >= 0)
        & (pixel[:, 1] < intrinsics.height_px)
    )
    shown = np.zeros(len(pixel), dtype=bool)
    shown[inside] = labels[pixel[inside, 1], pixel[inside, 0]] == index
    return float(shown.mean())


def test_rendered_labels_agree_with_the_analytic_visible_fraction(orchard):
    """Independent methods: the painter's-algorithm rasteriser versus ray geometry."""
    state = OrchardDynamics(orchard).state_at(0.8)
    labels = OrchardRenderer(orchard, XTION_640x480).render(state, START_POSE).labels
    truth = compute_truth(orchard, state, START_POSE, XTION_640x480)
    checked = 0
    for index, apple in enumerate(truth.apples):
        if not apple.in_view or apple.ellipse_px.semi_minor < 8.0:
            continue
        measured = label_visible_fraction(labels, apple, index, XTION_640x480)
        assert measured == pytest.approx(apple.visible_fraction, abs=0.08), f"apple {index}"
        checked += 1
    assert 0.5 < truth.apple(0).visible_fraction < 0.8, "the target must be partly hidden"
    assert checked >= 3
