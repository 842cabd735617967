"""Wind and light over time: turns a static SceneSpec into the WorldState at any time t.

Wind is a gusty speed signal along ``WindSpec.direction``: the mean speed plus slow gusts (a few
incommensurate sinusoids around ``gust_period_s``) and faster turbulence, peaking near the gust
speed. Gusts travel downwind with the mean wind, so objects further downwind feel them later.
Every apple and leaf is a damped two-axis small-angle pendulum about its pivot, driven by drag
proportional to the squared speed; leaves also flutter (an oscillating force along their normal).
At t = 0 everything hangs at rest and the wind starts, as if the camera switched on in a lull.

The pendulums are integrated with an exact zero-order-hold discretisation on a fixed 2 ms grid
from t = 0, so a state depends only on t, never on how often or in which order it was asked for.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from server.hardware.orchard.scene import SceneSpec, WindSpec, WorldState

STEP_S = 0.002
"""Integration step (s) of the pendulum grid."""
BLOCK_STEPS = 250
"""Wind forcing is evaluated for whole blocks of steps, always the same blocks, so that every
step's forcing comes out bit-identical whatever the query pattern."""
CHECKPOINT_STEPS = 20 * BLOCK_STEPS
"""The pendulum state is remembered every 10 s of simulated time, so going back in time resumes
from a checkpoint instead of from 0."""

REFERENCE_SPEED_KMH = 25.6
"""The gust speed of the paper's field day (km/h): sway amplitudes below are quoted at it."""
APPLE_SWAY_AT_REFERENCE_M = (0.0055, 0.011)
"""Range of an apple's static downwind displacement (m) in a steady reference-speed wind; gusts
and resonance add to it, giving the few mm to ~1.5 cm seen on apples in a breeze."""
LEAF_SWAY_AT_REFERENCE_M = (0.02, 0.04)
"""Range of a leaf's static displacement (m) at the reference speed: leaves are far lighter."""
APPLE_NATURAL_FREQUENCY_HZ = (1.2, 2.2)
"""Apple on stem and spur: a pendulum a few cm long, stiffened by the spur (Hz)."""
LEAF_NATURAL_FREQUENCY_HZ = (2.5, 5.0)
"""Leaf on its petiole (Hz)."""
LEAF_FLUTTER_RATIO = 0.5
"""Amplitude of a leaf's fluttering force relative to its mean drag."""
LEAF_FLUTTER_FREQUENCY_FACTOR = (1.4, 2.4)
"""A leaf flutters at this multiple of its natural frequency (kept off resonance)."""
LEAF_EDGE_ON_DRAG = 0.3
"""Drag of a leaf seen edge-on by the wind, relative to face-on."""
GUST_SHARE = 0.85
"""Share of the gust excess (gust - mean speed) carried by slow gusts; the rest is turbulence."""
GUST_PERIOD_FACTORS = ((1.0, 1.0), (1.5, 1.9), (0.45, 0.6))
"""Ranges of the gust components' periods relative to ``gust_period_s``."""
GUST_WEIGHTS = (1.0, 0.6, 0.4)
TURBULENCE_PERIOD_RANGE_S = (0.3, 1.2)
TURBULENCE_COMPONENTS = 4
MIN_GUST_TRAVEL_SPEED_M_S = 1.0
"""Gusts travel at the mean wind speed, but never slower than this (m/s)."""
CLOUD_EDGE_SHARE = 0.3
"""Share of a cloud's duration spent dimming (and again brightening) the sun."""

_WIND_STREAM = 1
_CLOUD_STREAM = 2


def _stream_rng(scene_seed: int, spec_seed: int, stream: int) -> np.random.Generator:
    """An independent random stream per purpose, fixed by the scene's and the spec's seeds."""
    return np.random.default_rng(np.random.SeedSequence([scene_seed, spec_seed, stream]))


class GustyWind:
    """Wind speed (km/h) felt at a set of sites: shared gusts that reach each site with a delay,
    plus turbulence with site-specific phases.

    The speed is mean + sum_k A_k sin(w_k t + phase_sk), clipped at 0; the amplitudes sum to
    gust - mean, so the speed never exceeds the gust speed and peaks close to it.
    """

    def __init__(self, wind: WindSpec, gust_delays_s: np.ndarray, rng: np.random.Generator):
        if wind.gust_period_s <= 0.0:
            raise ValueError(f"gust_period_s must be positive, got {wind.gust_period_s}")
        n_sites = len(gust_delays_s)
        excess_kmh = max(wind.gust_speed_kmh - wind.mean_speed_kmh, 0.0)
        gust_periods = np.array([wind.gust_period_s * rng.uniform(*r) for r in GUST_PERIOD_FACTORS])
        gust_weights = np.array(GUST_WEIGHTS) / np.sum(GUST_WEIGHTS)
        turbulence_periods = rng.uniform(*TURBULENCE_PERIOD_RANGE_S, TURBULENCE_COMPONENTS)
        turbulence_weights = np.full(TURBULENCE_COMPONENTS, 1.0 / TURBULENCE_COMPONENTS)
        gust_frequencies = 2.0 * np.pi / gust_periods
        turbulence_frequencies = 2.0 * np.pi / turbulence_periods
        gust_phases = rng.uniform(0.0, 2.0 * np.pi, len(gust_periods))
        self.mean_kmh = float(wind.mean_speed_kmh)
        self.frequencies_rad_s = np.concatenate([gust_frequencies, turbulence_frequencies])
        self.amplitudes_kmh = excess_kmh * np.concatenate(
            [GUST_SHARE * gust_weights, (1.0 - GUST_SHARE) * turbulence_weights]
        )
        self.phases_rad = np.concatenate(
            [
                gust_phases[None, :] - gust_frequencies[None, :] * gust_delays_s[:, None],
                rng.uniform(0.0, 2.0 * np.pi, (n_sites, TURBULENCE_COMPONENTS)),
            ],
            axis=1,
        )

    def speed_kmh(self, times_s: np.ndarray) -> np.ndarray:
        """Speed (S, n_sites) in km/h at the times (S,) in s.

        Uses sin(w t + p) = sin(w t) cos p + cos(w t) sin p, so only S x K sines are evaluated,
        accumulated component by component in a fixed order (bit-reproducible)."""
        times = np.asarray(times_s, dtype=float)
        sin_wt = np.sin(times[:, None] * self.frequencies_rad_s)
        cos_wt = np.cos(times[:, None] * self.frequencies_rad_s)
        weighted_cos = self.amplitudes_kmh * np.cos(self.phases_rad)
        weighted_sin = self.amplitudes_kmh * np.sin(self.phases_rad)
        speed = np.full((len(times), self.phases_rad.shape[0]), self.mean_kmh)
        for k in range(len(self.frequencies_rad_s)):
            speed += (
                sin_wt[:, k, None] * weighted_cos[:, k] + cos_wt[:, k, None] * weighted_sin[:, k]
            )
        return np.maximum(speed, 0.0)

    def reference_speed_kmh(self, t_s: float) -> float:
        """Speed (km/h) at site 0, the reference point, at t_s (s)."""
        angles = t_s * self.frequencies_rad_s + self.phases_rad[0]
        return float(max(self.mean_kmh + np.sin(angles) @ self.amplitudes_kmh, 0.0))


class CloudCover:
    """Clouds passing the sun: Poisson arrivals, each a smooth dip of the direct light down to
    ``cloud_min_factor`` lasting ``cloud_duration_s``; overlapping clouds do not dim further."""

    def __init__(self, scene: SceneSpec):
        spec = scene.illumination
        if spec.cloud_interval_s > 0.0 and spec.cloud_duration_s <= 0.0:
            raise ValueError("cloud_duration_s must be positive when clouds are enabled")
        if not 0.0 <= spec.cloud_min_factor <= 1.0:
            raise ValueError(f"cloud_min_factor must be in [0, 1], got {spec.cloud_min_factor}")
        self._interval_s = spec.cloud_interval_s
        self._duration_s = spec.cloud_duration_s
        self._depth = 1.0 - spec.cloud_min_factor
        self._rng = _stream_rng(scene.seed, spec.seed, _CLOUD_STREAM)
        self._arrivals_s: list[float] = []

    def sun_factor(self, t_s: float) -> float:
        """Direct-sun multiplier in [cloud_min_factor, 1] at t_s (s)."""
        if self._interval_s <= 0.0:
            return 1.0
        self._draw_arrivals_until(t_s)
        first = bisect.bisect_right(self._arrivals_s, t_s - self._duration_s)
        last = bisect.bisect_right(self._arrivals_s, t_s)
        cover = max(
            (self._dip((t_s - start) / self._duration_s) for start in self._arrivals_s[first:last]),
            default=0.0,
        )
        return 1.0 - self._depth * cover

    def _draw_arrivals_until(self, t_s: float) -> None:
        """Extend the arrival sequence past t_s; drawing in order keeps it query-independent."""
        while not self._arrivals_s or self._arrivals_s[-1] <= t_s:
            previous = self._arrivals_s[-1] if self._arrivals_s else 0.0
            self._arrivals_s.append(previous + float(self._rng.exponential(self._interval_s)))

    @staticmethod
    def _dip(phase: float) -> float:
        """Cloud cover in [0, 1] at phase in [0, 1] of its passage: smoothstep edges, flat core."""
        edge = min(max(min(phase, 1.0 - phase) / CLOUD_EDGE_SHARE, 0.0), 1.0)
        return edge * edge * (3.0 - 2.0 * edge)


@dataclass(frozen=True)
class _ModalStep:
    """Exact step of x'' + 2 s x' + w^2 x = u (s = zeta w) with u held over the step, written in
    the modal coordinate q = x' + (s + i wd) x, wd = w sqrt(1 - zeta^2), for which q' = l q + u
    with l = -s + i wd: one complex multiply-add per step, and x = Im(q) / wd."""

    growth: np.ndarray
    gain: np.ndarray

    @classmethod
    def over(cls, natural_rad_s: np.ndarray, damping_ratio: float, dt_s: float) -> _ModalStep:
        """q(t + dt) = exp(l dt) q(t) + (exp(l dt) - 1) / l u, per pendulum axis."""
        eigenvalue = _eigenvalue(natural_rad_s, damping_ratio)
        growth = np.exp(eigenvalue * dt_s)
        return cls(growth=growth, gain=(growth - 1.0) / eigenvalue)

    def step(self, modal: np.ndarray, accel: np.ndarray) -> np.ndarray:
        """Advance the modal state under the held forcing accel (rad/s^2)."""
        return self.growth * modal + self.gain * accel


def _eigenvalue(natural_rad_s: np.ndarray, damping_ratio: float) -> np.ndarray:
    """The oscillating eigenvalue -zeta w + i w sqrt(1 - zeta^2) (1/s) of each pendulum axis."""
    damped = natural_rad_s * np.sqrt(1.0 - damping_ratio * damping_ratio)
    return -damping_ratio * natural_rad_s + 1j * damped


def _perpendicular_axes(arms: np.ndarray) -> np.ndarray:
    """Two unit axes (N, 2, 3) perpendicular to each unit arm (N, 3): the pendulum's swing axes."""
    reference = np.where(
        (np.abs(arms[:, 2]) < 0.9)[:, None], np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    )
    first = np.cross(arms, reference)
    first /= np.linalg.norm(first, axis=1, keepdims=True)
    return np.stack([first, np.cross(arms, first)], axis=1)


def _unit_arms(pivots: np.ndarray, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit pivot-to-centre directions (N, 3) and arm lengths (N,) in m."""
    arms = centers - pivots
    lengths = np.linalg.norm(arms, axis=1)
    if np.any(lengths < 1e-6):
        raise ValueError("every apple and leaf needs its centre away from its pivot")
    return arms / lengths[:, None], lengths


class OrchardDynamics:
    """The posed scene at any time: wind sway of apples and leaves, and cloud-dimmed sunlight."""

    def __init__(self, scene: SceneSpec):
        wind = scene.wind
        if not 0.0 <= wind.damping_ratio < 1.0:
            raise ValueError(f"damping_ratio must be in [0, 1), got {wind.damping_ratio}")
        if wind.stiffness <= 0.0:
            raise ValueError(f"stiffness must be positive, got {wind.stiffness}")
        self.scene = scene
        self.damping_ratio = float(wind.damping_ratio)
        self._clouds = CloudCover(scene)
        self._n_apples = len(scene.apples)
        pivots = np.array(
            [a.pivot_m for a in scene.apples] + [leaf.pivot_m for leaf in scene.leaves]
        ).reshape(-1, 3)
        self._rest_centers = np.array(
            [a.center_m for a in scene.apples] + [leaf.center_m for leaf in scene.leaves]
        ).reshape(-1, 3)
        self._arm_vectors = self._rest_centers - pivots
        self._setup_sway(scene, pivots, _stream_rng(scene.seed, wind.seed, _WIND_STREAM))
        self._one_grid_step = _ModalStep.over(self._natural_per_axis, self.damping_ratio, STEP_S)
        self._damped_per_axis = _eigenvalue(self._natural_per_axis, self.damping_ratio).imag
        self._checkpoints = {0: np.zeros(len(self._natural_per_axis), dtype=complex)}
        self._reset_to_checkpoint(0)

    @property
    def apple_natural_frequency_hz(self) -> np.ndarray:
        """Undamped natural frequency (Hz) of each apple's pendulum, in scene order."""
        return self._natural_rad_s[: self._n_apples] / (2.0 * np.pi)

    @property
    def leaf_natural_frequency_hz(self) -> np.ndarray:
        """Undamped natural frequency (Hz) of each leaf's pendulum, in scene order."""
        return self._natural_rad_s[self._n_apples :] / (2.0 * np.pi)

    def wind_speed_kmh(self, t_s: float) -> float:
        """Wind speed (km/h) at the scene's reference point (the centroid of its objects)."""
        return self._wind.reference_speed_kmh(t_s)

    def sun_factor(self, t_s: float) -> float:
        """Direct-sun multiplier in [cloud_min_factor, 1] at t_s (s)."""
        return self._clouds.sun_factor(t_s)

    def state_at(self, t_s: float) -> WorldState:
        """The scene posed at t_s >= 0 (s)."""
        if t_s < 0.0:
            raise ValueError(f"the world starts at t = 0, got t_s={t_s}")
        grid_step = int(np.floor(t_s / STEP_S))
        self._advance_to(grid_step)
        remainder_s = max(t_s - grid_step * STEP_S, 0.0)
        partial = _ModalStep.over(self._natural_per_axis, self.damping_ratio, remainder_s)
        modal = partial.step(self._modal, self._accel_block(grid_step)[grid_step % BLOCK_STEPS])
        return self._pose(t_s, modal.imag / self._damped_per_axis)

    def _setup_sway(self, scene: SceneSpec, pivots: np.ndarray, rng: np.random.Generator) -> None:
        """Per-object pendulum parameters and the per-axis gains of drag and flutter."""
        wind = scene.wind
        n_apples, n_leaves = self._n_apples, len(scene.leaves)
        direction = np.asarray(wind.direction, dtype=float)
        if np.linalg.norm(direction) < 1e-9:
            raise ValueError("wind direction must be a non-zero vector")
        direction = direction / np.linalg.norm(direction)
        arms, lengths = _unit_arms(pivots, self._rest_centers)
        self._swing_axes = _perpendicular_axes(arms)
        frequencies_hz = np.concatenate(
            [
                rng.uniform(*APPLE_NATURAL_FREQUENCY_HZ, n_apples),
                rng.uniform(*LEAF_NATURAL_FREQUENCY_HZ, n_leaves),
            ]
        )
        self._natural_rad_s = 2.0 * np.pi * frequencies_hz
        sway_m = np.concatenate(
            [
                rng.uniform(*APPLE_SWAY_AT_REFERENCE_M, n_apples),
                rng.uniform(*LEAF_SWAY_AT_REFERENCE_M, n_leaves),
            ]
        )
        normals = np.array([leaf.normal for leaf in scene.leaves], dtype=float).reshape(-1, 3)
        drag_share = np.concatenate(
            [
                np.ones(n_apples),
                LEAF_EDGE_ON_DRAG + (1.0 - LEAF_EDGE_ON_DRAG) * abs(normals @ direction),
            ]
        )
        # Angular acceleration at the reference speed giving the static sway: w^2 * sway / L.
        reference_accel = self._natural_rad_s**2 * sway_m / lengths / wind.stiffness
        self._drag_gain = self._project_on_axes(
            np.cross(arms, direction) * (reference_accel * drag_share)[:, None]
        )
        self._flutter_gain = self._project_on_axes(
            np.cross(arms[n_apples:], normals)
            * (LEAF_FLUTTER_RATIO * reference_accel[n_apples:])[:, None],
            first=n_apples,
        )
        self._flutter_rad_s = self._natural_rad_s[n_apples:] * rng.uniform(
            *LEAF_FLUTTER_FREQUENCY_FACTOR, n_leaves
        )
        self._flutter_phase = rng.uniform(0.0, 2.0 * np.pi, n_leaves)
        self._natural_per_axis = np.repeat(self._natural_rad_s, 2)
        self._wind = GustyWind(wind, self._gust_delays_s(wind, direction), rng)

    def _project_on_axes(self, vectors: np.ndarray, first: int = 0) -> np.ndarray:
        """Components (n, 2) of torque-direction vectors (n, 3) on the swing axes of objects
        ``first`` .. ``first + n``."""
        return np.einsum("nj,naj->na", vectors, self._swing_axes[first : first + len(vectors)])

    def _gust_delays_s(self, wind: WindSpec, direction: np.ndarray) -> np.ndarray:
        """Arrival delay (s) of a gust at the reference point (row 0) and at every object."""
        if len(self._rest_centers) == 0:
            return np.zeros(1)
        downwind_m = (self._rest_centers - self._rest_centers.mean(axis=0)) @ direction
        travel_m_s = max(wind.mean_speed_kmh / 3.6, MIN_GUST_TRAVEL_SPEED_M_S)
        return np.concatenate([[0.0], downwind_m / travel_m_s])

    def _reset_to_checkpoint(self, step: int) -> None:
        """Restart the integration from the modal state stored at ``step`` (0: all at rest)."""
        self._modal = self._checkpoints[step]
        self._grid_step = step
        self._block_index = -1

    def _advance_to(self, target_step: int) -> None:
        """Integrate the grid state forward to ``target_step``, first rewinding if it is past."""
        if target_step < self._grid_step:
            self._reset_to_checkpoint((target_step // CHECKPOINT_STEPS) * CHECKPOINT_STEPS)
        one_step = self._one_grid_step
        while self._grid_step < target_step:
            block_start = (self._grid_step // BLOCK_STEPS) * BLOCK_STEPS
            block_end = min(target_step, block_start + BLOCK_STEPS)
            accel = self._accel_block(self._grid_step)
            modal = self._modal
            for row in accel[self._grid_step - block_start : block_end - block_start]:
                modal = one_step.growth * modal + one_step.gain * row
            self._modal, self._grid_step = modal, block_end
            if block_end % CHECKPOINT_STEPS == 0:
                self._checkpoints[block_end] = modal

    def _accel_block(self, step: int) -> np.ndarray:
        """Wind forcing (BLOCK_STEPS, 2 N) in rad/s^2 of the block holding grid step ``step``."""
        block = step // BLOCK_STEPS
        if block != self._block_index:
            self._block_accel = self._block_forcing(block)
            self._block_index = block
        return self._block_accel

    def _block_forcing(self, block: int) -> np.ndarray:
        """Forcing (BLOCK_STEPS, 2 N) of every pendulum axis over one block of steps."""
        times_s = (block * BLOCK_STEPS + np.arange(BLOCK_STEPS)) * STEP_S
        relative_sq = (self._wind.speed_kmh(times_s)[:, 1:] / REFERENCE_SPEED_KMH) ** 2
        accel = relative_sq[:, :, None] * self._drag_gain[None, :, :]
        flutter = np.sin(times_s[:, None] * self._flutter_rad_s + self._flutter_phase)
        accel[:, self._n_apples :, :] += (
            relative_sq[:, self._n_apples :, None] * flutter[:, :, None] * self._flutter_gain
        )
        return accel.reshape(BLOCK_STEPS, -1)

    def _pose(self, t_s: float, angle_per_axis: np.ndarray) -> WorldState:
        """Rotate every object about its pivot by its swing angles (Rodrigues, exact at 0)."""
        rotation_vectors = np.einsum("na,naj->nj", angle_per_axis.reshape(-1, 2), self._swing_axes)
        rotations = _rotation_matrices(rotation_vectors)
        swung = np.einsum("nij,nj->ni", rotations, self._arm_vectors) - self._arm_vectors
        centers = self._rest_centers + swung
        n = self._n_apples
        return WorldState(
            t_s=t_s,
            apple_centers_m=centers[:n],
            apple_rotations=rotations[:n],
            leaf_centers_m=centers[n:],
            leaf_rotations=rotations[n:],
            sun_factor=self.sun_factor(t_s),
            wind_speed_kmh=self.wind_speed_kmh(t_s),
        )


def _rotation_matrices(rotation_vectors: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3) (rad): I + a K + b K^2 with
    a = sin(t)/t, b = (1 - cos t)/t^2 in cancellation-free form; K = 0 gives I exactly."""
    angles = np.linalg.norm(rotation_vectors, axis=1)
    swinging = angles > 0.0
    safe = np.where(swinging, angles, 1.0)
    a = np.where(swinging, np.sin(safe) / safe, 1.0)
    b = np.where(swinging, 2.0 * np.sin(0.5 * safe) ** 2 / (safe * safe), 0.5)
    skew = np.zeros((len(rotation_vectors), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -rotation_vectors[:, 2], rotation_vectors[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = rotation_vectors[:, 2], -rotation_vectors[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -rotation_vectors[:, 1], rotation_vectors[:, 0]
    return np.eye(3) + a[:, None, None] * skew + b[:, None, None] * (skew @ skew)
