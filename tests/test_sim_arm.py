"""The simulated Mico against hand-computed expectations and independent oracles.

Tool twists are measured by finite differences of forward-kinematics poses over one DSP tick
(never through the Jacobian the driver uses); the first-order response is checked against its
closed form, with a = exp(-dt/τ) the per-tick decay factor.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation

from server.clock import ManualClock
from server.engine.kinematics import HOME_JOINTS_RAD, MicoKinematics
from server.hardware.mico_description import urdf_xml
from server.hardware.sim_arm import (
    SimArmConfig,
    SimulatedMico,
    clamp_to_joint_limits,
    damped_least_squares,
    first_order_step,
    joint_deadband,
    norm_deadband,
    saturate_norm,
    scale_to_speed_limits,
    singular_damping_squared,
)

DT_S = 0.01
TAU_S = 0.05
DECAY_PER_TICK = math.exp(-DT_S / TAU_S)
ZERO3 = np.zeros(3)


@pytest.fixture(scope="session")
def kinematics() -> MicoKinematics:
    return MicoKinematics(urdf_xml())


@pytest.fixture(scope="session")
def stretched_joints_rad(kinematics: MicoKinematics) -> np.ndarray:
    """Home with the elbow (joint 3) turned until forearm and upper arm align: σ_min(J) ≈ 0."""

    def smallest_singular_value(q3_rad: float) -> float:
        joints = HOME_JOINTS_RAD.copy()
        joints[2] = q3_rad
        return float(np.linalg.svd(kinematics.ee_jacobian(joints), compute_uv=False)[-1])

    best = minimize_scalar(
        smallest_singular_value,
        bounds=(np.radians(185.0), np.radians(215.0)),
        method="bounded",
        options={"xatol": 1e-10},
    )
    joints = HOME_JOINTS_RAD.copy()
    joints[2] = best.x
    return joints


def make_arm(
    kinematics: MicoKinematics,
    start_joints_rad: np.ndarray = HOME_JOINTS_RAD,
) -> tuple[SimulatedMico, ManualClock]:
    clock = ManualClock()
    return SimulatedMico(kinematics, clock, start_joints_rad=start_joints_rad), clock


def stream_cartesian(
    arm: SimulatedMico, clock: ManualClock, linear_m_s, angular_rad_s, ticks: int
) -> None:
    """Send the twist at 100 Hz, one command per DSP tick, as the real arm wants."""
    for _ in range(ticks):
        arm.send_cartesian_velocity(np.asarray(linear_m_s), np.asarray(angular_rad_s))
        clock.advance(DT_S)


def stream_joints(arm: SimulatedMico, clock: ManualClock, joint_deg_s, ticks: int) -> None:
    for _ in range(ticks):
        arm.send_joint_velocity(np.asarray(joint_deg_s, dtype=float))
        clock.advance(DT_S)


def measured_twist(arm: SimulatedMico, clock: ManualClock, linear_m_s, angular_rad_s):
    """Tool twist over the next tick from two FK poses: (linear m/s, angular rad/s, base axes)."""
    before = arm.read_state().T_base_ee
    stream_cartesian(arm, clock, linear_m_s, angular_rad_s, ticks=1)
    after = arm.read_state().T_base_ee
    linear = (after[:3, 3] - before[:3, 3]) / DT_S
    angular = Rotation.from_matrix(after[:3, :3] @ before[:3, :3].T).as_rotvec() / DT_S
    return linear, angular


def response_after(ticks: int) -> float:
    """Fraction of a step target reached from rest after some ticks: 1 − a^n."""
    return 1.0 - DECAY_PER_TICK**ticks


def travelled_after(ticks: int) -> float:
    """Distance (in units of target·s) covered from rest: dt · Σ_{k=1..n} (1 − a^k)."""
    a = DECAY_PER_TICK
    return DT_S * (ticks - a * (1.0 - a**ticks) / (1.0 - a))


# ---- pure helpers ----------------------------------------------------------------------------


def test_norm_deadband_uses_the_euclidean_norm():
    assert np.array_equal(norm_deadband(np.array([0.02, 0.0, 0.0]), 0.025), ZERO3)
    assert np.array_equal(norm_deadband(np.array([0.02, 0.02, 0.0]), 0.025), [0.02, 0.02, 0.0])
    assert np.array_equal(norm_deadband(np.array([0.0, 0.0, 0.03]), 0.025), [0.0, 0.0, 0.03])


def test_joint_deadband_is_per_joint():
    rates = np.array([0.5, -0.4, 2.0, -3.0, 0.0, 1.0])
    assert np.array_equal(joint_deadband(rates, 1.0), [0.0, 0.0, 2.0, -3.0, 0.0, 1.0])


def test_saturate_norm_keeps_direction():
    assert np.allclose(saturate_norm(np.array([0.3, 0.4, 0.0]), 0.2), [0.12, 0.16, 0.0])
    assert np.array_equal(saturate_norm(np.array([0.1, 0.0, 0.0]), 0.2), [0.1, 0.0, 0.0])


def test_scale_to_speed_limits_scales_uniformly():
    limits = np.array([1.0, 1.0, 2.0])
    assert np.allclose(scale_to_speed_limits(np.array([0.5, -4.0, 2.0]), limits), [1 / 8, -1, 0.5])
    assert np.array_equal(scale_to_speed_limits(np.array([0.5, -1.0, 2.0]), limits), [0.5, -1, 2])


def test_clamp_to_joint_limits_zeroes_only_outward_rates():
    lower = np.array([0.0, 0.0, -np.inf])
    upper = np.array([1.0, 1.0, np.inf])
    joints, rates = clamp_to_joint_limits(
        np.array([-0.1, 1.2, 50.0]), np.array([-1.0, 0.5, 3.0]), lower, upper
    )
    assert np.array_equal(joints, [0.0, 1.0, 50.0])
    assert np.array_equal(rates, [0.0, 0.0, 3.0])
    joints, rates = clamp_to_joint_limits(
        np.array([0.0, 1.0, 0.0]), np.array([1.0, -1.0, 0]), lower, upper
    )
    assert np.array_equal(rates, [1.0, -1.0, 0.0])


def test_first_order_step_matches_the_exponential_solution():
    after_five = np.zeros(2)
    for _ in range(5):
        after_five = first_order_step(after_five, np.array([1.0, -2.0]), DT_S, TAU_S)
    assert np.allclose(after_five, np.array([1.0, -2.0]) * (1.0 - math.exp(-1.0)), rtol=1e-12)
    assert np.array_equal(first_order_step(np.zeros(2), np.ones(2), DT_S, 0.0), np.ones(2))


def test_damping_schedule():
    assert singular_damping_squared(0.05, 0.05, 0.04) == 0.0
    assert singular_damping_squared(0.0, 0.05, 0.04) == pytest.approx(0.0025)
    assert singular_damping_squared(0.02, 0.05, 0.04) == pytest.approx(0.75 * 0.0025)


def test_damped_least_squares_matches_its_closed_form(kinematics: MicoKinematics):
    rng = np.random.default_rng(7)
    twist = rng.normal(size=6)
    regular_J = kinematics.ee_jacobian(HOME_JOINTS_RAD)
    assert np.allclose(
        damped_least_squares(regular_J, twist, 0.05, 0.04), np.linalg.solve(regular_J, twist)
    )
    near_singular_J = regular_J.copy()
    near_singular_J[2] = near_singular_J[0] + 1e-3 * near_singular_J[1]
    sigma_min = np.linalg.svd(near_singular_J, compute_uv=False)[-1]
    damping_sq = (1.0 - (sigma_min / 0.04) ** 2) * 0.05**2
    literal = near_singular_J.T @ np.linalg.solve(
        near_singular_J @ near_singular_J.T + damping_sq * np.eye(6), twist
    )
    assert np.allclose(damped_least_squares(near_singular_J, twist, 0.05, 0.04), literal)


def test_damped_least_squares_is_bounded_at_a_singularity(kinematics: MicoKinematics):
    singular_J = kinematics.ee_jacobian(HOME_JOINTS_RAD)
    singular_J[5] = 0.0
    twist = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    rates = damped_least_squares(singular_J, twist, 0.05, 0.04)
    assert np.all(np.isfinite(rates))
    assert np.linalg.norm(rates) <= np.linalg.norm(twist) / (2 * 0.05) + 1e-12


def test_config_rejects_nonsense():
    with pytest.raises(ValueError):
        SimArmConfig(dsp_period_s=0.0)
    with pytest.raises(ValueError):
        SimArmConfig(expiry_ticks=0)
    with pytest.raises(ValueError):
        SimArmConfig(linear_deadband_m_s=float("nan"))


# ---- the arm -----------------------------------------------------------------------------------


def test_linear_deadband(kinematics: MicoKinematics):
    arm, clock = make_arm(kinematics)
    stream_cartesian(arm, clock, [0.02, 0.0, 0.0], ZERO3, ticks=20)
    assert np.array_equal(arm.joints_rad, HOME_JOINTS_RAD)
    assert arm.counters.deadbanded == 20

    start_m = arm.read_state().T_base_ee[:3, 3]
    stream_cartesian(arm, clock, [0.03, 0.0, 0.0], ZERO3, ticks=20)
    moved_m = arm.read_state().T_base_ee[:3, 3] - start_m
    assert moved_m[0] == pytest.approx(0.03 * travelled_after(20), rel=0.03)
    assert np.linalg.norm(moved_m[1:]) < 0.03 * abs(moved_m[0])


def test_angular_deadband(kinematics: MicoKinematics):
    arm, clock = make_arm(kinematics)
    stream_cartesian(arm, clock, ZERO3, [0.0, 0.0, 0.1], ticks=20)
    assert np.array_equal(arm.joints_rad, HOME_JOINTS_RAD)

    start = arm.read_state().T_base_ee
    stream_cartesian(arm, clock, ZERO3, [0.0, 0.0, 0.2], ticks=20)
    end = arm.read_state().T_base_ee
    rotvec = Rotation.from_matrix(end[:3, :3] @ start[:3, :3].T).as_rotvec()
    assert rotvec[2] == pytest.approx(0.2 * travelled_after(20), rel=0.03)
    assert np.linalg.norm(end[:3, 3] - start[:3, 3]) < 1e-3


def test_linear_saturation_settles_at_the_maximum_speed(kinematics: MicoKinematics):
    """Reaching out sideways (+y) from a bent elbow, where 0.2 m/s needs < 80 % of the joints'
    speed limits, so only the Cartesian saturation acts."""
    reach_out = HOME_JOINTS_RAD + np.radians([0.0, -30.0, 60.0, 0.0, 20.0, 0.0])
    arm, clock = make_arm(kinematics, reach_out)
    command = np.array([0.0, 0.5, 0.0])
    stream_cartesian(arm, clock, command, ZERO3, ticks=30)
    for _ in range(10):
        linear, angular = measured_twist(arm, clock, command, ZERO3)
        assert np.linalg.norm(linear) == pytest.approx(0.2, rel=0.01)
        assert linear @ command / (np.linalg.norm(linear) * 0.5) > 0.999
        assert np.linalg.norm(angular) < 0.01


def test_cartesian_command_produces_the_commanded_twist(kinematics: MicoKinematics):
    arm, clock = make_arm(kinematics)
    linear_cmd = np.array([0.05, 0.03, -0.04])
    angular_cmd = np.array([0.2, -0.1, 0.3])
    stream_cartesian(arm, clock, linear_cmd, angular_cmd, ticks=30)
    linear, angular = measured_twist(arm, clock, linear_cmd, angular_cmd)
    assert np.linalg.norm(linear - linear_cmd) < 0.03 * np.linalg.norm(linear_cmd)
    assert np.linalg.norm(angular - angular_cmd) < 0.03 * np.linalg.norm(angular_cmd)


def test_singular_configuration_slows_without_blowing_up(
    kinematics: MicoKinematics, stretched_joints_rad: np.ndarray
):
    J = kinematics.ee_jacobian(stretched_joints_rad)
    U, singular_values, _ = np.linalg.svd(J)
    assert singular_values[-1] < 1e-6
    lost_direction = U[:3, -1] / np.linalg.norm(U[:3, -1])
    command = 0.1 * lost_direction

    arm, clock = make_arm(kinematics, stretched_joints_rad)
    start_m = arm.read_state().T_base_ee[:3, 3]
    limits = kinematics.limits.velocity_rad_s
    for _ in range(20):
        stream_cartesian(arm, clock, command, ZERO3, ticks=1)
        rates = arm.read_state().joint_velocities_rad_s
        assert np.all(np.isfinite(rates))
        assert np.all(np.abs(rates) <= limits * (1 + 1e-9))
        assert np.all(np.abs(rates) < 0.1 * limits)
    travelled_m = (arm.read_state().T_base_ee[:3, 3] - start_m) @ lost_direction
    assert abs(travelled_m) < 0.1 * 0.1 * travelled_after(20)


def test_cartesian_command_beyond_the_joint_speed_limits_is_slowed_in_its_direction(
    kinematics: MicoKinematics,
):
    """At Home, 0.2 m/s along x needs joint 1 at ~105 deg/s: the fastest joint runs at its limit,
    the tool keeps its heading, only slower."""
    arm, clock = make_arm(kinematics)
    command = np.array([0.2, 0.0, 0.0])
    stream_cartesian(arm, clock, command, ZERO3, ticks=40)
    linear, _ = measured_twist(arm, clock, command, ZERO3)
    usage = np.abs(arm.read_state().joint_velocities_rad_s) / kinematics.limits.velocity_rad_s
    assert usage.max() == pytest.approx(1.0, abs=1e-3)
    assert usage.max() <= 1.0 + 1e-12
    assert 0.05 < np.linalg.norm(linear) < 0.1
    assert linear @ command / (np.linalg.norm(linear) * 0.2) > 0.99


def test_first_order_response_reaches_63_percent_after_one_time_constant(
    kinematics: MicoKinematics,
):
    arm, clock = make_arm(kinematics)
    command_deg_s = np.array([20.0, 0.0, 0.0, -30.0, 0.0, 0.0])
    stream_joints(arm, clock, command_deg_s, ticks=round(TAU_S / DT_S))
    rates = arm.read_state().joint_velocities_rad_s
    assert np.allclose(rates, np.radians(command_deg_s) * (1 - math.exp(-1)), rtol=1e-9)


def test_joint_command_in_deg_s_reaches_that_rate_in_rad_s(kinematics: MicoKinematics):
    arm, clock = make_arm(kinematics)
    command_deg_s = np.array([10.0, -5.0, 8.0, 20.0, -15.0, 12.0])
    stream_joints(arm, clock, command_deg_s, ticks=50)
    before = arm.read_state()
    stream_joints(arm, clock, command_deg_s, ticks=1)
    after = arm.read_state()
    expected_rad_s = np.radians(command_deg_s)
    assert np.allclose(after.joint_velocities_rad_s, expected_rad_s, rtol=1e-4)
    finite_difference = (after.joints_rad - before.joints_rad) / DT_S
    assert np.allclose(finite_difference, expected_rad_s, rtol=1e-4)
    assert after.moving


@pytest.mark.parametrize(
    ("command_deg_s", "expected_deg_s"),
    [
        ([100, 50, 20, 100, 10, -30], [36, 18, 7.2, 36, 3.6, -10.8]),
        ([20, 10, 5, 100, 50, -80], [9.6, 4.8, 2.4, 48, 24, -38.4]),
    ],
)
def test_joint_speed_limits_scale_the_whole_command(
    kinematics: MicoKinematics, command_deg_s, expected_deg_s
):
    arm, clock = make_arm(kinematics)
    stream_joints(arm, clock, command_deg_s, ticks=60)
    rates_deg_s = np.degrees(arm.read_state().joint_velocities_rad_s)
    assert np.allclose(rates_deg_s, expected_deg_s, rtol=1e-4)


def test_joint_2_stops_exactly_at_its_lower_limit(kinematics: MicoKinematics):
    lower_rad = kinematics.limits.lower_rad[1]
    start = HOME_JOINTS_RAD.copy()
    start[1] = lower_rad + 0.05
    arm, clock = make_arm(kinematics, start)
    stream_joints(arm, clock, [10, -30, 0, 0, 0, 0], ticks=50)
    state = arm.read_state()
    assert state.joints_rad[1] == lower_rad
    assert state.joint_velocities_rad_s[1] == 0.0
    assert state.joint_velocities_rad_s[0] == pytest.approx(np.radians(10), rel=1e-4)
    assert state.faults == ("m1n6s200_joint_2 at lower position limit",)

    stream_joints(arm, clock, [0, 30, 0, 0, 0, 0], ticks=10)
    state = arm.read_state()
    assert state.joints_rad[1] > lower_rad
    assert state.faults == ()


def test_joint_3_stops_exactly_at_its_upper_limit(kinematics: MicoKinematics):
    upper_rad = kinematics.limits.upper_rad[2]
    start = HOME_JOINTS_RAD.copy()
    start[2] = upper_rad - 0.05
    arm, clock = make_arm(kinematics, start)
    stream_joints(arm, clock, [0, 0, 30, 0, 0, 0], ticks=50)
    state = arm.read_state()
    assert state.joints_rad[2] == upper_rad
    assert state.joint_velocities_rad_s[2] == 0.0
    assert state.faults == ("m1n6s200_joint_3 at upper position limit",)


def test_set_joints_validates_limits(kinematics: MicoKinematics):
    arm, _ = make_arm(kinematics)
    out_of_range = HOME_JOINTS_RAD.copy()
    out_of_range[2] = kinematics.limits.upper_rad[2] + 0.01
    with pytest.raises(ValueError, match="m1n6s200_joint_3"):
        arm.set_joints(out_of_range)
    with pytest.raises(ValueError):
        SimulatedMico(kinematics, ManualClock(), start_joints_rad=out_of_range)
    scenario_start = HOME_JOINTS_RAD + 0.1
    arm.set_joints(scenario_start)
    assert np.array_equal(arm.joints_rad, scenario_start)


def test_command_expires_and_the_arm_comes_to_rest(kinematics: MicoKinematics):
    arm, clock = make_arm(kinematics)
    command_deg_s = [20.0, 0, 0, 0, 0, 0]
    target_rad_s = np.radians(20.0)
    stream_joints(arm, clock, command_deg_s, ticks=200)
    assert arm.read_state().joint_velocities_rad_s[0] == pytest.approx(target_rad_s, rel=1e-9)
    assert arm.counters.expired == 0

    clock.advance(2 * DT_S)
    held = arm.read_state().joint_velocities_rad_s[0]
    assert held == pytest.approx(target_rad_s, rel=1e-9)
    clock.advance(DT_S)
    assert arm.read_state().joint_velocities_rad_s[0] == pytest.approx(
        target_rad_s * DECAY_PER_TICK, rel=1e-9
    )
    assert arm.counters.expired == 1

    clock.advance(8 * TAU_S)
    resting = arm.read_state()
    assert not resting.moving
    assert np.array_equal(resting.joint_velocities_rad_s, np.zeros(6))
    clock.advance(1.0)
    assert np.array_equal(arm.joints_rad, resting.joints_rad)


def test_a_20_hz_stream_never_reaches_the_commanded_speed(kinematics: MicoKinematics):
    """Each command drives 3 of every 5 ticks; the periodic peak is (1 − a³)/(1 − a⁵) of it."""
    arm, clock = make_arm(kinematics)
    peaks = []
    for _ in range(40):
        arm.send_joint_velocity(np.array([20.0, 0, 0, 0, 0, 0]))
        clock.advance(3 * DT_S)
        peaks.append(arm.read_state().joint_velocities_rad_s[0])
        clock.advance(2 * DT_S)
    expected = (1 - DECAY_PER_TICK**3) / (1 - DECAY_PER_TICK**5) * np.radians(20.0)
    assert peaks[-1] == pytest.approx(expected, rel=1e-9)
    assert arm.counters.expired == 40


def test_stop_discards_the_command(kinematics: MicoKinematics):
    arm, clock = make_arm(kinematics)
    stream_joints(arm, clock, [0, 0, 0, 30.0, 0, 0], ticks=100)
    moving_rad_s = arm.read_state().joint_velocities_rad_s[3]
    arm.stop()
    clock.advance(DT_S)
    assert arm.read_state().joint_velocities_rad_s[3] == pytest.approx(
        moving_rad_s * DECAY_PER_TICK, rel=1e-12
    )


@pytest.mark.parametrize(
    "send",
    [
        lambda arm: arm.send_cartesian_velocity(np.array([np.nan, 0, 0]), ZERO3),
        lambda arm: arm.send_cartesian_velocity(np.array([0.1, 0.0]), ZERO3),
        lambda arm: arm.send_joint_velocity(np.array([0, 0, np.inf, 0, 0, 0])),
        lambda arm: arm.send_joint_velocity(np.zeros(5)),
    ],
)
def test_invalid_command_is_rejected_and_the_arm_stops(kinematics: MicoKinematics, send):
    arm, clock = make_arm(kinematics)
    stream_joints(arm, clock, [0, 0, 0, 30.0, 0, 0], ticks=100)
    moving_rad_s = arm.read_state().joint_velocities_rad_s[3]
    with pytest.raises(ValueError):
        send(arm)
    clock.advance(DT_S)
    assert arm.read_state().joint_velocities_rad_s[3] == pytest.approx(
        moving_rad_s * DECAY_PER_TICK, rel=1e-12
    )
    clock.advance(1.0)
    assert not arm.read_state().moving
    assert arm.counters.rejected == 1
    assert arm.counters.received == 101


def play_script(arm: SimulatedMico, clock: ManualClock, polls_per_tick: int = 1) -> np.ndarray:
    """A mixed command script; returns the joints (rad) once the arm has come to rest."""
    rng = np.random.default_rng(3)
    for step in range(120):
        if step < 60:
            arm.send_cartesian_velocity(rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.5, 0.5, 3))
        elif step % 2 == 0:
            arm.send_joint_velocity(rng.uniform(-20, 20, 6))
        for _ in range(polls_per_tick):
            clock.advance(DT_S / polls_per_tick)
            arm.read_state()
    clock.advance(0.5)
    return arm.joints_rad


def run_script(kinematics: MicoKinematics, polls_per_tick: int) -> np.ndarray:
    return play_script(*make_arm(kinematics), polls_per_tick)


def test_runs_are_deterministic_and_independent_of_polling(kinematics: MicoKinematics):
    first = run_script(kinematics, polls_per_tick=1)
    assert np.array_equal(first, run_script(kinematics, polls_per_tick=1))
    assert np.array_equal(first, run_script(kinematics, polls_per_tick=3))
    assert not np.array_equal(first, HOME_JOINTS_RAD)


def test_state_is_stamped_at_the_latest_tick(kinematics: MicoKinematics):
    arm, clock = make_arm(kinematics)
    clock.advance(0.025)
    assert arm.read_state().stamp_s == pytest.approx(0.02)
    assert np.allclose(arm.read_state().T_base_ee, kinematics.ee_pose(HOME_JOINTS_RAD))


def test_reads_from_another_thread_do_not_change_the_trajectory(kinematics: MicoKinematics):
    """The live server polls state from its own thread: with the lock and lazy integration, the
    trajectory is the same as without the poller."""
    arm, clock = make_arm(kinematics)
    done = threading.Event()

    def poll_until_done() -> None:
        while not done.is_set():
            arm.read_state()

    poller = threading.Thread(target=poll_until_done)
    poller.start()
    try:
        joints = play_script(arm, clock)
    finally:
        done.set()
        poller.join()
    assert np.array_equal(joints, run_script(kinematics, polls_per_tick=1))
