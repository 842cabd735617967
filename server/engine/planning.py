"""The paper's initialization: the initial view pose from a sphere model of the apple, and
whether the arm can reach it (inverse kinematics within the joint limits).

For a sphere S(O, R) and the point P_i to inspect, the normal is n = (P_i - O) / |P_i - O|; the
camera is put on that normal at distance d from O, looking at O. Pure computation: poses in
the base frame (m, rad).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from server.engine.kinematics import MicoKinematics
from server.engine.spatial import invert_transform, look_at_rotation, make_transform


@dataclass(frozen=True)
class AppleModel:
    """The planner's sphere model of an apple (base frame, m)."""

    center_m: np.ndarray
    radius_m: float
    inspect_point_m: np.ndarray

    def __post_init__(self) -> None:
        values = np.concatenate([self.center_m, self.inspect_point_m, [self.radius_m]])
        if not np.all(np.isfinite(values)):
            raise ValueError("apple model must be finite")
        if self.radius_m <= 0:
            raise ValueError("apple radius must be positive")
        if np.linalg.norm(np.subtract(self.inspect_point_m, self.center_m)) < 1e-6:
            raise ValueError("the point to inspect must differ from the apple's centre")

    @property
    def normal(self) -> np.ndarray:
        """Unit inspection normal n = (P_i - O) / |P_i - O|."""
        direction = np.subtract(self.inspect_point_m, self.center_m)
        return direction / np.linalg.norm(direction)


def view_pose(model: AppleModel, distance_m: float, up_hint: np.ndarray) -> np.ndarray:
    """T_base_cam on the normal at ``distance_m`` from the centre, looking at the centre, with
    the image's up as close as possible to ``up_hint`` (base frame)."""
    if distance_m <= model.radius_m:
        raise ValueError(f"view distance {distance_m} m is inside the apple")
    position = np.asarray(model.center_m) + distance_m * model.normal
    return make_transform(look_at_rotation(model.center_m - position, up_hint), position)


@dataclass(frozen=True)
class IkResult:
    """Inverse kinematics: joints (rad) if reachable, else the reason."""

    reachable: bool
    joints_rad: np.ndarray | None
    reason: str
    position_error_m: float
    rotation_error_rad: float


@dataclass(frozen=True)
class IkConfig:
    """Damped least-squares inverse kinematics parameters."""

    max_iterations: int = 300
    position_tolerance_m: float = 1e-4
    rotation_tolerance_rad: float = 1e-3
    damping: float = 1e-3
    max_step_rad: float = 0.2
    restarts: int = 8
    seed: int = 0


def _ee_error(kin: MicoKinematics, joints: np.ndarray, T_goal: pin.SE3) -> np.ndarray:
    """6-vector (position error in base axes, rotation error as a base-frame rotation vector)."""
    current = pin.SE3(kin.ee_pose(joints))
    position = T_goal.translation - current.translation
    rotation = pin.log3(T_goal.rotation @ current.rotation.T)
    return np.concatenate([position, rotation])


def _descend(
    kin: MicoKinematics, seed: np.ndarray, T_goal: pin.SE3, config: IkConfig
) -> tuple[np.ndarray, np.ndarray]:
    limits = kin.limits
    joints = np.clip(seed, limits.lower_rad, limits.upper_rad)
    error = _ee_error(kin, joints, T_goal)
    for _ in range(config.max_iterations):
        if (
            np.linalg.norm(error[:3]) < config.position_tolerance_m
            and np.linalg.norm(error[3:]) < config.rotation_tolerance_rad
        ):
            break
        J = kin.ee_jacobian(joints)
        step = J.T @ np.linalg.solve(J @ J.T + config.damping * np.eye(6), error)
        largest = np.max(np.abs(step))
        if largest > config.max_step_rad:
            step *= config.max_step_rad / largest
        joints = np.clip(joints + step, limits.lower_rad, limits.upper_rad)
        error = _ee_error(kin, joints, T_goal)
    return joints, error


def solve_ik(
    kin: MicoKinematics,
    T_base_cam: np.ndarray,
    seed_joints_rad: np.ndarray,
    config: IkConfig | None = None,
) -> IkResult:
    """Joints (rad) that put the camera at T_base_cam, starting from the seed and then from
    random restarts within the limits; the solution closest to the seed is returned."""
    config = config or IkConfig()
    T_goal = pin.SE3(T_base_cam @ invert_transform(kin.T_ee_cam))
    limits = kin.limits
    rng = np.random.default_rng(config.seed)
    seeds = [np.asarray(seed_joints_rad, dtype=float)]
    low = np.where(limits.continuous, -np.pi, limits.lower_rad)
    high = np.where(limits.continuous, np.pi, limits.upper_rad)
    seeds += [rng.uniform(low, high) for _ in range(config.restarts)]
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    closest_error: np.ndarray | None = None
    for seed in seeds:
        joints, error = _descend(kin, seed, T_goal, config)
        if closest_error is None or np.linalg.norm(error) < np.linalg.norm(closest_error):
            closest_error = error
        converged = (
            np.linalg.norm(error[:3]) < config.position_tolerance_m
            and np.linalg.norm(error[3:]) < config.rotation_tolerance_rad
        )
        if converged:
            distance = float(np.linalg.norm(joints - seeds[0]))
            if best is None or distance < best[0]:
                best = (distance, joints, error)
            if seed is seeds[0]:
                break
    if best is None:
        assert closest_error is not None
        return IkResult(
            False,
            None,
            f"view pose out of reach: closest {np.linalg.norm(closest_error[:3]) * 1e3:.0f} mm "
            f"and {np.degrees(np.linalg.norm(closest_error[3:])):.1f} deg away within the "
            "joint limits",
            float(np.linalg.norm(closest_error[:3])),
            float(np.linalg.norm(closest_error[3:])),
        )
    _, joints, error = best
    return IkResult(
        True,
        joints,
        "reachable",
        float(np.linalg.norm(error[:3])),
        float(np.linalg.norm(error[3:])),
    )


def joint_move_rates_deg_s(
    current_rad: np.ndarray, goal_rad: np.ndarray, max_rate_deg_s: float, gain_per_s: float = 2.0
) -> np.ndarray:
    """Joint rates (deg/s) of a safe joint-space move toward the goal: proportional with one
    common scale so that the fastest joint does not exceed ``max_rate_deg_s`` (all joints
    arrive together on a straight line in joint space)."""
    rates = gain_per_s * np.degrees(np.asarray(goal_rad) - np.asarray(current_rad))
    fastest = float(np.max(np.abs(rates)))
    if fastest > max_rate_deg_s:
        rates *= max_rate_deg_s / fastest
    return rates
