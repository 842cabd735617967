"""Procedural, seeded orchard content, so that a scenario names a few apples and a seed instead of
listing every leaf: foliage (limbs, fruiting spurs, leaf clusters), neighbouring apples, and a leaf
placed to hide a chosen share of a target apple from a given camera pose.

Every function is a pure function of its arguments (its randomness comes from ``seed``), and raises
ValueError when it cannot satisfy its constraints rather than returning something that breaks them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from server.engine.camera import CameraIntrinsics
from server.engine.spatial import rotation_from_axis_angle
from server.hardware.orchard.scene import (
    AppleSpec,
    AppleVariety,
    BranchSpec,
    LeafSpec,
    SceneSpec,
    leaf_outline_local,
    rest_state,
)
from server.hardware.orchard.truth import compute_truth

UP = np.array([0.0, 0.0, 1.0])

LEAF_LENGTH_RANGE_M = (0.06, 0.10)
LEAF_WIDTH_RANGE_M = (0.03, 0.05)
LEAF_ASPECT_RANGE = (0.42, 0.58)
"""Width / length of an apple leaf blade."""
PETIOLE_LENGTH_RANGE_M = (0.01, 0.03)
LEAF_GREEN_BGR = (0.12, 0.42, 0.18)
LEAVES_PER_CLUSTER = 5
"""Average number of leaves per cluster (a spur rosette or a bud on a limb)."""
CLUSTER_JITTER_M = 0.012
"""How far apart (m) the petioles of one cluster sit."""
APPLE_LEAF_GAP_M = 0.004
"""Minimum clearance (m) between a leaf blade and any apple at rest."""

LIMB_RADIUS_RANGE_M = (0.012, 0.022)
SPUR_RADIUS_RANGE_M = (0.003, 0.005)
SPUR_SLANT = 0.8
"""A spur joins its limb up to this many spur lengths away from the point nearest its apple."""
LIMB_MAX_ELEVATION_RAD = np.radians(35.0)
BARK_BGR = (0.19, 0.21, 0.245)
"""Grey-brown apple bark (BGR albedo): real bark is far less saturated than the fruit."""
LIMB_CLEARANCE_RANGE_M = (0.04, 0.09)
"""Height (m) of a limb above the stems of the apples it carries."""
LIMB_LATERAL_OFFSET_M = 0.08
LIMB_SEARCH_WIDENING_ATTEMPTS = 50
"""Every this many failed attempts, limbs may sit one more clearance/offset range further off."""
LIMB_OVERHANG_RANGE_M = (0.12, 0.30)
"""How far (m) a limb extends beyond its outermost apples."""
BARE_LIMB_DISTANCE_RANGE_M = (0.10, 0.30)
BARE_LIMB_LENGTH_RANGE_M = (0.30, 0.80)
APPLE_BRANCH_GAP_M = 0.005
"""Minimum clearance (m) between a branch and an apple other than through its own stem."""

CLEAR_VIEW_MARGIN_M = 0.015
"""Default widening (m) of the kept-clear viewing cone around the target apple."""
MAX_ATTEMPTS = 200

OCCLUDER_LENGTH_RANGE_M = (0.09, 0.12)
"""The occluder is a large leaf (apple leaves grow to 12 cm x 6 cm): hiding most of an apple's
outline from close in front of it takes one."""
OCCLUDER_WIDTH_RANGE_M = (0.04, 0.06)
OCCLUDER_MIN_GAP_M = 0.01
"""The occluding leaf stays at least this far (m) in front of the target apple's surface."""
OCCLUDER_MAX_TILT_RAD = 0.35
OCCLUDER_MIN_CAMERA_DISTANCE_M = 0.05
OCCLUDER_DEPTH_STEP_M = 0.01
"""Each depth at which no slide hides enough moves the occluder this far (m) towards the camera,
where it looks bigger."""
OCCLUDER_SLIDE_SAMPLES = 17
"""Sideways slides tried at each depth to find the one hiding most of the outline: centred on the
apple a blade hides its middle, not its rim."""
OCCLUDER_MAX_MIDRIB_TWIST_RAD = 0.3
"""The occluder's midrib lies within this angle of the rim's tangent, so the blade's long edge
runs along the outline it hides."""
OCCLUDER_TOLERANCE = 0.01
"""Share of the outline by which the centred blade must overshoot the requested fraction."""
OCCLUDER_BISECTION_STEPS = 40
OCCLUDER_PETIOLE_M = 0.02

DISTRACTOR_RADIUS_RANGE_M = (0.030, 0.045)
DISTRACTOR_SPREAD_M = 0.20
DISTRACTOR_GAP_M = 0.01
DISTRACTOR_STEM_LENGTH_RANGE_M = (0.015, 0.035)
DISTRACTOR_MAX_STEM_TILT_RAD = 0.4
VARIETIES: tuple[AppleVariety, ...] = ("red", "yellow", "bicolour")


NEAR_FIELD_CLEARANCE_M = 0.25
"""Least distance (m) from the camera's start position to any branch's surface."""

CANOPY_DEPTH_FLATTENING = 0.75
"""Share of a neighbour's offset along the viewing axis that is removed (see _canopy_offset)."""


@dataclass(frozen=True)
class ViewCone:
    """The cone from a camera position (m) to a sphere (centre m, radius m widened by a margin):
    whatever lies inside it and in front of the sphere's centre could hide part of its outline."""

    apex_m: np.ndarray
    target_m: np.ndarray
    radius_m: float

    def __post_init__(self) -> None:
        if np.linalg.norm(self.target_m - self.apex_m) <= self.radius_m:
            raise ValueError("the camera position is inside the kept-clear sphere")

    def intrudes(self, points_m: np.ndarray, thickness_m: float = 0.0) -> bool:
        """Whether any point (n, 3), thickened to a ball of ``thickness_m``, reaches into the
        cone between the apex and the plane through the sphere centre."""
        offset = self.target_m - self.apex_m
        distance = float(np.linalg.norm(offset))
        axis = offset / distance
        sin_half = self.radius_m / distance
        cos_half = np.sqrt(1.0 - sin_half * sin_half)
        relative = np.asarray(points_m, dtype=float).reshape(-1, 3) - self.apex_m
        along = relative @ axis
        radial = np.linalg.norm(relative - along[:, None] * axis, axis=1)
        outside_by = radial * cos_half - along * sin_half
        return bool(
            np.any((outside_by < thickness_m) & (along > -thickness_m) & (along < distance))
        )


def grow_foliage(
    apples: Sequence[AppleSpec],
    n_leaves: int,
    n_branches: int,
    seed: int,
    *,
    first_leaf_id: int = 0,
    leaf_length_range_m: tuple[float, float] = LEAF_LENGTH_RANGE_M,
    leaf_width_range_m: tuple[float, float] = LEAF_WIDTH_RANGE_M,
    clear_view_from: np.ndarray | None = None,
    clear_target_id: int | None = None,
    clear_margin_m: float = CLEAR_VIEW_MARGIN_M,
) -> tuple[tuple[LeafSpec, ...], tuple[BranchSpec, ...]]:
    """Limbs, fruiting spurs and leaf clusters around ``apples``.

    ``n_branches`` limbs carry the apples: each apple's stem pivot is joined to its limb by a thin
    spur ending exactly at the pivot, so the returned branches are the limbs followed by one spur
    per apple (none at all when ``n_branches`` is 0). Leaves grow in clusters on spur rosettes
    around the pivots and on buds along the limbs, on short petioles, with random orientations
    (facing mostly upwards), sizes and shades of green; no blade touches an apple at rest.

    With ``clear_view_from`` (camera position, m) and ``clear_target_id``, no leaf or branch
    enters the cone from that position to the target apple (widened by ``clear_margin_m``), so
    the target starts unoccluded. Spurs are exempt when their apple itself is in that cone: the
    target's (its stem is part of it: seen from above its pivot, the spur must cross the outline),
    and any apple placed in front of the target, which hides it anyway.
    """
    if not apples:
        raise ValueError("foliage grows around apples: give at least one")
    if n_leaves < 0 or n_branches < 0:
        raise ValueError("n_leaves and n_branches must be non-negative")
    if (clear_view_from is None) != (clear_target_id is None):
        raise ValueError("clear_view_from and clear_target_id go together")
    cone = None
    exempt_spur_ids: set[int] = set()
    if clear_view_from is not None:
        target = next((a for a in apples if a.apple_id == clear_target_id), None)
        if target is None:
            raise KeyError(f"no apple with id {clear_target_id}")
        cone = ViewCone(
            np.asarray(clear_view_from, dtype=float),
            np.asarray(target.center_m, dtype=float),
            target.radius_m + clear_margin_m,
        )
        exempt_spur_ids = {a.apple_id for a in apples if cone.intrudes(a.center_m, a.radius_m)}
    rng = np.random.default_rng(seed)
    limbs, spurs = _grow_branches(apples, n_branches, rng, cone, exempt_spur_ids)
    anchors = _leaf_anchors(apples, limbs, n_leaves, rng)
    sizes = (leaf_length_range_m, leaf_width_range_m)
    leaves = tuple(
        _grow_leaf(first_leaf_id + i, anchors, apples, sizes, rng, cone) for i in range(n_leaves)
    )
    return leaves, tuple(limbs) + tuple(spurs)


@dataclass(frozen=True)
class _Anchor:
    """Where a leaf cluster sprouts (m) and the general direction its leaves point (unit)."""

    position_m: np.ndarray
    outward: np.ndarray


def _unit(vector: np.ndarray) -> np.ndarray:
    return vector / np.linalg.norm(vector)


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    return _unit(rng.standard_normal(3))


def _horizontal_direction(rng: np.random.Generator, max_elevation_rad: float) -> np.ndarray:
    """A random direction whose elevation from the horizontal is at most max_elevation_rad."""
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    elevation = rng.uniform(-max_elevation_rad, max_elevation_rad)
    return np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ]
    )


def _perpendicular(direction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random unit vector perpendicular to a unit direction."""
    vector = rng.standard_normal(3)
    return _unit(vector - (vector @ direction) * direction)


def _segment_distance(points_m: np.ndarray, start_m: np.ndarray, end_m: np.ndarray) -> np.ndarray:
    """Distance (m) from points (n, 3) to the segment start-end."""
    span = end_m - start_m
    along = np.clip((points_m - start_m) @ span / (span @ span), 0.0, 1.0)
    return np.linalg.norm(points_m - (start_m + along[:, None] * span), axis=1)


def _segment_samples(
    start_m: np.ndarray, end_m: np.ndarray, spacing_m: float = 0.005
) -> np.ndarray:
    """Points (n, 3) along a segment, at most ``spacing_m`` apart, both ends included."""
    count = max(int(np.ceil(np.linalg.norm(end_m - start_m) / spacing_m)), 1) + 1
    return start_m + np.linspace(0.0, 1.0, count)[:, None] * (end_m - start_m)


def _bark(rng: np.random.Generator) -> tuple[float, float, float]:
    """Bark grey-brown, brightness varied by up to 25 % and hue a little (5 % per channel) so
    that branches do not look cloned without turning purple or green."""
    shade = np.array(BARK_BGR) * rng.uniform(0.75, 1.25) * rng.uniform(0.95, 1.05, 3)
    shade = np.clip(shade, 0.0, 1.0)
    return (float(shade[0]), float(shade[1]), float(shade[2]))


def _branch_clear_of_apples(
    branch: BranchSpec, apples: Sequence[AppleSpec], own_apple_id: int | None = None
) -> bool:
    """Whether a branch keeps its distance from every apple (its own apple's stem excepted)."""
    centers = np.array([a.center_m for a in apples if a.apple_id != own_apple_id]).reshape(-1, 3)
    radii = np.array([a.radius_m for a in apples if a.apple_id != own_apple_id])
    distances = _segment_distance(centers, branch.start_m, branch.end_m)
    return bool(np.all(distances > radii + branch.radius_m + APPLE_BRANCH_GAP_M))


def _grow_branches(
    apples: Sequence[AppleSpec],
    n_branches: int,
    rng: np.random.Generator,
    cone: ViewCone | None,
    exempt_spur_ids: set[int],
) -> tuple[list[BranchSpec], list[BranchSpec]]:
    """Limbs carrying the apples (grouped along the row), their spurs, and bare extra limbs."""
    if n_branches == 0:
        return [], []
    limbs: list[BranchSpec] = []
    spur_of: dict[int, BranchSpec] = {}
    for group in _group_apples(apples, n_branches):
        limb, spurs = _grow_carrying_limb(group, apples, rng, cone, exempt_spur_ids)
        limbs.append(limb)
        spur_of.update({apple.apple_id: spur for apple, spur in zip(group, spurs, strict=True)})
    while len(limbs) < n_branches:
        limbs.append(_grow_bare_limb(apples, rng, cone))
    return limbs, [spur_of[apple.apple_id] for apple in apples]


def _group_apples(apples: Sequence[AppleSpec], n_groups: int) -> list[list[AppleSpec]]:
    """Split the apples into at most ``n_groups`` runs along their main horizontal spread."""
    pivots = np.array([a.pivot_m for a in apples])
    horizontal = pivots[:, :2] - pivots[:, :2].mean(axis=0)
    spread = np.linalg.svd(horizontal, full_matrices=False)[2][0] if len(apples) > 1 else [1, 0]
    order = np.argsort(horizontal @ np.asarray(spread), kind="stable")
    runs = np.array_split(order, min(n_groups, len(apples)))
    return [[apples[i] for i in run] for run in runs]


def _grow_carrying_limb(
    group: list[AppleSpec],
    apples: Sequence[AppleSpec],
    rng: np.random.Generator,
    cone: ViewCone | None,
    exempt_spur_ids: set[int],
) -> tuple[BranchSpec, list[BranchSpec]]:
    """A straight limb above a group of apples, and a spur from it to each apple's pivot."""
    pivots = np.array([a.pivot_m for a in group])
    for attempt in range(MAX_ATTEMPTS):
        reach = 1.0 + attempt / LIMB_SEARCH_WIDENING_ATTEMPTS
        direction = _limb_direction(pivots, rng)
        across = _unit(np.cross(UP, direction)) if abs(direction[2]) < 0.99 else _random_unit(rng)
        anchor = (
            pivots.mean(axis=0)
            + UP * reach * rng.uniform(*LIMB_CLEARANCE_RANGE_M)
            + across * reach * rng.uniform(-LIMB_LATERAL_OFFSET_M, LIMB_LATERAL_OFFSET_M)
        )
        along = (pivots - anchor) @ direction
        limb = BranchSpec(
            start_m=anchor + direction * (along.min() - rng.uniform(*LIMB_OVERHANG_RANGE_M)),
            end_m=anchor + direction * (along.max() + rng.uniform(*LIMB_OVERHANG_RANGE_M)),
            radius_m=float(rng.uniform(*LIMB_RADIUS_RANGE_M)),
            colour_bgr=_bark(rng),
        )
        spurs = [_grow_spur(limb, apple, rng) for apple in group]
        if (
            _branch_clear_of_apples(limb, apples)
            and _branch_clear_of_view(limb, cone)
            and all(
                _branch_clear_of_apples(spur, apples, apple.apple_id)
                and (apple.apple_id in exempt_spur_ids or _branch_clear_of_view(spur, cone))
                for spur, apple in zip(spurs, group, strict=True)
            )
        ):
            return limb, spurs
    raise ValueError("could not route a limb past the apples and the kept-clear view")


def _limb_direction(pivots: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Along the group's spread when it has one, otherwise random; never steeper than
    LIMB_MAX_ELEVATION_RAD (fruiting limbs grow outwards, not upwards)."""
    random_direction = _horizontal_direction(rng, LIMB_MAX_ELEVATION_RAD)
    if len(pivots) < 2:
        return random_direction
    spread = np.linalg.svd(pivots - pivots.mean(axis=0), full_matrices=False)[2][0]
    if spread @ random_direction < 0.0:
        spread = -spread
    direction = _unit(spread + 0.3 * random_direction)
    horizontal = float(np.hypot(direction[0], direction[1]))
    if horizontal < 1e-9:
        return random_direction
    max_rise = np.tan(LIMB_MAX_ELEVATION_RAD) * horizontal
    rise = np.clip(direction[2], -max_rise, max_rise)
    return _unit(np.array([direction[0], direction[1], rise]))


def _grow_spur(limb: BranchSpec, apple: AppleSpec, rng: np.random.Generator) -> BranchSpec:
    """A thin spur from the limb's axis to the apple's stem pivot, leaving the limb at an angle
    (it joins up to one spur length further along the limb than the closest point)."""
    span = limb.end_m - limb.start_m
    length = float(np.linalg.norm(span))
    closest = np.clip((apple.pivot_m - limb.start_m) @ span / (length * length), 0.0, 1.0)
    reach = float(np.linalg.norm(limb.start_m + closest * span - apple.pivot_m))
    along = np.clip(closest + rng.uniform(-1.0, 1.0) * SPUR_SLANT * reach / length, 0.0, 1.0)
    return BranchSpec(
        start_m=limb.start_m + along * span,
        end_m=np.array(apple.pivot_m, dtype=float),
        radius_m=float(rng.uniform(*SPUR_RADIUS_RANGE_M)),
        colour_bgr=_bark(rng),
    )


def _branch_clear_of_view(branch: BranchSpec, cone: ViewCone | None) -> bool:
    """Outside the kept-clear cone, and no branch within NEAR_FIELD_CLEARANCE_M of the camera
    (a limb a hand's width from the lens would fill the frame)."""
    if cone is None:
        return True
    near_camera = _segment_distance(cone.apex_m[None, :], branch.start_m, branch.end_m)[0]
    if near_camera < NEAR_FIELD_CLEARANCE_M + branch.radius_m:
        return False
    return not cone.intrudes(_segment_samples(branch.start_m, branch.end_m), branch.radius_m)


def _grow_bare_limb(
    apples: Sequence[AppleSpec], rng: np.random.Generator, cone: ViewCone | None
) -> BranchSpec:
    """A limb without fruit near a random apple: more structure for the tracker to ignore."""
    for _ in range(MAX_ATTEMPTS):
        near = apples[int(rng.integers(len(apples)))]
        offset = _unit(_random_unit(rng) + 0.5 * UP) * rng.uniform(*BARE_LIMB_DISTANCE_RANGE_M)
        middle = near.pivot_m + offset
        half = 0.5 * rng.uniform(*BARE_LIMB_LENGTH_RANGE_M) * _horizontal_direction(rng, 0.6)
        limb = BranchSpec(
            start_m=middle - half,
            end_m=middle + half,
            radius_m=float(rng.uniform(*LIMB_RADIUS_RANGE_M)),
            colour_bgr=_bark(rng),
        )
        if _branch_clear_of_apples(limb, apples) and _branch_clear_of_view(limb, cone):
            return limb
    raise ValueError("could not place a bare limb clear of the apples and the kept-clear view")


def _leaf_anchors(
    apples: Sequence[AppleSpec], limbs: list[BranchSpec], n_leaves: int, rng: np.random.Generator
) -> list[_Anchor]:
    """Cluster sites: a rosette at every apple's pivot, then buds spread along the limbs."""
    anchors = [_Anchor(np.array(a.pivot_m, dtype=float), _unit(a.stem_dir + UP)) for a in apples]
    n_buds = max(round(n_leaves / LEAVES_PER_CLUSTER) - len(anchors), 0)
    if not limbs:
        return anchors
    lengths = np.array([np.linalg.norm(limb.end_m - limb.start_m) for limb in limbs])
    for _ in range(n_buds):
        limb = limbs[int(rng.choice(len(limbs), p=lengths / lengths.sum()))]
        axis = _unit(limb.end_m - limb.start_m)
        radial = _perpendicular(axis, rng)
        on_axis = limb.start_m + rng.uniform(0.05, 0.95) * (limb.end_m - limb.start_m)
        anchors.append(_Anchor(on_axis + limb.radius_m * radial, _unit(radial + 0.5 * UP)))
    return anchors


def _blade_samples(leaf: LeafSpec) -> np.ndarray:
    """Points (n, 3) covering a rest-pose blade: its outline at three scales and its centre."""
    outline = leaf_outline_local(leaf.length_m, leaf.width_m)
    local = np.concatenate([outline * scale for scale in (1.0, 0.66, 0.33)] + [np.zeros((1, 2))])
    across = np.cross(leaf.normal, leaf.axis)
    return leaf.center_m + local[:, :1] * leaf.axis + local[:, 1:] * across


def _leaf_clear_of_apples(leaf: LeafSpec, apples: Sequence[AppleSpec]) -> bool:
    """Whether every sample of the blade keeps APPLE_LEAF_GAP_M from every apple's skin."""
    centers = np.array([a.center_m for a in apples])
    radii = np.array([a.radius_m for a in apples])
    distances = np.linalg.norm(_blade_samples(leaf)[:, None, :] - centers[None, :, :], axis=2)
    return bool(np.all(distances.min(axis=0) >= radii + APPLE_LEAF_GAP_M))


def _leaf_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    """Apple-leaf green: brightness varies, and some leaves are bluer or more yellow."""
    shade = np.array(LEAF_GREEN_BGR) * rng.uniform(0.75, 1.2)
    shade *= np.array([rng.uniform(0.8, 1.2), 1.0, rng.uniform(0.7, 1.5)])
    shade = np.clip(shade, 0.0, 1.0)
    return (float(shade[0]), float(shade[1]), float(shade[2]))


def _grow_leaf(
    leaf_id: int,
    anchors: list[_Anchor],
    apples: Sequence[AppleSpec],
    sizes: tuple[tuple[float, float], tuple[float, float]],
    rng: np.random.Generator,
    cone: ViewCone | None,
) -> LeafSpec:
    """One leaf at a random cluster site; redrawn until it clears the apples and the view."""
    (min_length, max_length), (min_width, max_width) = sizes
    for _ in range(MAX_ATTEMPTS):
        anchor = anchors[int(rng.integers(len(anchors)))]
        pivot = anchor.position_m + rng.normal(0.0, CLUSTER_JITTER_M, 3)
        axis = _unit(anchor.outward + 0.9 * _random_unit(rng))
        facing_up = UP - (UP @ axis) * axis
        normal = _unit(facing_up) if np.linalg.norm(facing_up) > 1e-6 else _perpendicular(axis, rng)
        normal = rotation_from_axis_angle(axis, rng.uniform(-1.0, 1.0)) @ normal
        length = rng.uniform(min_length, max_length)
        width = float(np.clip(length * rng.uniform(*LEAF_ASPECT_RANGE), min_width, max_width))
        petiole = rng.uniform(*PETIOLE_LENGTH_RANGE_M)
        leaf = LeafSpec(
            leaf_id=leaf_id,
            pivot_m=pivot,
            center_m=pivot + axis * (petiole + 0.5 * length),
            normal=normal,
            axis=axis,
            length_m=float(length),
            width_m=width,
            colour_bgr=_leaf_colour(rng),
            texture_seed=int(rng.integers(2**31)),
        )
        if _leaf_clear_of_apples(leaf, apples) and (
            cone is None or not cone.intrudes(_blade_samples(leaf))
        ):
            return leaf
    raise ValueError(f"could not place leaf {leaf_id} clear of the apples and the kept-clear view")


def place_occluder(
    scene: SceneSpec,
    target_id: int,
    T_base_cam: np.ndarray,
    intrinsics: CameraIntrinsics,
    fraction: float,
    seed: int,
    leaf_id: int,
    *,
    n_boundary_points: int = 180,
) -> LeafSpec:
    """A leaf between the camera and the target hiding ``fraction`` of the target's outline.

    With the scene at rest and the camera at ``T_base_cam``, adding the returned leaf makes
    ``compute_truth(...).apple(target_id).visible_fraction`` equal 1 - fraction (to within the
    boundary sampling, 1 / n_boundary_points). The blade faces the camera (tilted a little), lies
    across the apple's rim (its midrib near the tangent), and hangs as close in front of the apple
    as it can: its plane at least 1 cm from the apple, grown to the largest leaf and then moved
    towards the camera 1 cm at a time only while no sideways slide hides that much. A leaf on the
    apple is what hides fruit in a canopy; one far in front of it would cover the whole apple as
    the camera approaches (and stand in the camera's way), which is not the partial occlusion a
    scenario asks for.
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    target = scene.apple(target_id)
    wanted_visible = 1.0 - fraction
    drawn = _OccluderGeometry.draw(target, T_base_cam, seed, leaf_id)
    largest = dataclasses.replace(
        drawn, length_m=OCCLUDER_LENGTH_RANGE_M[1], width_m=OCCLUDER_WIDTH_RANGE_M[1]
    )

    def visible(occluder: _OccluderGeometry, depth_m: float, slide_m: float) -> float:
        leaf = occluder.leaf(depth_m, slide_m)
        with_leaf = dataclasses.replace(scene, leaves=(*scene.leaves, leaf))
        truth = compute_truth(
            with_leaf, rest_state(with_leaf), T_base_cam, intrinsics, n_boundary_points
        )
        return truth.apple(target_id).visible_fraction

    def most_hiding_slide(occluder: _OccluderGeometry, depth_m: float) -> tuple[float, float]:
        slides = np.linspace(0.0, occluder.clear_slide_m(depth_m), OCCLUDER_SLIDE_SAMPLES)
        shown = [visible(occluder, depth_m, slide) for slide in slides]
        return float(slides[int(np.argmin(shown))]), min(shown)

    depth_m = drawn.farthest_depth_m
    if visible(drawn, depth_m, drawn.clear_slide_m(depth_m)) < wanted_visible - OCCLUDER_TOLERANCE:
        raise ValueError(f"apple {target_id} is already more than {fraction:.2f} hidden")
    enough = max(wanted_visible - OCCLUDER_TOLERANCE, 0.0)
    while True:
        placed = None
        for occluder in (drawn, largest):
            slide_m, shown = most_hiding_slide(occluder, depth_m)
            if shown <= enough:
                placed = occluder
                break
        if placed is not None:
            break
        depth_m -= OCCLUDER_DEPTH_STEP_M
        if depth_m < OCCLUDER_MIN_CAMERA_DISTANCE_M:
            raise ValueError(f"no leaf can hide {fraction:.2f} of apple {target_id} from here")
    slide_m = _bisect_slide(
        lambda slide: visible(placed, depth_m, slide),
        slide_m,
        placed.clear_slide_m(depth_m),
        wanted_visible,
        0.5 / n_boundary_points,
    )
    return placed.leaf(depth_m, slide_m)


def _bisect_slide(
    visible_at: Callable[[float], float],
    covered_slide_m: float,
    clear_slide_m: float,
    wanted: float,
    resolution: float,
) -> float:
    """The slide (m) between the most-hiding slide and the clear one whose visible fraction is
    nearest ``wanted``, found by bisection: on that stretch the fraction grows as the blade slides
    off the apple."""
    covered, clear = covered_slide_m, clear_slide_m
    best_slide, best_error = covered, abs(visible_at(covered) - wanted)
    for _ in range(OCCLUDER_BISECTION_STEPS):
        slide = 0.5 * (covered + clear)
        shown = visible_at(slide)
        if abs(shown - wanted) < best_error:
            best_slide, best_error = slide, abs(shown - wanted)
        if best_error <= resolution:
            break
        if shown < wanted:
            covered = slide
        else:
            clear = slide
    return best_slide


@dataclass(frozen=True)
class _OccluderGeometry:
    """A camera-facing blade on the line of sight to the target, positioned by its depth along
    that line (m from the camera) and its sideways slide (m) across it.

    The blade is tilted only about the slide direction, so sliding never changes the distance of
    its plane from the apple centre: choosing the depth alone keeps the 1 cm gap.
    """

    camera_m: np.ndarray
    sight: np.ndarray
    slide_direction: np.ndarray
    normal: np.ndarray
    midrib: np.ndarray
    length_m: float
    width_m: float
    target_distance_m: float
    target_radius_m: float
    leaf_id: int
    colour_bgr: tuple[float, float, float]
    texture_seed: int

    @classmethod
    def draw(
        cls, target: AppleSpec, T_base_cam: np.ndarray, seed: int, leaf_id: int
    ) -> _OccluderGeometry:
        rng = np.random.default_rng(seed)
        camera = np.array(T_base_cam[:3, 3], dtype=float)
        offset = np.asarray(target.center_m, dtype=float) - camera
        sight = _unit(offset)
        slide_direction = _perpendicular(sight, rng)
        tilt = rng.uniform(-OCCLUDER_MAX_TILT_RAD, OCCLUDER_MAX_TILT_RAD)
        normal = rotation_from_axis_angle(slide_direction, tilt) @ -sight
        length = rng.uniform(*OCCLUDER_LENGTH_RANGE_M)
        return cls(
            camera_m=camera,
            sight=sight,
            slide_direction=slide_direction,
            normal=normal,
            midrib=rotation_from_axis_angle(
                normal,
                0.5 * np.pi
                + rng.uniform(-OCCLUDER_MAX_MIDRIB_TWIST_RAD, OCCLUDER_MAX_MIDRIB_TWIST_RAD),
            )
            @ slide_direction,
            length_m=float(length),
            width_m=float(np.clip(0.5 * length, *OCCLUDER_WIDTH_RANGE_M)),
            target_distance_m=float(np.linalg.norm(offset)),
            target_radius_m=float(target.radius_m),
            leaf_id=leaf_id,
            colour_bgr=_leaf_colour(rng),
            texture_seed=int(rng.integers(2**31)),
        )

    @property
    def farthest_depth_m(self) -> float:
        """The deepest blade centre whose plane keeps OCCLUDER_MIN_GAP_M from the apple."""
        cos_tilt = abs(float(self.normal @ self.sight))
        return self.target_distance_m - (self.target_radius_m + OCCLUDER_MIN_GAP_M) / cos_tilt

    def clear_slide_m(self, depth_m: float) -> float:
        """A slide (m) at which the blade is surely beside the apple's viewing cone."""
        cone_radius = (
            depth_m
            * self.target_radius_m
            / np.sqrt(self.target_distance_m**2 - self.target_radius_m**2)
        )
        return float(cone_radius + self.length_m + 0.01)

    def leaf(self, depth_m: float, slide_m: float) -> LeafSpec:
        center = self.camera_m + self.sight * depth_m + self.slide_direction * slide_m
        return LeafSpec(
            leaf_id=self.leaf_id,
            pivot_m=center - self.midrib * (0.5 * self.length_m + OCCLUDER_PETIOLE_M),
            center_m=center,
            normal=self.normal,
            axis=self.midrib,
            length_m=self.length_m,
            width_m=self.width_m,
            colour_bgr=self.colour_bgr,
            texture_seed=self.texture_seed,
        )


def distractor_apples(
    target: AppleSpec,
    n: int,
    seed: int,
    first_id: int,
    *,
    radius_range_m: tuple[float, float] = DISTRACTOR_RADIUS_RANGE_M,
    spread_m: float = DISTRACTOR_SPREAD_M,
    min_gap_m: float = DISTRACTOR_GAP_M,
    varieties: Sequence[AppleVariety] = VARIETIES,
    clear_view_from: np.ndarray | None = None,
    clear_margin_m: float = CLEAR_VIEW_MARGIN_M,
) -> tuple[AppleSpec, ...]:
    """``n`` neighbouring apples within ``spread_m`` (m, centre to centre) of the target, with ids
    from ``first_id``: none closer than ``min_gap_m`` (m) to another apple or to its stem, with
    varied radius, variety, stem tilt and texture; they spread more sideways than up and down,
    as fruit of one cluster does. With ``clear_view_from`` (camera position, m) no neighbour or its
    stem enters the cone from there to the target (widened by ``clear_margin_m``)."""
    rng = np.random.default_rng(seed)
    cone = None
    if clear_view_from is not None:
        cone = ViewCone(
            np.asarray(clear_view_from, dtype=float),
            np.asarray(target.center_m, dtype=float),
            target.radius_m + clear_margin_m,
        )
    sizes = (radius_range_m, spread_m, min_gap_m)
    placed = [target]
    for index in range(n):
        placed.append(_draw_distractor(first_id + index, placed, rng, sizes, varieties, cone))
    return tuple(placed[1:])


def _draw_distractor(
    apple_id: int,
    placed: list[AppleSpec],
    rng: np.random.Generator,
    sizes: tuple[tuple[float, float], float, float],
    varieties: Sequence[AppleVariety],
    cone: ViewCone | None,
) -> AppleSpec:
    """One apple near the first of ``placed`` that clears all of them and the kept-clear view
    (rejection sampling); ``sizes`` is (radius range, spread, gap) in m."""
    radius_range_m, spread_m, min_gap_m = sizes
    target = placed[0]
    for _ in range(MAX_ATTEMPTS):
        radius = rng.uniform(*radius_range_m)
        direction = _unit(rng.standard_normal(3) * np.array([1.0, 1.0, 0.6]))
        nearest = target.radius_m + radius + min_gap_m
        if nearest > spread_m:
            raise ValueError(f"spread_m={spread_m} is too small for apples this size")
        tilt_axis = _unit(np.cross(UP, _horizontal_direction(rng, 0.0)))
        tilt = rng.uniform(0.0, DISTRACTOR_MAX_STEM_TILT_RAD)
        apple = AppleSpec(
            apple_id=apple_id,
            center_m=target.center_m
            + _canopy_offset(direction * rng.uniform(nearest, spread_m), cone),
            radius_m=float(radius),
            variety=varieties[int(rng.integers(len(varieties)))],
            stem_dir=rotation_from_axis_angle(tilt_axis, tilt) @ UP,
            stem_length_m=float(rng.uniform(*DISTRACTOR_STEM_LENGTH_RANGE_M)),
            texture_seed=int(rng.integers(2**31)),
        )
        in_view = cone is not None and (
            cone.intrudes(apple.center_m, apple.radius_m)
            or cone.intrudes(_segment_samples(apple.center_m, apple.pivot_m))
        )
        if not in_view and all(_apples_apart(apple, other, min_gap_m) for other in placed):
            return apple
    raise ValueError(f"could not fit apple {apple_id} among {len(placed)} apples")


def _canopy_offset(offset_m: np.ndarray, cone: ViewCone | None) -> np.ndarray:
    """A neighbour's offset from the target with most of its depth removed: seen from a camera,
    the fruit of a cluster spreads across the view more than along it (a canopy is a thin layer),
    so that neighbours do not crowd the camera's near field. Spacing is checked afterwards."""
    if cone is None:
        return offset_m
    axis = _unit(cone.target_m - cone.apex_m)
    return offset_m - CANOPY_DEPTH_FLATTENING * (offset_m @ axis) * axis


def _apples_apart(first: AppleSpec, second: AppleSpec, gap_m: float) -> bool:
    """Spheres at least gap_m apart, and neither apple's stem reaching into the other."""
    spheres_apart = np.linalg.norm(first.center_m - second.center_m) >= (
        first.radius_m + second.radius_m + gap_m
    )
    stems_apart = all(
        _segment_distance(np.array([b.center_m]), a.center_m + a.stem_dir * a.radius_m, a.pivot_m)[
            0
        ]
        >= b.radius_m + gap_m
        for a, b in ((first, second), (second, first))
    )
    return bool(spheres_apart and stems_apart)
