"""The static description of an orchard scene (immutable) and its posed state at a time t.

All positions are in the robot base frame ``m1n6s200_link_base`` (m), Z up. Colours are BGR in
[0, 1]. A ``SceneSpec`` never changes; wind and light make a ``WorldState`` out of it for a time t.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

AppleVariety = Literal["red", "yellow", "bicolour", "fuji"]


@dataclass(frozen=True)
class DiseaseSpec:
    """Visible disease: dark patches (scab, rot) and holes (insect damage) on the skin."""

    n_patches: int = 4
    patch_radius_rad: float = 0.25
    n_holes: int = 2
    hole_radius_rad: float = 0.08


@dataclass(frozen=True)
class AppleSpec:
    """An apple: a sphere hanging from its stem, which is its pendulum's pivot.

    ``stem_dir`` is the unit vector from the centre to the stem (the stem dimple's pole); the pivot
    is at centre + stem_dir * (radius_m + stem_length_m).
    """

    apple_id: int
    center_m: np.ndarray
    radius_m: float
    variety: AppleVariety = "red"
    stem_dir: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    stem_length_m: float = 0.025
    texture_seed: int = 0
    disease: DiseaseSpec | None = None

    @property
    def pivot_m(self) -> np.ndarray:
        """The stem's attachment point on the branch (m)."""
        return self.center_m + self.stem_dir * (self.radius_m + self.stem_length_m)


@dataclass(frozen=True)
class LeafSpec:
    """A leaf: a planar, pointed-oval blade attached by a petiole at ``pivot_m``.

    At rest the blade's centre is at ``center_m``; ``normal`` is the blade's unit normal and
    ``axis`` the unit midrib direction from the petiole to the tip (perpendicular to normal).
    """

    leaf_id: int
    pivot_m: np.ndarray
    center_m: np.ndarray
    normal: np.ndarray
    axis: np.ndarray
    length_m: float = 0.07
    width_m: float = 0.035
    colour_bgr: tuple[float, float, float] = (0.12, 0.42, 0.18)
    texture_seed: int = 0


@dataclass(frozen=True)
class BranchSpec:
    """A branch as a straight cylinder between two points (m); it does not sway."""

    start_m: np.ndarray
    end_m: np.ndarray
    radius_m: float = 0.012
    colour_bgr: tuple[float, float, float] = (0.16, 0.22, 0.30)


@dataclass(frozen=True)
class SunSpec:
    """Sunlight: direction towards the sun (unit, base frame), direct and ambient intensity, and
    the Blinn-Phong specular strength and exponent of apple skin."""

    direction: np.ndarray = field(default_factory=lambda: np.array([-0.3, -0.5, 0.8]))
    intensity: float = 1.0
    ambient: float = 0.35
    specular: float = 0.6
    shininess: float = 40.0
    shadows: bool = True


@dataclass(frozen=True)
class IlluminationSpec:
    """How light changes over time: clouds that dim the direct sun.

    Clouds arrive on average every ``cloud_interval_s`` (s), each lasting ``cloud_duration_s``,
    dimming the direct light down to ``cloud_min_factor``; 0 interval means constant light.
    """

    cloud_interval_s: float = 0.0
    cloud_duration_s: float = 6.0
    cloud_min_factor: float = 0.4
    seed: int = 0


@dataclass(frozen=True)
class WindSpec:
    """Wind: mean and gust (peak) speed (km/h) along a horizontal direction (unit, base frame).

    Apples and leaves sway as damped pendulums on their stems; ``stiffness`` scales how much a
    given wind displaces them (1 = default orchard foliage).
    """

    mean_speed_kmh: float = 0.0
    gust_speed_kmh: float = 0.0
    direction: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    gust_period_s: float = 4.0
    damping_ratio: float = 0.15
    stiffness: float = 1.0
    seed: int = 0


@dataclass(frozen=True)
class CameraNoiseSpec:
    """Sensor effects: Gaussian read noise (DN, 8-bit), auto-gain towards a target mean level."""

    read_noise_dn: float = 2.0
    auto_gain: bool = True
    target_mean_dn: float = 110.0
    gain_time_constant_s: float = 0.5
    max_gain: float = 4.0
    min_gain: float = 0.25


@dataclass(frozen=True)
class BackgroundSpec:
    """Far foliage and sky: a textured vertical plane ``distance_m`` behind the tree (m)."""

    distance_m: float = 6.0
    sky_fraction: float = 0.35
    indoor: bool = False
    seed: int = 0


@dataclass(frozen=True)
class SceneSpec:
    """Everything the simulated camera can see, at rest."""

    apples: tuple[AppleSpec, ...]
    leaves: tuple[LeafSpec, ...] = ()
    branches: tuple[BranchSpec, ...] = ()
    sun: SunSpec = field(default_factory=SunSpec)
    illumination: IlluminationSpec = field(default_factory=IlluminationSpec)
    wind: WindSpec = field(default_factory=WindSpec)
    noise: CameraNoiseSpec = field(default_factory=CameraNoiseSpec)
    background: BackgroundSpec = field(default_factory=BackgroundSpec)
    seed: int = 0

    def apple(self, apple_id: int) -> AppleSpec:
        """The apple with this id (KeyError if there is none)."""
        for apple in self.apples:
            if apple.apple_id == apple_id:
                return apple
        raise KeyError(f"no apple with id {apple_id}")


@dataclass(frozen=True)
class WorldState:
    """The scene posed at time ``t_s``: where every apple and leaf is, and how bright the sun is.

    ``apple_rotations`` / ``leaf_rotations`` (3x3) rotate each object about its pivot from its
    rest pose; centres are the posed positions (m, base frame).
    """

    t_s: float
    apple_centers_m: np.ndarray
    apple_rotations: np.ndarray
    leaf_centers_m: np.ndarray
    leaf_rotations: np.ndarray
    sun_factor: float = 1.0
    wind_speed_kmh: float = 0.0


def rest_state(scene: SceneSpec, t_s: float = 0.0) -> WorldState:
    """The scene with no wind and full sun."""
    n_apples, n_leaves = len(scene.apples), len(scene.leaves)
    return WorldState(
        t_s=t_s,
        apple_centers_m=np.array([a.center_m for a in scene.apples]).reshape(n_apples, 3),
        apple_rotations=np.tile(np.eye(3), (n_apples, 1, 1)),
        leaf_centers_m=np.array([leaf.center_m for leaf in scene.leaves]).reshape(n_leaves, 3),
        leaf_rotations=np.tile(np.eye(3), (n_leaves, 1, 1)),
    )


LEAF_OUTLINE_POINTS = 16


def leaf_outline_local(length_m: float, width_m: float, n_points: int = LEAF_OUTLINE_POINTS):
    """Pointed-oval leaf outline in the blade's own 2-D frame (along midrib, across), in m.

    The half-width at s in [-1, 1] along the midrib is (w/2) * (1 - s^2)^0.8 * (1 - 0.25 s),
    a slightly egg-shaped blade with pointed ends; the petiole end is at s = -1.
    """
    half = n_points // 2
    s = np.cos(np.linspace(np.pi, 0.0, half + 1))
    half_width = 0.5 * width_m * np.clip(1.0 - s * s, 0.0, None) ** 0.8 * (1.0 - 0.25 * s)
    along = 0.5 * length_m * np.concatenate([s, s[-2:0:-1]])
    across = np.concatenate([half_width, -half_width[-2:0:-1]])
    return np.column_stack([along, across])


def leaf_polygon_m(leaf: LeafSpec, center_m: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The posed leaf outline as 3-D points (n, 3) in the base frame (m).

    ``center_m`` and ``rotation`` come from a :class:`WorldState` (the rest pose rotated about the
    pivot); the outline lies in the plane through the centre spanned by axis and normal x axis.
    """
    axis = rotation @ leaf.axis
    across = rotation @ np.cross(leaf.normal, leaf.axis)
    local = leaf_outline_local(leaf.length_m, leaf.width_m)
    return center_m + local[:, :1] * axis + local[:, 1:2] * across
