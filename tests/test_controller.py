"""The control law on a free-flying camera around a sphere (exact kinematics, an independent
oracle for where the camera must end), and its pieces against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.engine.controller import (
    AdaptiveGain,
    ControllerConfig,
    ConvergenceMonitor,
    InteractionChoice,
    camera_to_tool_twist_map,
    camera_twist_to_tool_twist,
    compute_control,
    lift_above_deadband,
    saturate_twist,
)
from server.engine.features import project_sphere
from server.engine.spatial import (
    exp_twist,
    invert_transform,
    look_at_rotation,
    make_transform,
    rotation_from_axis_angle,
    transform_points,
)

APPLE_CENTER = np.array([0.0, 0.5, 0.4])
RADIUS = 0.038
NORMAL = np.array([0.0, -1.0, 0.0])


def _start_pose(offset=(0.06, 0.0, -0.05), distance=0.5):
    position = APPLE_CENTER + NORMAL * distance + np.array(offset)
    looking = look_at_rotation(APPLE_CENTER + np.array([0.03, 0, 0.02]) - position, [0, 0, 1])
    return make_transform(looking, position)


def _deadband(twist, config):
    out = np.array(twist)
    if np.linalg.norm(out[:3]) < config.linear_deadband_m_s:
        out[:3] = 0.0
    if np.linalg.norm(out[3:]) < config.angular_deadband_rad_s:
        out[3:] = 0.0
    return out


def _servo(config, T_base_cam, seconds=8.0, dt=1 / 30, use_normal=True):
    """Integrate the camera under the law, with the arm's deadband; returns the final pose and
    the error history."""
    errors = []
    for _ in range(round(seconds / dt)):
        center_cam = transform_points(invert_transform(T_base_cam), APPLE_CENTER)
        normal_cam = T_base_cam[:3, :3].T @ NORMAL if use_normal else None
        out = compute_control(project_sphere(center_cam, RADIUS), config, normal_cam)
        errors.append(out.error_norm)
        T_base_cam = T_base_cam @ exp_twist(_deadband(out.v_cam, config), dt)
    return T_base_cam, errors


def _goal_position(config):
    return APPLE_CENTER + NORMAL * config.inspection_distance_m


@pytest.mark.parametrize("choice", list(InteractionChoice))
def test_converges_onto_the_inspection_pose_with_the_secondary_task(choice):
    config = ControllerConfig(apple_diameter_m=2 * RADIUS, interaction=choice)
    T, errors = _servo(config, _start_pose())
    assert errors[-1] < config.convergence_threshold
    position_error = np.linalg.norm(T[:3, 3] - _goal_position(config))
    assert position_error < 0.005
    view_angle = math.degrees(math.acos(np.clip(T[:3, 2] @ -NORMAL, -1, 1)))
    assert view_angle < 2.0


def test_without_the_secondary_task_the_image_converges_but_the_side_is_not_controlled():
    config = ControllerConfig(apple_diameter_m=2 * RADIUS, secondary_task=False)
    start = _start_pose(offset=(0.2, 0.0, -0.05))
    T, errors = _servo(config, start, use_normal=False)
    assert errors[-1] < config.convergence_threshold
    distance = np.linalg.norm(T[:3, 3] - APPLE_CENTER)
    assert distance == pytest.approx(config.inspection_distance_m, abs=0.01)
    with_task, _ = _servo(ControllerConfig(apple_diameter_m=2 * RADIUS), start)
    off_normal = np.linalg.norm(T[:3, 3] - _goal_position(config))
    on_normal = np.linalg.norm(with_task[:3, 3] - _goal_position(config))
    assert on_normal < 0.005 < off_normal


def test_fixed_gain_stalls_in_the_deadband_and_the_adaptive_law_does_not():
    fixed = ControllerConfig(apple_diameter_m=2 * RADIUS, fixed_gain=0.5)
    _, fixed_errors = _servo(fixed, _start_pose(), seconds=12.0)
    adaptive = ControllerConfig(apple_diameter_m=2 * RADIUS)
    _, adaptive_errors = _servo(adaptive, _start_pose(), seconds=12.0)
    assert fixed_errors[-1] > fixed.convergence_threshold
    assert fixed_errors[-1] == pytest.approx(fixed_errors[-30], rel=1e-9)  # stalled, not slow
    assert adaptive_errors[-1] < adaptive.convergence_threshold


def test_adaptive_gain_shape():
    gain = AdaptiveGain(4.0, 0.4, 30.0)
    assert gain(0.0) == pytest.approx(4.0)
    assert gain(1e3) == pytest.approx(0.4)
    h = 1e-7
    assert (gain(h) - gain(0.0)) / h == pytest.approx(-30.0, rel=1e-4)
    with pytest.raises(ValueError):
        AdaptiveGain(0.3, 0.4, 30.0)


def test_saturation_keeps_direction():
    twist = np.array([0.3, 0.4, 0.0, 0.0, 0.0, 3.0])
    out = saturate_twist(twist, 0.2, 1.0)
    assert np.linalg.norm(out[:3]) <= 0.2 + 1e-12
    assert np.linalg.norm(out[3:]) <= 1.0 + 1e-12
    np.testing.assert_allclose(out / np.linalg.norm(out), twist / np.linalg.norm(twist))
    assert np.linalg.norm(out[3:]) == pytest.approx(1.0)


def test_lift_only_while_there_is_distance_to_go():
    config = ControllerConfig()
    small = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    lifted, did = lift_above_deadband(small, np.array([0.01, 0, 0, 0, 0, 0]), config)
    assert did and lifted[0] == pytest.approx(1.25 * 0.025)
    kept, did = lift_above_deadband(small, np.array([0.001, 0, 0, 0, 0, 0]), config)
    assert not did and kept[0] == 0.01


def test_camera_twist_to_tool_twist_matches_rigid_motion():
    rng = np.random.default_rng(5)
    T_ee_cam = make_transform(rotation_from_axis_angle([1, 2, 3], 0.4), [-0.07, 0.01, -0.02])
    T_base_ee = make_transform(rotation_from_axis_angle([0, 1, 1], 1.1), [0.2, -0.3, 0.4])
    v_cam = rng.normal(size=6)
    h = 1e-6
    moved_cam = T_base_ee @ T_ee_cam @ exp_twist(v_cam, h)
    moved_ee = moved_cam @ invert_transform(T_ee_cam)
    v_base = camera_twist_to_tool_twist(v_cam, T_base_ee, T_ee_cam)
    np.testing.assert_allclose((moved_ee[:3, 3] - T_base_ee[:3, 3]) / h, v_base[:3], atol=1e-5)
    dR = moved_ee[:3, :3] @ T_base_ee[:3, :3].T
    omega = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * h)
    np.testing.assert_allclose(omega, v_base[3:], atol=1e-5)


def test_convergence_needs_the_settling_time():
    monitor = ConvergenceMonitor(1e-4, 0.3)
    assert not monitor.update(5e-5, 0.0)
    assert not monitor.update(5e-5, 0.2)
    assert not monitor.update(2e-4, 0.25)
    assert not monitor.update(5e-5, 0.3)
    assert monitor.update(5e-5, 0.61)


def test_convergence_also_needs_the_depth():
    """A centred apple 15 cm short of the inspection distance meets the paper's 1e-4 (the
    projection is the oracle); with the depth tolerance it does not count as converged, at the
    inspection distance it does."""
    config = ControllerConfig()
    radius = config.apple_diameter_m / 2
    short = compute_control(project_sphere(np.array([0.0, 0.0, 0.35]), radius), config)
    at_goal = compute_control(project_sphere(np.array([0.0, 0.0, 0.2]), radius), config)
    assert short.error_norm < config.convergence_threshold
    assert short.depth_error_m == pytest.approx(0.15, abs=1e-9)
    assert abs(at_goal.depth_error_m) < 1e-9
    paper = ConvergenceMonitor(config.convergence_threshold, 0.3)
    with_depth = ConvergenceMonitor(
        config.convergence_threshold, 0.3, config.convergence_depth_tolerance_m
    )
    for t in (0.0, 0.4):
        assert paper.update(short.error_norm, t, short.depth_error_m) is (t == 0.4)
        assert not with_depth.update(short.error_norm, t, short.depth_error_m)
    assert not with_depth.update(at_goal.error_norm, 0.5, at_goal.depth_error_m)
    assert with_depth.update(at_goal.error_norm, 0.8, at_goal.depth_error_m)


def test_bad_features_are_an_error():
    with pytest.raises(ValueError):
        compute_control(np.array([0.0, 0.0, np.nan, 0.0, 0.01]), ControllerConfig())
    with pytest.raises(ValueError):
        compute_control(np.zeros(4), ControllerConfig())


def test_ellipse_noise_does_not_become_large_velocities():
    """A measured ellipse is never exactly a sphere's image: noise in the moments must not be
    amplified by the tiny extra singular values it creates (the law keeps the sphere's rank)."""
    config = ControllerConfig(apple_diameter_m=2 * RADIUS)
    clean = project_sphere(np.array([0.017, -0.004, 0.5]), RADIUS)
    rng = np.random.default_rng(11)
    reference = compute_control(clean, config).v_cam_unscaled
    for _ in range(20):
        noisy = clean + np.concatenate([[0.0, 0.0], rng.normal(scale=2e-5, size=3)])
        unscaled = compute_control(noisy, config).v_cam_unscaled
        assert np.linalg.norm(unscaled[:3] - reference[:3]) < 0.05
        assert np.linalg.norm(unscaled[3:] - reference[3:]) < 0.1


def test_deadband_and_limits_apply_to_the_tool_twist_not_the_camera_twist():
    """The camera sits off the tool point: a camera twist that passes the deadband can reach
    the arm below it (and one within the limits above them); the law judges the tool twist."""
    T_ee_cam = make_transform(np.eye(3), [-0.07, 0.0, -0.02])
    T_base_ee = make_transform(rotation_from_axis_angle([0, 0, 1], 0.3), [0.2, 0.1, 0.4])
    command_map = camera_to_tool_twist_map(T_base_ee, T_ee_cam)
    config = ControllerConfig(apple_diameter_m=2 * RADIUS)
    rng = np.random.default_rng(2)
    for distance in (0.21, 0.25, 0.5):
        center = np.array([0.0, 0.0, distance]) + rng.normal(scale=0.01, size=3)
        out = compute_control(project_sphere(center, RADIUS), config, None, command_map)
        tool = command_map @ out.v_cam
        assert np.linalg.norm(tool[:3]) <= 0.97 * 0.2 + 1e-9
        assert np.linalg.norm(tool[3:]) <= 0.97 * 1.0 + 1e-9
        if out.lifted:
            assert np.linalg.norm(tool[:3]) >= 0.025 or np.linalg.norm(tool[3:]) >= 0.15, (
                "a lifted command must pass the arm's deadband at the tool"
            )
    np.testing.assert_allclose(
        command_map @ np.arange(6.0),
        camera_twist_to_tool_twist(np.arange(6.0), T_base_ee, T_ee_cam),
    )
