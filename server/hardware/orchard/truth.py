"""Analytic ground truth of a simulated frame: where each apple's image is and how much of it shows.

Everything here is closed-form geometry on the posed scene, independent of the renderer, so that
tests and benchmarks can score the tracker (and the renderer) against it. An apple's visibility is
measured on its limb, the circle where the camera's viewing cone touches the sphere: its image is
exactly the apple's image ellipse boundary, which is what an ellipse tracker has to find.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.engine.camera import CameraIntrinsics
from server.engine.features import Ellipse, project_sphere, sphere_image_ellipse_px
from server.engine.spatial import invert_transform, transform_points
from server.hardware.orchard.scene import SceneSpec, WorldState, leaf_outline_local

RAY_END_MARGIN = 1e-9
"""Occluders must lie strictly before the limb point: ray parameter t < 1 - margin (unitless)."""


@dataclass(frozen=True)
class AppleTruth:
    """Ground truth of one apple in one frame.

    ``center_cam_m`` is the posed centre in the camera frame (m). ``ellipse_px`` (pixels) and
    ``features`` (normalised xg, yg, n20, n11, n02) exist only when the sphere is ``projectable``
    (entirely in front of the camera). ``in_view``: projectable and the ellipse centre lies inside
    the image. ``visible_fraction``: share of the limb that is inside the image and unoccluded.
    """

    apple_id: int
    center_cam_m: np.ndarray
    radius_m: float
    projectable: bool
    ellipse_px: Ellipse | None
    features: np.ndarray | None
    in_view: bool
    visible_fraction: float


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of the scene at ``t_s`` seen from ``T_base_cam`` (camera to base, m)."""

    t_s: float
    T_base_cam: np.ndarray
    sun_factor: float
    wind_speed_kmh: float
    apples: tuple[AppleTruth, ...]

    def apple(self, apple_id: int) -> AppleTruth:
        """The truth of the apple with this id (KeyError if the scene has none)."""
        for truth in self.apples:
            if truth.apple_id == apple_id:
                return truth
        raise KeyError(f"no apple with id {apple_id}")


def limb_points_cam(center_cam_m: np.ndarray, radius_m: float, n_points: int) -> np.ndarray:
    """``n_points`` points (n, 3), evenly spaced in angle, on a sphere's limb (camera frame, m).

    The limb is the circle of tangency of the cone from the camera centre: its centre lies at
    C (1 - R^2 / |C|^2) and its radius is R sqrt(|C|^2 - R^2) / |C|, in the plane normal to C.
    """
    center = np.asarray(center_cam_m, dtype=float).reshape(1, 3)
    if float(center[0] @ center[0]) <= radius_m * radius_m:
        raise ValueError("the camera is inside the sphere: it has no limb")
    return _limb_points(center, np.array([radius_m], dtype=float), n_points)[0]


def _limb_points(centers_cam: np.ndarray, radii: np.ndarray, n_points: int) -> np.ndarray:
    """Limb samples (A, n, 3) of spheres (A, 3) / (A,) that all lie outside the camera centre.

    The first in-plane axis is Y x C (X x C when C is along Y), so an apple on the optical axis
    starts its samples on the image's +x side and runs towards +y."""
    distance_sq = np.einsum("aj,aj->a", centers_cam, centers_cam)
    directions = centers_cam / np.sqrt(distance_sq)[:, None]
    first_axes = np.cross([0.0, 1.0, 0.0], directions)
    along_y = np.linalg.norm(first_axes, axis=1) < 1e-9
    first_axes[along_y] = np.cross([1.0, 0.0, 0.0], directions[along_y])
    first_axes /= np.linalg.norm(first_axes, axis=1, keepdims=True)
    second_axes = np.cross(directions, first_axes)
    circle_centers = centers_cam * (1.0 - radii * radii / distance_sq)[:, None]
    circle_radii = radii * np.sqrt(distance_sq - radii * radii) / np.sqrt(distance_sq)
    angles = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
    cos = circle_radii[:, None, None] * np.cos(angles)[None, :, None]
    sin = circle_radii[:, None, None] * np.sin(angles)[None, :, None]
    return circle_centers[:, None, :] + cos * first_axes[:, None, :] + sin * second_axes[:, None, :]


def compute_truth(
    scene: SceneSpec,
    state: WorldState,
    T_base_cam: np.ndarray,
    intrinsics: CameraIntrinsics,
    n_boundary_points: int = 180,
) -> FrameTruth:
    """Exact image ellipses, features, and limb visibility of every apple of ``scene`` posed in
    ``state``, for a camera at ``T_base_cam`` (maps camera-frame points to the base frame, m)."""
    T_cam_base = invert_transform(T_base_cam)
    centers_cam = transform_points(T_cam_base, state.apple_centers_m).reshape(-1, 3)
    radii = np.array([apple.radius_m for apple in scene.apples], dtype=float)
    projectable = centers_cam[:, 2] > radii
    limb_points = _limb_points_of_projectable(centers_cam, radii, projectable, n_boundary_points)
    visible = _inside_image(limb_points, intrinsics) & ~_occluded(
        scene, state, T_cam_base, centers_cam, radii, projectable, limb_points
    )
    apples = tuple(
        _apple_truth(apple.apple_id, center, radius, bool(shown), limb_visible, intrinsics)
        for apple, center, radius, shown, limb_visible in zip(
            scene.apples, centers_cam, radii, projectable, visible, strict=True
        )
    )
    return FrameTruth(
        t_s=state.t_s,
        T_base_cam=np.array(T_base_cam, dtype=float),
        sun_factor=state.sun_factor,
        wind_speed_kmh=state.wind_speed_kmh,
        apples=apples,
    )


def _apple_truth(
    apple_id: int,
    center_cam: np.ndarray,
    radius_m: float,
    projectable: bool,
    limb_visible: np.ndarray,
    intrinsics: CameraIntrinsics,
) -> AppleTruth:
    """Assemble one apple's record; a non-projectable apple has no ellipse and shows nothing."""
    if not projectable:
        return AppleTruth(apple_id, center_cam, float(radius_m), False, None, None, False, 0.0)
    ellipse = sphere_image_ellipse_px(center_cam, radius_m, intrinsics)
    in_view = bool(_pixels_inside_image(np.array([ellipse.xc, ellipse.yc]), intrinsics))
    return AppleTruth(
        apple_id=apple_id,
        center_cam_m=center_cam,
        radius_m=float(radius_m),
        projectable=True,
        ellipse_px=ellipse,
        features=project_sphere(center_cam, radius_m),
        in_view=in_view,
        visible_fraction=float(np.mean(limb_visible)),
    )


def _limb_points_of_projectable(
    centers_cam: np.ndarray, radii: np.ndarray, projectable: np.ndarray, n_points: int
) -> np.ndarray:
    """Limb samples (A, n, 3) of every apple; rows of non-projectable apples are placeholders at
    Z = 1 m on the axis (their visibility is discarded)."""
    points = np.tile(np.array([0.0, 0.0, 1.0]), (len(radii), n_points, 1))
    if np.any(projectable):
        points[projectable] = _limb_points(centers_cam[projectable], radii[projectable], n_points)
    return points


def _inside_image(points_cam: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Whether camera-frame points (..., 3) with Z > 0 project inside the image."""
    return _pixels_inside_image(intrinsics.project(points_cam), intrinsics)


def _pixels_inside_image(uv: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Whether pixel coordinates (..., 2) lie in the image. Pixel centres are at integer
    coordinates, so the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5] px."""
    return (
        (uv[..., 0] >= -0.5)
        & (uv[..., 0] <= intrinsics.width_px - 0.5)
        & (uv[..., 1] >= -0.5)
        & (uv[..., 1] <= intrinsics.height_px - 0.5)
    )


def _occluded(
    scene: SceneSpec,
    state: WorldState,
    T_cam_base: np.ndarray,
    centers_cam: np.ndarray,
    radii: np.ndarray,
    projectable: np.ndarray,
    limb_points: np.ndarray,
) -> np.ndarray:
    """(A, n) mask of limb points hidden behind another apple, a leaf or a branch."""
    hidden = _hidden_by_other_apples(limb_points, centers_cam, radii)
    hidden |= _hidden_by_leaves(scene, state, T_cam_base, limb_points)
    hidden |= _hidden_by_branches(scene, T_cam_base, limb_points)
    hidden[~projectable] = True
    return hidden


def _segment_hits(t_enter: np.ndarray, t_exit: np.ndarray) -> np.ndarray:
    """Whether the solid interval [t_enter, t_exit] of a ray meets the open segment between the
    camera (t = 0) and the limb point (t = 1)."""
    return (t_exit > 0.0) & (t_enter < 1.0 - RAY_END_MARGIN) & (t_enter <= t_exit)


def _hidden_by_other_apples(
    limb_points: np.ndarray, centers_cam: np.ndarray, radii: np.ndarray
) -> np.ndarray:
    """Ray-sphere test of every limb point (A, n) against every other apple's sphere."""
    a = np.einsum("anj,anj->an", limb_points, limb_points)[:, :, None]
    b = np.einsum("anj,oj->ano", limb_points, centers_cam)
    c = (np.einsum("oj,oj->o", centers_cam, centers_cam) - radii * radii)[None, None, :]
    discriminant = b * b - a * c
    root = np.sqrt(np.clip(discriminant, 0.0, None))
    hits = (discriminant > 0.0) & _segment_hits((b - root) / a, (b + root) / a)
    n_apples = len(radii)
    hits[np.arange(n_apples), :, np.arange(n_apples)] = False
    return hits.any(axis=2)


def _hidden_by_leaves(
    scene: SceneSpec, state: WorldState, T_cam_base: np.ndarray, limb_points: np.ndarray
) -> np.ndarray:
    """Ray-plane intersection with every posed leaf blade, then point-in-outline in the blade's
    own (midrib, across) frame, where all outlines are one unit outline scaled by (L, W): the hit
    t Q - c has midrib coordinate t (Q . m) - c . m, so every pair costs a few dense products."""
    n_apples, n_points = limb_points.shape[:2]
    if not scene.leaves or n_apples == 0:
        return np.zeros((n_apples, n_points), dtype=bool)
    rest_midribs = np.array([leaf.axis for leaf in scene.leaves], dtype=float)
    rest_normals = np.array([leaf.normal for leaf in scene.leaves], dtype=float)
    rotation_cam = T_cam_base[:3, :3] @ state.leaf_rotations
    midribs = np.einsum("lij,lj->li", rotation_cam, rest_midribs)
    across = np.einsum("lij,lj->li", rotation_cam, np.cross(rest_normals, rest_midribs))
    normals = np.cross(midribs, across)
    centers = transform_points(T_cam_base, state.leaf_centers_m)
    sizes = np.array([(lf.length_m, lf.width_m) for lf in scene.leaves])

    rays = limb_points.reshape(-1, 3)
    facing = rays @ normals.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("lj,lj->l", normals, centers)[None, :] / facing
    along = (t * (rays @ midribs.T) - np.einsum("lj,lj->l", centers, midribs)) / sizes[:, 0]
    sideways = (t * (rays @ across.T) - np.einsum("lj,lj->l", centers, across)) / sizes[:, 1]
    outline = leaf_outline_local(1.0, 1.0)
    half_extent = np.abs(outline).max(axis=0)
    candidate = (
        (facing != 0.0)
        & _segment_hits(t, t)
        & (np.abs(along) <= half_extent[0])
        & (np.abs(sideways) <= half_extent[1])
    )
    ray_index, leaf_index = np.nonzero(candidate)
    local = np.column_stack([along[ray_index, leaf_index], sideways[ray_index, leaf_index]])
    hidden = np.zeros(len(rays), dtype=bool)
    hidden[ray_index[_inside_polygon(local, outline)]] = True
    return hidden.reshape(n_apples, n_points)


def _inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Crossing-number point-in-polygon test of points (k, 2) against a closed polygon (m, 2)."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    start = polygon[None, :, :]
    end = np.roll(polygon, -1, axis=0)[None, :, :]
    px, py = points[:, None, 0], points[:, None, 1]
    straddles = (start[..., 1] > py) != (end[..., 1] > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = start[..., 0] + (py - start[..., 1]) * (end[..., 0] - start[..., 0]) / (
            end[..., 1] - start[..., 1]
        )
    crossings = straddles & (px < x_cross)
    return (np.count_nonzero(crossings, axis=1) % 2) == 1


def _hidden_by_branches(
    scene: SceneSpec, T_cam_base: np.ndarray, limb_points: np.ndarray
) -> np.ndarray:
    """Ray test against every branch as a solid finite cylinder: the ray's parameter interval
    inside the infinite cylinder intersected with the interval between the two end caps."""
    n_apples, n_points = limb_points.shape[:2]
    if not scene.branches or n_apples == 0:
        return np.zeros((n_apples, n_points), dtype=bool)
    starts = transform_points(T_cam_base, np.array([b.start_m for b in scene.branches]))
    ends = transform_points(T_cam_base, np.array([b.end_m for b in scene.branches]))
    radii = np.array([b.radius_m for b in scene.branches])
    lengths = np.linalg.norm(ends - starts, axis=1)
    axes = (ends - starts) / lengths[:, None]

    rays = limb_points.reshape(-1, 3)
    origin_rel = -starts
    ray_along = rays @ axes.T
    origin_along = np.einsum("bj,bj->b", origin_rel, axes)[None, :]
    ray_perp = rays[:, None, :] - ray_along[:, :, None] * axes[None, :, :]
    origin_perp = origin_rel - origin_along.T * axes
    a = np.einsum("rbj,rbj->rb", ray_perp, ray_perp)
    b = np.einsum("rbj,bj->rb", ray_perp, origin_perp)
    c = np.einsum("bj,bj->b", origin_perp, origin_perp)[None, :] - radii * radii
    radial_enter, radial_exit = _radial_interval(a, b, c)
    axial_enter, axial_exit = _axial_interval(ray_along, origin_along, lengths[None, :])
    hits = _segment_hits(np.maximum(radial_enter, axial_enter), np.minimum(radial_exit, axial_exit))
    return hits.any(axis=1).reshape(n_apples, n_points)


_NEVER = np.inf


def _radial_interval(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters inside the infinite cylinder |w + t d| < r, from a = |d|^2, b = w.d and
    c = |w|^2 - r^2 of the components perpendicular to the axis; empty as (inf, -inf)."""
    parallel = a < 1e-18
    discriminant = b * b - a * c
    root = np.sqrt(np.clip(discriminant, 0.0, None))
    safe_a = np.where(parallel, 1.0, a)
    enter = np.where(discriminant > 0.0, (-b - root) / safe_a, _NEVER)
    exit_ = np.where(discriminant > 0.0, (-b + root) / safe_a, -_NEVER)
    enter = np.where(parallel, np.where(c < 0.0, -_NEVER, _NEVER), enter)
    exit_ = np.where(parallel, np.where(c < 0.0, _NEVER, -_NEVER), exit_)
    return enter, exit_


def _axial_interval(
    ray_along: np.ndarray, origin_along: np.ndarray, lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters whose axial coordinate s0 + t ds lies between the caps, 0 <= s <= length."""
    parallel = np.abs(ray_along) < 1e-12
    safe = np.where(parallel, 1.0, ray_along)
    at_start = -origin_along / safe
    at_end = (lengths - origin_along) / safe
    enter = np.minimum(at_start, at_end)
    exit_ = np.maximum(at_start, at_end)
    between_caps = (origin_along >= 0.0) & (origin_along <= lengths)
    enter = np.where(parallel, np.where(between_caps, -_NEVER, _NEVER), enter)
    exit_ = np.where(parallel, np.where(between_caps, _NEVER, -_NEVER), exit_)
    return enter, exit_
