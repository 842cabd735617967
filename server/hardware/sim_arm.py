"""A simulated Kinova Mico that behaves like the real arm's DSP velocity controller.

The visual servo has to cope with what the real arm does to its commands, so the twin reproduces
it: a 10 ms DSP tick; commands that expire a few ticks after they stop arriving (the arm stops
when the stream stops); deadbands that silently drop small Cartesian commands (the paper's
"velocity threshold"); Cartesian saturation; a first-order lag of the joint rates; damped least
squares near singularities (the arm slows there instead of spinning its joints); joint speed limits
and the position limits of joints 2 and 3.

The arm integrates lazily: every public call first runs the DSP up to ``clock.now()`` in whole
fixed ticks, so the trajectory depends only on which command was held at which tick, never on how
often the arm is polled. That makes runs on a :class:`~server.clock.ManualClock` deterministic.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, replace

import numpy as np

from server.clock import Clock
from server.engine.kinematics import ARM_JOINT_NAMES, HOME_JOINTS_RAD, MicoKinematics
from server.hardware.protocols import ArmState

_TICK_ROUNDING = 1e-6
"""Fraction of a tick forgiven when counting due ticks, so that 100 clock steps of 0.01 s (which
sum to 0.9999999999999999 s) count as 100 ticks, not 99."""


@dataclass(frozen=True)
class SimArmConfig:
    """The low-level behaviour of the arm; the defaults follow the Mico and the paper."""

    dsp_period_s: float = 0.01
    """The DSP control period: commands are read and joint rates updated every tick."""
    expiry_ticks: int = 3
    """A command is held this many ticks after it arrives; then the target rate drops to zero."""
    linear_deadband_m_s: float = 0.025
    """Linear parts whose Euclidean norm is below this are ignored (0.02 ignored, 0.03 moves)."""
    angular_deadband_rad_s: float = 0.15
    """Angular parts whose Euclidean norm is below this are ignored (0.1 ignored, 0.2 moves)."""
    joint_deadband_deg_s: float = 0.0
    """Each joint rate whose magnitude is below this is ignored."""
    max_linear_m_s: float = 0.2
    """Linear parts faster than this are scaled down to it, keeping their direction."""
    max_angular_rad_s: float = 1.0
    """Angular parts faster than this are scaled down to it, keeping their direction."""
    response_time_constant_s: float = 0.05
    """Time constant of the joint rates' first-order response to their target (0: immediate)."""
    dls_damping_max: float = 0.05
    """Damping factor of the least-squares inverse at an exact singularity."""
    dls_singular_threshold: float = 0.04
    """Smallest singular value of the Jacobian below which damping sets in (Home has ~0.064)."""
    rest_threshold_rad_s: float = 1e-3
    """With no target, joint rates all below this snap to zero: the arm's brakes hold it."""

    def __post_init__(self) -> None:
        positive = {
            "dsp_period_s": self.dsp_period_s,
            "max_linear_m_s": self.max_linear_m_s,
            "max_angular_rad_s": self.max_angular_rad_s,
            "dls_damping_max": self.dls_damping_max,
            "dls_singular_threshold": self.dls_singular_threshold,
        }
        non_negative = {
            "linear_deadband_m_s": self.linear_deadband_m_s,
            "angular_deadband_rad_s": self.angular_deadband_rad_s,
            "joint_deadband_deg_s": self.joint_deadband_deg_s,
            "response_time_constant_s": self.response_time_constant_s,
            "rest_threshold_rad_s": self.rest_threshold_rad_s,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        for name, value in non_negative.items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be non-negative and finite, got {value}")
        if self.expiry_ticks < 1:
            raise ValueError(f"expiry_ticks must be at least 1, got {self.expiry_ticks}")


@dataclass
class ArmCommandCounters:
    """Diagnostics: what became of the commands sent to the arm.

    ``received`` counts every send call; ``rejected`` those refused as invalid; ``deadbanded``
    accepted commands of which the deadband dropped a non-zero part; ``expired`` held commands
    that ran out because no new command arrived in time (the stream stopped or is too slow).
    """

    received: int = 0
    rejected: int = 0
    deadbanded: int = 0
    expired: int = 0


def norm_deadband(vector: np.ndarray, threshold: float) -> np.ndarray:
    """The vector, or zeros when its Euclidean norm is below threshold.

    The Euclidean norm (not per axis) makes the filter independent of the direction of motion,
    as a controller working on the twist's magnitude would be; for single-axis commands, the
    case reported on the real arm, both readings agree.
    """
    vector = np.asarray(vector, dtype=float)
    return np.zeros_like(vector) if np.linalg.norm(vector) < threshold else vector.copy()


def joint_deadband(rates: np.ndarray, threshold: float) -> np.ndarray:
    """Zero each joint rate whose magnitude is below threshold (same units as the rates)."""
    rates = np.asarray(rates, dtype=float)
    return np.where(np.abs(rates) < threshold, 0.0, rates)


def saturate_norm(vector: np.ndarray, max_norm: float) -> np.ndarray:
    """Scale the vector down to max_norm if it is longer, keeping its direction."""
    vector = np.asarray(vector, dtype=float)
    norm = np.linalg.norm(vector)
    return vector * (max_norm / norm) if norm > max_norm else vector.copy()


def singular_damping_squared(
    smallest_singular_value: float, damping_max: float, singular_threshold: float
) -> float:
    """λ² of the damped least squares: zero away from singularities, rising smoothly to
    damping_max² as the smallest singular value drops to zero (Nakamura; Chiaverini 1997)."""
    if smallest_singular_value >= singular_threshold:
        return 0.0
    return (1.0 - (smallest_singular_value / singular_threshold) ** 2) * damping_max**2


def damped_least_squares(
    jacobian: np.ndarray, twist: np.ndarray, damping_max: float, singular_threshold: float
) -> np.ndarray:
    """Joint rates Jᵀ(JJᵀ + λ²I)⁻¹ v that best produce the twist v.

    Computed through the SVD J = U S Vᵀ as V diag(σ/(σ² + λ²)) Uᵀ v, which needs the smallest
    singular value for λ anyway; no gain exceeds 1/(2 λ), so the rates stay bounded at a
    singularity and the arm slows along the direction it is losing.
    """
    U, singular_values, Vt = np.linalg.svd(jacobian)
    damping_sq = singular_damping_squared(singular_values[-1], damping_max, singular_threshold)
    gains = singular_values / (singular_values**2 + damping_sq)
    return Vt.T @ (gains * (U.T @ np.asarray(twist, dtype=float)))


def scale_to_speed_limits(rates_rad_s: np.ndarray, limits_rad_s: np.ndarray) -> np.ndarray:
    """Scale the whole joint-rate vector so that no joint exceeds its limit: the direction in
    joint space, hence the direction of the tool's motion, is preserved."""
    rates_rad_s = np.asarray(rates_rad_s, dtype=float)
    worst_ratio = float(np.max(np.abs(rates_rad_s) / limits_rad_s))
    return rates_rad_s / worst_ratio if worst_ratio > 1.0 else rates_rad_s.copy()


def clamp_to_joint_limits(
    joints_rad: np.ndarray, rates_rad_s: np.ndarray, lower_rad: np.ndarray, upper_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Clamp the joints into their limits and zero the rates that push further out.

    Rates leading back inside are kept, so a joint at its limit can be driven away from it.
    """
    clamped = np.clip(joints_rad, lower_rad, upper_rad)
    pushing_out = ((clamped <= lower_rad) & (rates_rad_s < 0)) | (
        (clamped >= upper_rad) & (rates_rad_s > 0)
    )
    return clamped, np.where(pushing_out, 0.0, rates_rad_s)


def first_order_step(
    current: np.ndarray, target: np.ndarray, dt_s: float, time_constant_s: float
) -> np.ndarray:
    """One exact step of x' = (target − x)/τ over dt_s with the target held (τ = 0: jump)."""
    if time_constant_s == 0:
        return np.array(target, dtype=float)
    return current + (target - current) * -math.expm1(-dt_s / time_constant_s)


def _finite_vector(values: np.ndarray, size: int, name: str) -> np.ndarray:
    vector = np.asarray(values, dtype=float)
    if vector.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {vector.shape}")
    if not np.all(np.isfinite(vector)):
        raise ValueError(f"{name} must be finite, got {vector}")
    return vector.copy()


@dataclass(frozen=True)
class _HeldCommand:
    """The command the DSP executes: a base-frame twist (m/s, rad/s), re-resolved to joint rates
    every tick, or joint rates (rad/s) already within the deadband and speed limits."""

    is_cartesian: bool
    values: np.ndarray


class SimulatedMico:
    """The simulated Mico: an :class:`~server.hardware.protocols.ArmDriver` on a :class:`Clock`.

    Thread-safe: the loop commands it while the live server reads its state from another thread.
    Continuous joints are integrated without wrapping (like the Home angles, which exceed pi).
    """

    def __init__(
        self,
        kinematics: MicoKinematics,
        clock: Clock,
        config: SimArmConfig = SimArmConfig(),
        start_joints_rad: np.ndarray = HOME_JOINTS_RAD,
    ) -> None:
        self._kinematics = kinematics.clone()
        self._clock = clock
        self._config = config
        self._limits = self._kinematics.limits
        self._lock = threading.Lock()
        self._origin_s = clock.now()
        self._ticks_done = 0
        self._joints_rad = self._validated_joints(start_joints_rad)
        self._rates_rad_s = np.zeros(6)
        self._held: _HeldCommand | None = None
        self._held_ticks_left = 0
        self._counters = ArmCommandCounters()

    @property
    def config(self) -> SimArmConfig:
        """The behaviour this arm simulates (the loop reads e.g. the DSP period from it)."""
        return self._config

    @property
    def joints_rad(self) -> np.ndarray:
        """The six joint angles (rad) now."""
        with self._lock:
            self._advance_to_now()
            return self._joints_rad.copy()

    @property
    def counters(self) -> ArmCommandCounters:
        """A snapshot of what became of the commands so far (see :class:`ArmCommandCounters`)."""
        with self._lock:
            self._advance_to_now()
            return replace(self._counters)

    def set_joints(self, joints_rad: np.ndarray) -> None:
        """Put the arm at rest at joints_rad (a scenario's start); the held command is dropped.

        Raises ValueError for a wrong shape, non-finite angles or bounded joints out of limits.
        """
        joints = self._validated_joints(joints_rad)
        with self._lock:
            self._advance_to_now()
            self._joints_rad = joints
            self._rates_rad_s = np.zeros(6)
            self._drop_command()

    def send_cartesian_velocity(self, linear_m_s: np.ndarray, angular_rad_s: np.ndarray) -> None:
        """Hold the tool twist (base frame) for the next ``expiry_ticks`` ticks.

        Each part below its deadband is ignored, each part above its maximum scaled down.
        An invalid command raises ValueError and stops the arm.
        """
        with self._lock:
            self._advance_to_now()
            self._counters.received += 1
            try:
                linear = _finite_vector(linear_m_s, 3, "linear_m_s")
                angular = _finite_vector(angular_rad_s, 3, "angular_rad_s")
            except ValueError:
                self._reject()
                raise
            config = self._config
            kept_linear = norm_deadband(linear, config.linear_deadband_m_s)
            kept_angular = norm_deadband(angular, config.angular_deadband_rad_s)
            self._count_deadbanded(np.concatenate([linear, angular]), kept_linear, kept_angular)
            twist = np.concatenate(
                [
                    saturate_norm(kept_linear, config.max_linear_m_s),
                    saturate_norm(kept_angular, config.max_angular_rad_s),
                ]
            )
            self._hold(_HeldCommand(is_cartesian=True, values=twist))

    def send_joint_velocity(self, joint_deg_s: np.ndarray) -> None:
        """Hold six joint rates (deg/s) for the next ``expiry_ticks`` ticks.

        The vector is scaled down uniformly if a joint would exceed its speed limit.
        An invalid command raises ValueError and stops the arm.
        """
        with self._lock:
            self._advance_to_now()
            self._counters.received += 1
            try:
                rates_deg_s = _finite_vector(joint_deg_s, 6, "joint_deg_s")
            except ValueError:
                self._reject()
                raise
            kept_deg_s = joint_deadband(rates_deg_s, self._config.joint_deadband_deg_s)
            self._count_deadbanded(rates_deg_s, kept_deg_s)
            rates_rad_s = scale_to_speed_limits(np.radians(kept_deg_s), self._limits.velocity_rad_s)
            self._hold(_HeldCommand(is_cartesian=False, values=rates_rad_s))

    def stop(self) -> None:
        """Drop the held command: the joint rates decay to rest with the response time."""
        with self._lock:
            self._advance_to_now()
            self._drop_command()

    def read_state(self) -> ArmState:
        """The state at the latest DSP tick (``stamp_s`` is that tick's time on the clock)."""
        with self._lock:
            self._advance_to_now()
            return ArmState(
                stamp_s=self._origin_s + self._ticks_done * self._config.dsp_period_s,
                joints_rad=self._joints_rad.copy(),
                joint_velocities_rad_s=self._rates_rad_s.copy(),
                T_base_ee=self._kinematics.ee_pose(self._joints_rad),
                moving=bool(np.any(self._rates_rad_s)),
                faults=self._limit_faults(),
            )

    def _validated_joints(self, joints_rad: np.ndarray) -> np.ndarray:
        joints = _finite_vector(joints_rad, 6, "joints_rad")
        outside = (joints < self._limits.lower_rad) | (joints > self._limits.upper_rad)
        if np.any(outside):
            names = [name for name, out in zip(ARM_JOINT_NAMES, outside, strict=True) if out]
            raise ValueError(f"joints outside their position limits: {names}")
        return joints

    def _limit_faults(self) -> tuple[str, ...]:
        """Joints resting on a position limit: the arm refuses to go further, so say so."""
        faults = []
        for name, angle, lower, upper in zip(
            ARM_JOINT_NAMES,
            self._joints_rad,
            self._limits.lower_rad,
            self._limits.upper_rad,
            strict=True,
        ):
            if angle <= lower:
                faults.append(f"{name} at lower position limit")
            elif angle >= upper:
                faults.append(f"{name} at upper position limit")
        return tuple(faults)

    def _advance_to_now(self) -> None:
        """Run the DSP ticks that are due; ticks at rest with no command change nothing."""
        elapsed_s = self._clock.now() - self._origin_s
        due_ticks = math.floor(elapsed_s / self._config.dsp_period_s + _TICK_ROUNDING)
        while self._ticks_done < due_ticks:
            if self._held is None and not np.any(self._rates_rad_s):
                self._ticks_done = due_ticks
                return
            self._dsp_tick()
            self._ticks_done += 1

    def _dsp_tick(self) -> None:
        config = self._config
        target_rad_s = self._consume_target_rates()
        rates = first_order_step(
            self._rates_rad_s, target_rad_s, config.dsp_period_s, config.response_time_constant_s
        )
        if not np.any(target_rad_s) and np.all(np.abs(rates) < config.rest_threshold_rad_s):
            rates = np.zeros(6)
        self._joints_rad, self._rates_rad_s = clamp_to_joint_limits(
            self._joints_rad + rates * config.dsp_period_s,
            rates,
            self._limits.lower_rad,
            self._limits.upper_rad,
        )

    def _consume_target_rates(self) -> np.ndarray:
        """Target joint rates (rad/s) for this tick; uses up one tick of the held command."""
        if self._held is None:
            return np.zeros(6)
        target = self._resolve(self._held)
        self._held_ticks_left -= 1
        if self._held_ticks_left == 0:
            self._held = None
            self._counters.expired += 1
        return target

    def _resolve(self, command: _HeldCommand) -> np.ndarray:
        if not command.is_cartesian:
            return command.values
        config = self._config
        rates = damped_least_squares(
            self._kinematics.ee_jacobian(self._joints_rad),
            command.values,
            config.dls_damping_max,
            config.dls_singular_threshold,
        )
        return scale_to_speed_limits(rates, self._limits.velocity_rad_s)

    def _hold(self, command: _HeldCommand) -> None:
        self._held = command
        self._held_ticks_left = self._config.expiry_ticks

    def _drop_command(self) -> None:
        self._held = None
        self._held_ticks_left = 0

    def _reject(self) -> None:
        self._drop_command()
        self._counters.rejected += 1

    def _count_deadbanded(self, commanded: np.ndarray, *kept_parts: np.ndarray) -> None:
        """Count the command if the deadband dropped a part of it that was not zero."""
        if np.count_nonzero(np.concatenate(kept_parts)) < np.count_nonzero(commanded):
            self._counters.deadbanded += 1
