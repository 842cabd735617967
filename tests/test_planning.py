"""The initial view pose and its reachability, checked with forward kinematics (the oracle)."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.kinematics import HOME_JOINTS_RAD, MicoKinematics
from server.engine.planning import AppleModel, joint_move_rates_deg_s, solve_ik, view_pose
from server.engine.spatial import rotation_angle_rad
from server.hardware.mico_description import urdf_xml


@pytest.fixture(scope="module")
def kinematics() -> MicoKinematics:
    return MicoKinematics(urdf_xml())


def test_view_pose_is_on_the_normal_looking_at_the_centre():
    model = AppleModel(np.array([0.1, -0.5, 0.4]), 0.04, np.array([0.1, -0.54, 0.4]))
    T = view_pose(model, 0.3, up_hint=np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(T[:3, 3], [0.1, -0.8, 0.4], atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [0.0, 1.0, 0.0], atol=1e-12)
    assert T[:3, 1] @ np.array([0, 0, 1.0]) < -0.99  # image up is base up


def test_reachable_view_pose_is_reached(kinematics):
    start = kinematics.camera_pose(HOME_JOINTS_RAD)
    center = start[:3, 3] + 0.45 * start[:3, 2]
    model = AppleModel(center, 0.038, center - 0.038 * start[:3, 2] + np.array([0, 0, 0.01]))
    goal = view_pose(model, 0.35, up_hint=-start[:3, 1])
    result = solve_ik(kinematics, goal, HOME_JOINTS_RAD)
    assert result.reachable, result.reason
    reached = kinematics.camera_pose(result.joints_rad)
    assert np.linalg.norm(reached[:3, 3] - goal[:3, 3]) < 2e-4
    assert rotation_angle_rad(reached[:3, :3].T @ goal[:3, :3]) < 2e-3
    limits = kinematics.limits
    assert np.all(result.joints_rad >= limits.lower_rad)
    assert np.all(result.joints_rad <= limits.upper_rad)


def test_out_of_reach_gives_a_reason(kinematics):
    model = AppleModel(np.array([1.5, 0.0, 0.4]), 0.04, np.array([1.46, 0.0, 0.4]))
    goal = view_pose(model, 0.3, up_hint=np.array([0.0, 0.0, 1.0]))
    result = solve_ik(kinematics, goal, HOME_JOINTS_RAD)
    assert not result.reachable
    assert "out of reach" in result.reason and result.position_error_m > 0.3


def test_joint_move_is_capped_and_straight():
    rates = joint_move_rates_deg_s(np.zeros(6), np.radians([90, 10, 0, 0, 0, -45]), 20.0)
    assert np.max(np.abs(rates)) == pytest.approx(20.0)
    np.testing.assert_allclose(rates / rates[0], np.array([90, 10, 0, 0, 0, -45]) / 90)


def test_bad_model_is_refused():
    with pytest.raises(ValueError):
        AppleModel(np.array([0.0, 0.0, np.nan]), 0.04, np.zeros(3))
    with pytest.raises(ValueError):
        AppleModel(np.zeros(3), 0.04, np.zeros(3))
