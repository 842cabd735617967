"""The paper's image-based visual servo controller on the ellipse features of an apple.

Pure computation: features, poses and time in, camera twists out. The law is
v_cam = -lambda L^+ e (e = s - s*, the paper's 5-DOF controller: the rotation about the optical
axis is left out), with

- L the ellipse interaction matrix (Chaumette 2004) at the current features, the desired ones
  or their mean; the limb plane comes from the depth estimated from the apple's known diameter;
- lambda an adaptive gain (ViSP's vpAdaptiveGain, evaluated on the unscaled velocity
  ||L^+ e||_inf) that grows as the error shrinks, and, because growth alone cannot keep a
  vanishing command above the arm's velocity deadband, a lift that scales a command which the
  arm would ignore up to just above the deadband while the estimated remaining displacement is
  still larger than the hold tolerance (the paper's "increases the velocities incrementally when
  the feature error becomes small");
- an optional secondary task in the null space of the features (as ViSP's
  servoSimuSphere2DCamVelocitySecondaryTask) that moves the camera around the apple onto the
  inspection normal: the five features of a sphere fix only the centre's position relative to
  the camera (rank 3), so without it any camera position on a sphere around the apple gives the
  same image;
- saturation to the arm's linear and angular limits by one common factor (the direction of the
  command is kept).

Frames: ``v_cam`` is the camera's twist in the camera frame, ``v_base`` the tool's twist in the
base frame as the arm takes it (linear velocity of the end-effector origin, angular velocity,
both in base axes). Units: m, rad, s; features in normalised image coordinates.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from server.engine.features import (
    ellipse_interaction_matrix,
    limb_plane,
    project_sphere,
    sphere_center_from_features,
)
from server.engine.spatial import transform_points, twist_transform


class InteractionChoice(enum.StrEnum):
    """Which interaction matrix the law inverts (ViSP vpServo's names)."""

    CURRENT = "current"
    DESIRED = "desired"
    MEAN = "mean"


@dataclass(frozen=True)
class AdaptiveGain:
    """lambda(x) = (l0 - linf) exp(-(slope0 / (l0 - linf)) x) + linf (ViSP vpAdaptiveGain).

    lambda(0) = l0 (1/s) for small errors, lambda(inf) = linf for large ones, slope -slope0 at 0.
    """

    gain_at_zero: float = 4.0
    gain_at_infinity: float = 1.5
    slope_at_zero: float = 30.0

    def __post_init__(self) -> None:
        if not (self.gain_at_zero >= self.gain_at_infinity > 0 and self.slope_at_zero >= 0):
            raise ValueError("adaptive gain needs l0 >= linf > 0 and a non-negative slope")

    def __call__(self, x: float) -> float:
        span = self.gain_at_zero - self.gain_at_infinity
        if span == 0.0:
            return self.gain_at_infinity
        return span * math.exp(-(self.slope_at_zero / span) * x) + self.gain_at_infinity


@dataclass(frozen=True)
class ControllerConfig:
    """The control law's parameters; the defaults are the documented choices."""

    apple_diameter_m: float = 0.076
    """d_A, from the planner's model or configured."""
    inspection_distance_m: float = 0.2
    """Distance (m) from the camera to the apple's centre at the goal."""
    interaction: InteractionChoice = InteractionChoice.CURRENT
    """CURRENT by default: exact for a sphere once the depth is known, and its null space is
    the true one (the mean of two rank-3 matrices with different null spaces is not rank 3, and
    its small singular values amplify noise)."""
    gain: AdaptiveGain = field(default_factory=AdaptiveGain)
    fixed_gain: float | None = None
    """If set, the paper's constant-gain law (no adaptive gain, no deadband lift): the
    baseline that stalls in the deadband."""
    five_dof: bool = True
    """Leave out the rotation about the optical axis (the paper's 5-DOF controller)."""
    secondary_task: bool = True
    """Drive the camera onto the inspection normal in the features' null space."""
    secondary_gain: float = 1.5
    """Gain (1/s) of the secondary task."""
    max_linear_m_s: float = 0.2
    max_angular_rad_s: float = 1.0
    linear_deadband_m_s: float = 0.025
    angular_deadband_rad_s: float = 0.15
    speed_margin: float = 0.97
    """Commands stay this fraction inside the arm's speed limits (its first-order response
    and the Jacobian's change within a tick then never carry the tool past them)."""
    deadband_margin: float = 1.25
    """A lifted part is sent at this multiple of its deadband."""
    hold_tolerance_m: float = 0.002
    """Below this estimated remaining displacement (m) a command is not lifted above the
    deadband: the arm then rests instead of dithering around the goal."""
    hold_tolerance_rad: float = 0.01
    convergence_threshold: float = 1e-4
    """The paper's criterion: sum of squared feature errors (normalised units)."""
    convergence_depth_tolerance_m: float | None = 0.01
    """Beyond the paper: converged also needs the estimated distance to the apple's centre
    within this of the inspection distance (m; None: the paper's criterion alone). The five
    features weigh depth only through the ellipse's moments, which are small numbers: a
    centred 76 mm apple meets 1e-4 from 0.39 m when the inspection distance is 0.2 m. 1 cm is
    what an apple swaying in an 8 km/h wind keeps to for the settling time (5 mm failed 1 in 20
    outdoor-wind runs that way)."""
    settle_s: float = 0.3
    """The criterion must hold this long (s) to count as converged."""
    pinv_rcond: float = 1e-6
    """Singular values below this fraction of the largest are treated as zero."""
    feature_rank: int = 3
    """Singular values kept in L^+: the rank of a sphere's features (see the note)."""

    def __post_init__(self) -> None:
        positive = {
            "apple_diameter_m": self.apple_diameter_m,
            "inspection_distance_m": self.inspection_distance_m,
            "max_linear_m_s": self.max_linear_m_s,
            "max_angular_rad_s": self.max_angular_rad_s,
            "convergence_threshold": self.convergence_threshold,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if self.inspection_distance_m <= self.apple_diameter_m / 2:
            raise ValueError("inspection_distance_m must exceed the apple's radius")
        if self.fixed_gain is not None and not (self.fixed_gain > 0):
            raise ValueError("fixed_gain must be positive")
        tolerance = self.convergence_depth_tolerance_m
        if tolerance is not None and not (math.isfinite(tolerance) and tolerance > 0):
            raise ValueError(f"convergence_depth_tolerance_m must be positive, got {tolerance}")


@dataclass(frozen=True)
class ControlOutput:
    """One evaluation of the law (all arrays are fresh copies)."""

    error: np.ndarray
    """e = s - s* (5,)."""
    error_norm: float
    """Sum of squared feature errors (the paper's convergence measure)."""
    v_cam: np.ndarray
    """Commanded camera twist (6,) in the camera frame, after lift and saturation."""
    v_cam_unscaled: np.ndarray
    """-L^+ e (6,) before any gain: the estimated displacement to the goal (m, rad)."""
    gain: float
    lifted: bool
    """Whether the command was raised above the arm's deadband."""
    saturated: bool
    center_cam_m: np.ndarray
    """Estimated apple centre (m, camera frame) from the features and d_A."""
    depth_error_m: float
    """Estimated distance to the apple's centre minus the inspection distance (m)."""


def desired_features(config: ControllerConfig) -> np.ndarray:
    """s*: the apple centred on the optical axis at the inspection distance, by a real
    projection of the sphere (so that e = s - s* is reachable)."""
    return project_sphere(
        np.array([0.0, 0.0, config.inspection_distance_m]), config.apple_diameter_m / 2
    )


def interaction_matrix(
    features: np.ndarray, center_cam_m: np.ndarray, config: ControllerConfig
) -> np.ndarray:
    """The (5, 6) interaction matrix the law inverts, per ``config.interaction``."""
    radius = config.apple_diameter_m / 2
    current = ellipse_interaction_matrix(features, *limb_plane(center_cam_m, radius))
    if config.interaction is InteractionChoice.CURRENT:
        return current
    desired_center = np.array([0.0, 0.0, config.inspection_distance_m])
    desired = ellipse_interaction_matrix(
        desired_features(config), *limb_plane(desired_center, radius)
    )
    if config.interaction is InteractionChoice.DESIRED:
        return desired
    return 0.5 * (current + desired)


def saturate_twist(twist: np.ndarray, max_linear: float, max_angular: float) -> np.ndarray:
    """Scale a twist by one factor so that neither part exceeds its limit (direction kept)."""
    linear, angular = np.linalg.norm(twist[:3]), np.linalg.norm(twist[3:])
    factor = min(
        1.0,
        max_linear / linear if linear > 0 else math.inf,
        max_angular / angular if angular > 0 else math.inf,
    )
    return np.asarray(twist, dtype=float) * factor


def lift_above_deadband(
    twist: np.ndarray, remaining: np.ndarray, config: ControllerConfig
) -> tuple[np.ndarray, bool]:
    """Scale a twist the arm would ignore entirely so that each part that still has a
    displacement to make (``remaining``: the unscaled estimate, m and rad) passes its deadband by
    ``deadband_margin`` (the larger factor, so an orbit keeps both its translation and its
    rotation), keeping the direction; unchanged if a part already passes its deadband or the
    goal is within the hold tolerance."""
    linear, angular = np.linalg.norm(twist[:3]), np.linalg.norm(twist[3:])
    if linear >= config.linear_deadband_m_s or angular >= config.angular_deadband_rad_s:
        return twist, False
    factors = []
    if linear > 0 and np.linalg.norm(remaining[:3]) > config.hold_tolerance_m:
        factors.append(config.deadband_margin * config.linear_deadband_m_s / linear)
    if angular > 0 and np.linalg.norm(remaining[3:]) > config.hold_tolerance_rad:
        factors.append(config.deadband_margin * config.angular_deadband_rad_s / angular)
    if not factors:
        return twist, False
    return twist * max(factors), True


def truncated_pinv(matrix: np.ndarray, rank: int, rcond: float) -> np.ndarray:
    """Pseudo-inverse keeping at most ``rank`` singular values (and none below rcond times the
    largest). A sphere's features have rank 3; a measured ellipse is never exactly a sphere's
    image, and the tiny extra singular values its noise creates would turn that noise into
    velocities of metres per second."""
    U, sigma, Vt = np.linalg.svd(matrix, full_matrices=False)
    keep = (np.arange(len(sigma)) < rank) & (sigma > rcond * sigma[0])
    inverse = np.where(keep, 1.0 / np.where(keep, sigma, 1.0), 0.0)
    return (Vt.T * inverse) @ U.T


def _masked_pinv(L: np.ndarray, config: ControllerConfig) -> np.ndarray:
    """L^+ as a (6, 5) matrix; with five_dof the wz column is left out (its row of L^+ is 0)."""
    columns = 5 if config.five_dof else 6
    pinv = np.zeros((6, 5))
    pinv[:columns] = truncated_pinv(L[:, :columns], config.feature_rank, config.pinv_rcond)
    return pinv


def secondary_velocity(
    center_cam_m: np.ndarray, normal_cam: np.ndarray, config: ControllerConfig
) -> np.ndarray:
    """Camera twist (6,) that orbits the camera about the apple's centre toward the inspection
    normal (unit vector from the centre toward the desired camera position, camera frame).

    An orbit (v = c x w, omega = w, c the centre) leaves the sphere's image unchanged: it lies in
    the null space of the features. It is built directly rather than by projecting a
    translation, because a projection in mixed units (m and rad) would shrink it to almost
    nothing. Its rate is secondary_gain times the angle (rad) still to turn.
    """
    center = np.asarray(center_cam_m, dtype=float)
    offset = -center / np.linalg.norm(center)
    normal = np.asarray(normal_cam, dtype=float) / np.linalg.norm(normal_cam)
    axis = np.cross(offset, normal)
    sin_angle = np.linalg.norm(axis)
    angle = math.atan2(sin_angle, float(offset @ normal))
    if sin_angle < 1e-12:
        return np.zeros(6)
    omega = config.secondary_gain * angle * axis / sin_angle
    return np.concatenate([np.cross(center, omega), omega])


def _scale_in_command_space(
    v: np.ndarray, remaining: np.ndarray, command_map: np.ndarray, config: ControllerConfig
) -> tuple[np.ndarray, bool, bool]:
    """Lift and saturate the camera twist v where the arm applies its deadband and limits: on
    the commanded twist ``command_map @ v``. Returns (v, lifted, saturated)."""
    commanded = command_map @ v
    lifted = False
    if config.fixed_gain is None:
        raised, lifted = lift_above_deadband(commanded, command_map @ remaining, config)
        if lifted:
            v = v * (np.linalg.norm(raised) / np.linalg.norm(commanded))
            commanded = command_map @ v
    limited = saturate_twist(
        commanded,
        config.speed_margin * config.max_linear_m_s,
        config.speed_margin * config.max_angular_rad_s,
    )
    norm = np.linalg.norm(commanded)
    factor = 1.0 if norm == 0 else float(np.linalg.norm(limited) / norm)
    return v * factor, lifted, factor < 1.0


def compute_control(
    features: np.ndarray,
    config: ControllerConfig,
    normal_cam: np.ndarray | None = None,
    command_map: np.ndarray | None = None,
) -> ControlOutput:
    """Evaluate the law for measured features s (normalised, (5,)).

    ``normal_cam`` is the inspection normal in the camera frame for the secondary task (None:
    no secondary task). ``command_map`` (6x6) maps the camera twist to the twist the arm
    receives, whose parts its deadband and limits apply to (see
    :func:`camera_to_tool_twist_map`; default: the camera is the tool). Raises ValueError for
    non-finite or degenerate features.
    """
    s = np.asarray(features, dtype=float)
    if s.shape != (5,) or not np.all(np.isfinite(s)):
        raise ValueError(f"features must be 5 finite numbers, got {features!r}")
    center = sphere_center_from_features(s, config.apple_diameter_m / 2)
    error = s - desired_features(config)
    L = interaction_matrix(s, center, config)
    pinv = _masked_pinv(L, config)
    unscaled = -pinv @ error
    if config.fixed_gain is not None:
        gain = config.fixed_gain
    else:
        gain = config.gain(float(np.max(np.abs(unscaled))))
    v = gain * unscaled
    remaining = unscaled.copy()
    if config.secondary_task and normal_cam is not None:
        columns = 5 if config.five_dof else 6
        projector = np.eye(6)
        projector[:columns, :columns] -= pinv[:columns] @ L[:, :columns]
        v2 = projector @ secondary_velocity(center, normal_cam, config)
        if config.five_dof:
            v2[5] = 0.0
        v = v + v2
        remaining = remaining + v2 / config.secondary_gain
    command_map = np.eye(6) if command_map is None else np.asarray(command_map, dtype=float)
    v, lifted, saturated = _scale_in_command_space(v, remaining, command_map, config)
    return ControlOutput(
        error=error,
        error_norm=float(error @ error),
        v_cam=v,
        v_cam_unscaled=unscaled,
        gain=float(gain),
        lifted=lifted,
        saturated=saturated,
        center_cam_m=center,
        depth_error_m=float(np.linalg.norm(center) - config.inspection_distance_m),
    )


def camera_to_tool_twist_map(T_base_ee: np.ndarray, T_ee_cam: np.ndarray) -> np.ndarray:
    """The 6x6 matrix taking v_cam to v_base (see :func:`camera_twist_to_tool_twist`)."""
    R = np.zeros((6, 6))
    R[:3, :3] = R[3:, 3:] = T_base_ee[:3, :3]
    return R @ twist_transform(T_ee_cam)


def camera_twist_to_tool_twist(
    v_cam: np.ndarray, T_base_ee: np.ndarray, T_ee_cam: np.ndarray
) -> np.ndarray:
    """v_base: the tool twist the arm's ``in/cartesian_velocity`` takes, from the camera twist.

    The paper's 6x6 transform [[R, S(t) R], [0, R]] of T_ee_cam (the hand-eye transform) moves
    the twist from the camera to the end-effector origin; rotating both parts by R_base_ee then
    expresses it in base axes.
    """
    return camera_to_tool_twist_map(T_base_ee, T_ee_cam) @ np.asarray(v_cam, dtype=float)


def apple_center_base(center_cam_m: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    """The apple's estimated centre in the base frame (m)."""
    return transform_points(T_base_cam, center_cam_m)


@dataclass
class ConvergenceMonitor:
    """The paper's criterion (sum of squared errors < threshold), and the depth within its
    tolerance if one is given, held for the settling time."""

    threshold: float
    settle_s: float
    depth_tolerance_m: float | None = None
    _since_s: float | None = None

    def update(self, error_norm: float, t_s: float, depth_error_m: float = 0.0) -> bool:
        """Feed one error (sum of squares) and depth error (m) at t_s; True once both have
        stayed within bounds for settle_s."""
        within = error_norm < self.threshold and (
            self.depth_tolerance_m is None or abs(depth_error_m) < self.depth_tolerance_m
        )
        if not within:
            self._since_s = None
            return False
        if self._since_s is None:
            self._since_s = t_s
        return t_s - self._since_s >= self.settle_s

    def reset(self) -> None:
        """Forget the history (a new job, or the target was lost)."""
        self._since_s = None
