"""The Mico model from the official URDF against independent references: the DH table of the
kinova-ros driver, finite differences of forward kinematics, and the limits in the Mico notes."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.kinematics import HOME_JOINTS_RAD, MicoKinematics
from server.engine.spatial import exp_twist, invert_transform, rotation_angle_rad
from server.hardware.mico_description import urdf_xml

D1, D2, D3, D4, D5, D6, E2 = 0.2755, 0.2900, 0.1233, 0.0741, 0.0741, 0.1600, 0.0070
WRIST_HALF_BEND_RAD = np.radians(30.0)


@pytest.fixture(scope="module")
def kinematics() -> MicoKinematics:
    return MicoKinematics(urdf_xml())


def dh_link(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    """Classic Denavit-Hartenberg transform of one link."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0, sa, ca, d],
            [0, 0, 0, 1],
        ]
    )


def dh_forward(q: np.ndarray) -> np.ndarray:
    """End-effector pose from the kinova-ros DH table (the note's table, written out by hand)."""
    aa = WRIST_HALF_BEND_RAD
    d4b = D3 + D4 * np.sin(aa) / np.sin(2 * aa)
    d5b = (D4 * np.sin(aa) + D5 * np.sin(aa)) / np.sin(2 * aa)
    d6b = D5 * np.sin(aa) / np.sin(2 * aa) + D6
    rows = [
        (0.0, D1, np.pi / 2, -q[0]),
        (D2, 0.0, np.pi, q[1] - np.pi / 2),
        (0.0, -E2, np.pi / 2, q[2] + np.pi / 2),
        (0.0, -d4b, np.pi / 3, q[3]),
        (0.0, -d5b, np.pi / 3, q[4] - np.pi),
        (0.0, -d6b, np.pi, q[5] + np.pi / 2),
    ]
    T = np.eye(4)
    for row in rows:
        T = T @ dh_link(*row)
    return T


def random_configurations(kinematics: MicoKinematics, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lower = np.where(np.isfinite(kinematics.limits.lower_rad), kinematics.limits.lower_rad, -np.pi)
    upper = np.where(np.isfinite(kinematics.limits.upper_rad), kinematics.limits.upper_rad, np.pi)
    return rng.uniform(lower, upper, size=(n, 6))


def test_forward_kinematics_matches_dh_table(kinematics: MicoKinematics) -> None:
    for q in random_configurations(kinematics, 200, seed=1):
        T_urdf = kinematics.ee_pose(q)
        T_dh = dh_forward(q)
        assert np.linalg.norm(T_urdf[:3, 3] - T_dh[:3, 3]) < 0.5e-3
        angle = rotation_angle_rad(T_urdf[:3, :3].T @ T_dh[:3, :3])
        assert np.degrees(angle) < 0.05


def test_home_pose_matches_moveit_home(kinematics: MicoKinematics) -> None:
    position = kinematics.ee_pose(HOME_JOINTS_RAD)[:3, 3]
    assert np.allclose(position, [0.215, -0.203, 0.419], atol=2e-3)


def test_joint_angle_mapping_round_trips(kinematics: MicoKinematics) -> None:
    for q in random_configurations(kinematics, 50, seed=2):
        back = kinematics.joint_angles(kinematics.configuration(q))
        assert np.allclose(kinematics.wrap(back), kinematics.wrap(q), atol=1e-12)
    assert kinematics.model.nq == 14 and kinematics.model.nv == 10


def test_ee_jacobian_matches_finite_differences(kinematics: MicoKinematics) -> None:
    step = 1e-6
    for q in random_configurations(kinematics, 20, seed=3):
        J = kinematics.ee_jacobian(q)
        T0 = kinematics.ee_pose(q)
        for joint in range(6):
            dq = np.zeros(6)
            dq[joint] = step
            T_plus, T_minus = kinematics.ee_pose(q + dq), kinematics.ee_pose(q - dq)
            linear = (T_plus[:3, 3] - T_minus[:3, 3]) / (2 * step)
            dR = (T_plus[:3, :3] - T_minus[:3, :3]) / (2 * step) @ T0[:3, :3].T
            angular = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
            assert np.allclose(J[:3, joint], linear, atol=1e-6)
            assert np.allclose(J[3:, joint], angular, atol=1e-6)


def test_camera_jacobian_predicts_camera_motion(kinematics: MicoKinematics) -> None:
    """A small joint step moves the camera by exp(v_cam dt), v_cam = J_cam qdot (camera axes)."""
    rng = np.random.default_rng(4)
    for q in random_configurations(kinematics, 10, seed=5):
        qdot = rng.normal(size=6) * 0.3
        dt = 1e-6
        T0 = kinematics.camera_pose(q)
        T1 = kinematics.camera_pose(q + qdot * dt)
        predicted = T0 @ exp_twist(kinematics.camera_jacobian(q) @ qdot, dt)
        delta = invert_transform(predicted) @ T1
        assert np.linalg.norm(delta[:3, 3]) < 1e-11
        assert rotation_angle_rad(delta[:3, :3]) < 1e-11


def test_limits_read_from_urdf_match_the_notes(kinematics: MicoKinematics) -> None:
    limits = kinematics.limits
    assert list(limits.continuous) == [True, False, False, True, True, True]
    assert np.degrees(limits.lower_rad[1]) == pytest.approx(50.0, abs=1e-6)
    assert np.degrees(limits.upper_rad[1]) == pytest.approx(310.0, abs=1e-6)
    assert np.degrees(limits.lower_rad[2]) == pytest.approx(35.0, abs=1e-6)
    assert np.degrees(limits.upper_rad[2]) == pytest.approx(325.0, abs=1e-6)
    assert np.degrees(limits.velocity_rad_s) == pytest.approx([36, 36, 36, 48, 48, 48], abs=1e-6)


def test_camera_optical_axis_is_the_tool_approach_axis(kinematics: MicoKinematics) -> None:
    for q in random_configurations(kinematics, 10, seed=6):
        T_ee, T_cam = kinematics.ee_pose(q), kinematics.camera_pose(q)
        assert np.allclose(T_cam[:3, 2], T_ee[:3, 2], atol=1e-12)


def test_display_model_loads_meshes_and_agrees_with_pinocchio(kinematics: MicoKinematics) -> None:
    """yourdfpy (the 3-D view's loader, an independent FK implementation) sees the same arm."""
    from server.hardware.mico_description import load_display_model

    display = load_display_model()
    assert len(display.scene.geometry) >= 10
    for q in random_configurations(kinematics, 5, seed=7):
        display.update_cfg(np.concatenate([q, np.zeros(4)]))
        T_display = display.get_transform("m1n6s200_end_effector", "world")
        assert np.allclose(T_display, kinematics.ee_pose(q), atol=1e-9)
