"""The orchard renderer: radiance and object labels of what the simulated Xtion sees.

Drawing order is the painter's algorithm: the background plane is warped in first, then apples,
leaves and branch pieces are drawn from far to near, each sorted by its distance from the camera
(apples by the length of the tangent from the camera to the sphere, which orders
non-intersecting spheres correctly). Objects that interpenetrate (a leaf pushed through an
apple) are therefore resolved as a whole, not per pixel. Apples are ray-traced exactly inside
their projected bounding boxes, so an unoccluded apple's silhouette is the analytic image
ellipse of its sphere; leaves and branches are rasterised as OpenCV polygons and lines.

Labels: -1 background, -2 branches (also apple stems and leaf petioles), 0..n-1 the apple's index
in ``scene.apples``, 1000 + j for leaf j of ``scene.leaves``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import cv2
import numpy as np

from server.engine.camera import CameraIntrinsics
from server.engine.features import project_sphere
from server.engine.spatial import invert_transform
from server.hardware.orchard.scene import (
    LEAF_OUTLINE_POINTS,
    SceneSpec,
    WorldState,
    leaf_outline_local,
)
from server.hardware.orchard.textures import (
    CALYX_CAVITY_RAD,
    SKIN_COLUMNS,
    SKIN_ROWS,
    STEM_CAVITY_RAD,
    BackdropLayout,
    apple_skin_texture,
    background_texture,
    leaf_palette,
)

BACKGROUND_LABEL = -1
BRANCH_LABEL = -2
LEAF_LABEL_OFFSET = 1000

NEAR_PLANE_M = 0.02
SUBPIXEL_BITS = 4
SUBPIXEL_SCALE = float(1 << SUBPIXEL_BITS)
MAX_DRAW_COORDINATE_PX = 1.0e5

HEMISPHERE_BASE = 0.75
HEMISPHERE_GAIN = 0.25

STEM_RADIUS_M = 0.0015
STEM_COLOUR = np.array([0.07, 0.15, 0.20])
STEM_INTO_CAVITY = 0.85
STEM_CAVITY_SLOPE = 1.2
CALYX_CAVITY_SLOPE = 0.6
CAVITY_VISIBLE_COS = 0.5

SHADOW_MAP_PX = 128
SHADOW_MAP_EXTENT = 1.05
LEAF_OPACITY = 0.85
PARTIAL_SHADE = 0.4

LEAF_FOLD_RAD = 0.3
LEAF_TRANSMISSION = 0.35
LEAF_TRANSMISSION_TINT = np.array([0.55, 1.15, 1.0])
LEAF_SPECULAR = 0.12
LEAF_SHININESS = 16.0
PETIOLE_RADIUS_M = 0.001
VEIN_MIN_LENGTH_PX = 45.0
THICK_MIDRIB_LENGTH_PX = 150.0
VEIN_STARTS = (-0.45, 0.0, 0.45)
VEIN_REACH = 0.3
VEIN_SPAN = 0.75
VEIN_POINTS = 3 * len(VEIN_STARTS)

BRANCH_PIECE_M = 0.12
BRANCH_SHADE = 0.35
BRANCH_STRIPE_MIN_PX = 4.0

BACKDROP_TEXEL_M = 0.03
BACKDROP_HALF_WIDTH_M = 25.0
BACKDROP_ABOVE_M = 12.0
BACKDROP_BELOW_M = 6.0
GROUND_BELOW_FRUIT_M = 1.3
MIN_CANOPY_HEIGHT_M = 1.6
EYE_STANDOFF_M = 0.5
BACKDROP_SUN_SHARE = 0.4

Draw = Callable[[np.ndarray, np.ndarray], None]


@dataclass(frozen=True)
class RenderOutput:
    """One rendered frame: BGR radiance (H, W, 3) float32, about [0, 1.5] (specular glare can
    exceed 1), and the label of the object visible at every pixel (H, W) int32."""

    radiance: np.ndarray
    labels: np.ndarray


@dataclass(frozen=True)
class _View:
    """The camera pose and the light of one frame, in the forms the drawing code needs."""

    R_cam_base: np.ndarray
    t_cam_base: np.ndarray
    camera_m: np.ndarray
    sun_base: np.ndarray
    sun_cam: np.ndarray
    up_cam: np.ndarray
    direct: float
    ambient: float

    def to_camera(self, points_base_m: np.ndarray) -> np.ndarray:
        """Base-frame points (..., 3) to the camera frame (m)."""
        return points_base_m @ self.R_cam_base.T + self.t_cam_base


@dataclass(frozen=True)
class _PosedLeaves:
    """Every leaf's posed geometry for one frame: outline then vein points (base and camera
    frame, m), blade normals and across-blade directions (base frame)."""

    points_base: np.ndarray
    points_cam: np.ndarray
    normals: np.ndarray
    across: np.ndarray


@dataclass(frozen=True)
class _ShadowMap:
    """Coverage (0..1) of an apple by occluders, orthographic along the sun, and the camera-frame
    axes of the map's plane."""

    coverage: np.ndarray
    u_axis_cam: np.ndarray
    v_axis_cam: np.ndarray
    px_per_m: float


@dataclass(frozen=True)
class _ApplePose:
    """One apple in the camera frame: centre (m), its local frame (columns e1, e2, e3 = stem
    axis) and the pixel box (u0, u1, v0, v1) its image lies in."""

    index: int
    centre: np.ndarray
    frame: np.ndarray
    box: tuple[int, int, int, int]


class OrchardRenderer:
    """Renders a :class:`SceneSpec` posed by a :class:`WorldState` for a camera pose.

    Everything that does not change from frame to frame is prepared here: skin textures, leaf
    colours, the background picture and the pixel rays. The same scene always gives
    bit-identical frames.
    """

    def __init__(self, scene: SceneSpec, intrinsics: CameraIntrinsics) -> None:
        self.scene = scene
        self.intrinsics = intrinsics
        self._prepare_rays()
        self._prepare_apples()
        self._prepare_leaves()
        self._prepare_branches()
        self._backdrop = _Backdrop(scene, intrinsics)
        sun = np.asarray(scene.sun.direction, dtype=float)
        self._sun_base = sun / np.linalg.norm(sun)

    def render(self, state: WorldState, T_base_cam: np.ndarray) -> RenderOutput:
        """Draw the scene in ``state`` seen from the camera pose ``T_base_cam`` (camera to base)."""
        view = self._view(state, T_base_cam)
        radiance = self._backdrop.render(view, state.sun_factor)
        labels = np.full(radiance.shape[:2], BACKGROUND_LABEL, dtype=np.int32)
        leaves = self._pose_leaves(state, view)
        draws = [
            *self._apple_draws(state, view, leaves),
            *self._leaf_draws(state, view, leaves),
            *self._branch_draws(view),
        ]
        draws.sort(key=lambda item: item[0], reverse=True)
        for _, draw in draws:
            draw(radiance, labels)
        return RenderOutput(radiance=radiance, labels=labels)

    # --- preparation ---------------------------------------------------------------------------

    def _prepare_rays(self) -> None:
        """Pixel-centre rays d = (x, y, 1): x depends on the column only, y on the row only;
        |d|^2 and its inverses are kept as images so apple boxes can slice them."""
        k = self.intrinsics
        self._ray_x = ((np.arange(k.width_px) - k.cx_px) / k.fx_px).astype(np.float32)
        self._ray_y = ((np.arange(k.height_px) - k.cy_px) / k.fy_px).astype(np.float32)
        norm_sq = self._ray_x[None, :] ** 2 + self._ray_y[:, None] ** 2 + np.float32(1.0)
        self._ray_norm_sq = norm_sq
        self._inv_ray_norm_sq = np.float32(1.0) / norm_sq
        self._inv_ray_norm = np.sqrt(self._inv_ray_norm_sq)

    def _prepare_apples(self) -> None:
        apples = self.scene.apples
        skins = [apple_skin_texture(apple) for apple in apples]
        self._skin_albedo = [np.ascontiguousarray(skin[..., :3]) for skin in skins]
        self._skin_gloss = [np.ascontiguousarray(skin[..., 3]) for skin in skins]
        self._apple_radii = np.array([apple.radius_m for apple in apples], dtype=float)
        frames = [_frame_around(apple.stem_dir) for apple in apples]
        self._apple_frames = np.array(frames, dtype=float).reshape(len(apples), 3, 3)
        self._stem_lengths = np.array([apple.stem_length_m for apple in apples], dtype=float)

    def _prepare_leaves(self) -> None:
        leaves = self.scene.leaves
        n = len(leaves)
        local = [_leaf_local_points(leaf.length_m, leaf.width_m) for leaf in leaves]
        self._leaf_local = np.array(local, dtype=float).reshape(n, -1, 2)
        self._leaf_axes = np.array([leaf.axis for leaf in leaves], dtype=float).reshape(n, 3)
        self._leaf_normals = np.array([leaf.normal for leaf in leaves], dtype=float).reshape(n, 3)
        self._leaf_across = np.cross(self._leaf_normals, self._leaf_axes)
        self._leaf_pivots = np.array([leaf.pivot_m for leaf in leaves], dtype=float).reshape(n, 3)
        self._leaf_lengths = np.array([leaf.length_m for leaf in leaves], dtype=float)
        palettes = [leaf_palette(leaf, j, self.scene.seed) for j, leaf in enumerate(leaves)]
        self._leaf_upper = np.array([p.upper_bgr for p in palettes]).reshape(n, 3)
        self._leaf_lower = np.array([p.lower_bgr for p in palettes]).reshape(n, 3)
        self._leaf_vein = np.array([p.vein_bgr for p in palettes]).reshape(n, 3)

    def _prepare_branches(self) -> None:
        """Cut branches into short pieces: each gets its own depth order and width."""
        starts, ends, radii, albedos = [], [], [], []
        for branch in self.scene.branches:
            start, end = np.asarray(branch.start_m, float), np.asarray(branch.end_m, float)
            pieces = max(math.ceil(np.linalg.norm(end - start) / BRANCH_PIECE_M), 1)
            cuts = np.linspace(0.0, 1.0, pieces + 1)[:, None]
            points = start + cuts * (end - start)
            starts.extend(points[:-1])
            ends.extend(points[1:])
            radii.extend([branch.radius_m] * pieces)
            albedos.extend([branch.colour_bgr] * pieces)
        self._piece_starts = np.array(starts, dtype=float).reshape(-1, 3)
        self._piece_ends = np.array(ends, dtype=float).reshape(-1, 3)
        self._piece_radii = np.array(radii, dtype=float)
        self._piece_albedos = np.array(albedos, dtype=float).reshape(-1, 3)
        self._piece_mids = 0.5 * (self._piece_starts + self._piece_ends)
        self._piece_half_lengths = 0.5 * np.linalg.norm(
            self._piece_ends - self._piece_starts, axis=1
        )

    # --- per frame -----------------------------------------------------------------------------

    def _view(self, state: WorldState, T_base_cam: np.ndarray) -> _View:
        T_base_cam = np.asarray(T_base_cam, dtype=float)
        T_cam_base = invert_transform(T_base_cam)
        R = T_cam_base[:3, :3]
        sun = self.scene.sun
        return _View(
            R_cam_base=R,
            t_cam_base=T_cam_base[:3, 3],
            camera_m=T_base_cam[:3, 3],
            sun_base=self._sun_base,
            sun_cam=R @ self._sun_base,
            up_cam=R[:, 2],
            direct=float(sun.intensity * state.sun_factor),
            ambient=float(sun.ambient),
        )

    def _pose_leaves(self, state: WorldState, view: _View) -> _PosedLeaves:
        """All posed leaf points at once (outline, then vein points), as ``leaf_polygon_m``."""
        rotations = np.asarray(state.leaf_rotations, dtype=float).reshape(-1, 3, 3)
        axes = np.einsum("nij,nj->ni", rotations, self._leaf_axes)
        across = np.einsum("nij,nj->ni", rotations, self._leaf_across)
        normals = np.einsum("nij,nj->ni", rotations, self._leaf_normals)
        centres = np.asarray(state.leaf_centers_m, dtype=float).reshape(-1, 3)
        points = (
            centres[:, None, :]
            + self._leaf_local[:, :, :1] * axes[:, None, :]
            + self._leaf_local[:, :, 1:] * across[:, None, :]
        )
        return _PosedLeaves(points, view.to_camera(points), normals, across)

    def _project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3), Z clamped to the near plane, to pixels (..., 2)."""
        k = self.intrinsics
        z = np.maximum(points_cam[..., 2:3], NEAR_PLANE_M)
        focal = np.array([k.fx_px, k.fy_px])
        pixels = points_cam[..., :2] / z * focal + np.array([k.cx_px, k.cy_px])
        return np.clip(pixels, -MAX_DRAW_COORDINATE_PX, MAX_DRAW_COORDINATE_PX)

    def _on_screen(self, pixels: np.ndarray) -> np.ndarray:
        """Which point sets (n, m, 2) have a bounding box overlapping the image."""
        k = self.intrinsics
        low, high = pixels.min(axis=1), pixels.max(axis=1)
        return (
            (high[:, 0] >= -1.0)
            & (high[:, 1] >= -1.0)
            & (low[:, 0] <= k.width_px)
            & (low[:, 1] <= k.height_px)
        )

    # --- apples --------------------------------------------------------------------------------

    def _apple_draws(self, state: WorldState, view: _View, leaves: _PosedLeaves):
        """An apple and its stem per visible apple; the stem goes in front of the apple only when
        the camera looks into the stem cavity."""
        centres_base = np.asarray(state.apple_centers_m, dtype=float).reshape(-1, 3)
        centres_cam = view.to_camera(centres_base)
        occluders = self._shadow_casters(state, centres_base, view.sun_base)
        rotations = np.asarray(state.apple_rotations, dtype=float).reshape(-1, 3, 3)
        frames = view.R_cam_base @ rotations @ self._apple_frames
        stems = self._stems(centres_cam, frames[:, :, 2])
        stem_colour = tuple((STEM_COLOUR * (view.ambient + 0.6 * view.direct)).tolist())
        draws: list[tuple[float, Draw]] = []
        for index, centre in enumerate(centres_cam):
            radius = self._apple_radii[index]
            box = self._apple_box(centre, radius)
            if box is None:
                continue
            pose = _ApplePose(index, centre, frames[index], box)
            shadow = self._apple_shadow(index, centres_base, leaves, view, occluders)
            tangent_m = math.sqrt(float(centre @ centre) - radius * radius)
            draws.append((tangent_m, partial(self._draw_apple, pose, shadow, view)))
            if stems[index] is None:
                continue
            into_cavity = -float(frames[index, :, 2] @ centre) / math.sqrt(float(centre @ centre))
            stem_order = -1e-6 if into_cavity > CAVITY_VISIBLE_COS else 1e-6
            draws.append((tangent_m + stem_order, partial(_draw_rod, stems[index], stem_colour)))
        return draws

    def _stems(self, centres_cam: np.ndarray, stem_axes_cam: np.ndarray) -> list[_Rod | None]:
        """Every apple's stem, from the bottom of its cavity to its pivot, as a rod."""
        radii = self._apple_radii[:, None]
        bases = centres_cam + stem_axes_cam * (radii * STEM_INTO_CAVITY)
        tips = centres_cam + stem_axes_cam * (radii + self._stem_lengths[:, None])
        return self._rods(bases, tips, np.full(len(bases), STEM_RADIUS_M))

    def _rods(self, starts_cam, ends_cam, radii_m) -> list[_Rod | None]:
        """Thin cylinders (camera frame) as lines of their projected widths, clipped to the
        near plane; None for those entirely behind it."""
        starts, ends, kept = _clip_segments_near(starts_cam, ends_cam)
        depths = np.maximum(0.5 * (starts[:, 2] + ends[:, 2]), NEAR_PLANE_M)
        widths = np.maximum(np.round(2.0 * radii_m * self.intrinsics.fx_px / depths), 1).astype(int)
        start_px = _fixed_point(self._project(starts)).tolist()
        end_px = _fixed_point(self._project(ends)).tolist()
        return [
            _Rod(tuple(start_px[k]), tuple(end_px[k]), int(widths[k])) if kept[k] else None
            for k in range(len(starts))
        ]

    def _apple_box(self, centre_cam: np.ndarray, radius_m: float):
        """Pixel bounding box (u0, u1, v0, v1), end-exclusive, of a sphere's image, or None.

        The box is that of the exact image ellipse (its half-widths are 2 sqrt(n20), 2 sqrt(n02)
        in px), padded by a pixel; a sphere reaching behind the camera's plane gets the image.
        """
        k = self.intrinsics
        if float(centre_cam @ centre_cam) <= radius_m * radius_m or centre_cam[2] <= -radius_m:
            return None
        if centre_cam[2] > radius_m:
            xg, yg, n20, _, n02 = project_sphere(centre_cam, radius_m)
            u, v = xg * k.fx_px + k.cx_px, yg * k.fy_px + k.cy_px
            half_u = 2.0 * math.sqrt(n20) * k.fx_px + 1.0
            half_v = 2.0 * math.sqrt(n02) * k.fy_px + 1.0
            u0, u1 = max(math.floor(u - half_u), 0), min(math.ceil(u + half_u) + 1, k.width_px)
            v0, v1 = max(math.floor(v - half_v), 0), min(math.ceil(v + half_v) + 1, k.height_px)
        else:
            u0, u1, v0, v1 = 0, k.width_px, 0, k.height_px
        if u0 >= u1 or v0 >= v1:
            return None
        return u0, u1, v0, v1

    def _draw_apple(self, pose: _ApplePose, shadow, view: _View, radiance, labels) -> None:
        """Ray-trace one apple inside its box: exact hits, textured and lit, written in place.

        The ray d = (x, y, 1) hits the sphere at t d with t the smaller root of
        |d|^2 t^2 - 2 (d . c) t + |c|^2 - r^2 = 0. Dot products of the normal n = (t d - c) / r
        with a fixed vector e are t (d . e) / r - (c . e) / r, where d . e is a row plus a
        column vector: every per-pixel step is a cheap contiguous float32 operation.
        """
        u0, u1, v0, v1 = pose.box
        x, y = self._ray_x[u0:u1], self._ray_y[v0:v1]
        radius = float(self._apple_radii[pose.index])
        centre = pose.centre
        cx, cy, cz = (float(v) for v in centre)
        b = (x * cx)[None, :] + (y * cy + cz)[:, None]
        disc = b * b - self._ray_norm_sq[v0:v1, u0:u1] * (cx * cx + cy * cy + cz * cz - radius**2)
        hit = disc > 0.0
        if cz <= radius:
            hit &= b > 0.0
        if not hit.any():
            return
        root = np.sqrt(np.maximum(disc, 0.0))
        t = (b - root) * self._inv_ray_norm_sq[v0:v1, u0:u1]
        inv_norm = self._inv_ray_norm[v0:v1, u0:u1]

        def ray_dot(e: np.ndarray) -> np.ndarray:
            return (x * float(e[0]))[None, :] + (y * float(e[1]) + float(e[2]))[:, None]

        def normal_dot(e: np.ndarray) -> np.ndarray:
            return t * ray_dot(e / radius) - float(centre @ e) / radius

        stem = pose.frame[:, 2]
        sun = view.sun_cam
        m1, m2, m3 = normal_dot(pose.frame[:, 0]), normal_dot(pose.frame[:, 1]), normal_dot(stem)
        ring, azimuth = cv2.cartToPolar(m1, m2)
        polar = cv2.phase(m3, ring)
        half_scale = 1.0 / np.sqrt(np.maximum(2.0 - 2.0 * ray_dot(sun) * inv_norm, 1e-6))
        cos_sun = normal_dot(sun)
        cos_half = (cos_sun + root * inv_norm * (1.0 / radius)) * half_scale
        stem_half = (float(stem @ sun) - ray_dot(stem) * inv_norm) * half_scale
        cos_sun, cos_half = _bend_into_cavities(
            polar, ring, m3, cos_sun, cos_half, float(stem @ sun), stem_half
        )
        albedo, gloss = self._skin_lookup(pose.index, azimuth, polar)
        sun_spec = self.scene.sun
        glare = cv2.exp(cv2.log(np.maximum(cos_half, 1e-6)) * np.float32(sun_spec.shininess))
        glare *= gloss * np.float32(sun_spec.specular * view.direct)
        sunlit = np.maximum(cos_sun, 0.0)
        glare *= sunlit > 0.0
        if shadow is not None:
            visibility = self._sun_visibility(shadow, normal_dot, radius)
            sunlit *= visibility
            glare *= visibility
        light = view.ambient * (HEMISPHERE_BASE + HEMISPHERE_GAIN * normal_dot(view.up_cam))
        light += view.direct * sunlit
        shaded = albedo * cv2.merge([light, light, light]) + cv2.merge([glare, glare, glare])
        mask = hit.view(np.uint8)
        cv2.copyTo(shaded, mask, radiance[v0:v1, u0:u1])
        cv2.copyTo(np.full(hit.shape, pose.index, np.int32), mask, labels[v0:v1, u0:u1])

    def _skin_lookup(self, index: int, azimuth: np.ndarray, polar: np.ndarray):
        """BGR albedo (h, w, 3) and gloss (h, w) at apple-local azimuth and polar angle (rad)."""
        map_x = azimuth * np.float32(SKIN_COLUMNS / (2.0 * np.pi)) - np.float32(0.5)
        map_y = polar * np.float32(SKIN_ROWS / np.pi) + np.float32(0.5)
        albedo = cv2.remap(
            self._skin_albedo[index], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP
        )
        gloss = cv2.remap(
            self._skin_gloss[index], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP
        )
        return albedo, gloss

    def _sun_visibility(self, shadow: _ShadowMap, normal_dot, radius: float) -> np.ndarray:
        """Share of direct sun (0..1) reaching each surface point, from the apple's shadow map."""
        scale = radius * shadow.px_per_m
        offset = np.float32(SHADOW_MAP_PX / 2 - 0.5)
        map_x = normal_dot(shadow.u_axis_cam * scale) + offset
        map_y = normal_dot(shadow.v_axis_cam * scale) + offset
        return 1.0 - cv2.remap(shadow.coverage, map_x, map_y, cv2.INTER_LINEAR)

    def _shadow_casters(self, state: WorldState, apple_centres: np.ndarray, sun: np.ndarray):
        """For every apple, which leaves, other apples and branch pieces may shade it: those on
        the sun's side of its centre whose shadow can reach it (boolean matrices)."""
        radii = self._apple_radii[:, None]
        leaf_centres = np.asarray(state.leaf_centers_m, dtype=float).reshape(-1, 3)
        leaf_offsets = leaf_centres[None, :, :] - apple_centres[:, None, :]
        by_leaves = _in_sun_path(leaf_offsets, sun, radii + 0.6 * self._leaf_lengths[None, :])
        apple_offsets = apple_centres[None, :, :] - apple_centres[:, None, :]
        by_apples = _in_sun_path(apple_offsets, sun, radii + self._apple_radii[None, :])
        np.fill_diagonal(by_apples, False)
        piece_offsets = self._piece_mids[None, :, :] - apple_centres[:, None, :]
        piece_reach = radii + self._piece_half_lengths[None, :] + self._piece_radii[None, :]
        by_pieces = _in_sun_path(piece_offsets, sun, piece_reach)
        return by_leaves, by_apples, by_pieces

    def _apple_shadow(self, index, centres_base, leaves: _PosedLeaves, view: _View, occluders):
        """Orthographic shadow map of the occluders between an apple and the sun, rasterised
        onto the plane through the apple's centre perpendicular to the sun; None when nothing
        can shade the apple or shadows are off."""
        by_leaves, by_apples, by_pieces = (matrix[index] for matrix in occluders)
        if not self.scene.sun.shadows or not (
            by_leaves.any() or by_apples.any() or by_pieces.any()
        ):
            return None
        sun = view.sun_base
        centre = centres_base[index]
        u_axis, v_axis = _perpendicular_pair(sun)
        px_per_m = SHADOW_MAP_PX / (2.0 * SHADOW_MAP_EXTENT * self._apple_radii[index])
        offset = SHADOW_MAP_PX / 2 - 0.5

        def to_map(points: np.ndarray) -> np.ndarray:
            relative = points - centre
            mapped = np.stack([relative @ u_axis, relative @ v_axis], axis=-1) * px_per_m + offset
            return _fixed_point(mapped)

        coverage = np.zeros((SHADOW_MAP_PX, SHADOW_MAP_PX), dtype=np.float32)
        for outline in to_map(leaves.points_base[by_leaves, :LEAF_OUTLINE_POINTS]):
            cv2.fillPoly(coverage, [outline], LEAF_OPACITY, shift=SUBPIXEL_BITS)
        apple_radii_px = np.round(self._apple_radii * px_per_m * SUBPIXEL_SCALE).astype(int)
        for k, centre_px in zip(
            np.flatnonzero(by_apples), to_map(centres_base[by_apples]), strict=True
        ):
            cv2.circle(
                coverage, tuple(centre_px), int(apple_radii_px[k]), 1.0, -1, shift=SUBPIXEL_BITS
            )
        piece_widths = np.maximum(np.round(2.0 * self._piece_radii * px_per_m), 1).astype(int)
        starts, ends = to_map(self._piece_starts[by_pieces]), to_map(self._piece_ends[by_pieces])
        for k, start, end in zip(np.flatnonzero(by_pieces), starts, ends, strict=True):
            cv2.line(
                coverage, tuple(start), tuple(end), 1.0, int(piece_widths[k]), shift=SUBPIXEL_BITS
            )
        return _ShadowMap(coverage, view.R_cam_base @ u_axis, view.R_cam_base @ v_axis, px_per_m)

    # --- leaves --------------------------------------------------------------------------------

    def _leaf_draws(self, state: WorldState, view: _View, leaves: _PosedLeaves):
        """Everything per leaf is projected and shaded here at once; each draw only rasterises."""
        if len(self.scene.leaves) == 0:
            return []
        blade_colours, vein_colours = self._shade_leaves(state, view, leaves)
        depths = leaves.points_cam[:, :LEAF_OUTLINE_POINTS, 2]
        nearest, farthest = depths.min(axis=1), depths.max(axis=1)
        pixels = self._project(leaves.points_cam)
        on_screen = self._on_screen(pixels[:, :LEAF_OUTLINE_POINTS])
        fixed = _fixed_point(pixels)
        midribs_px = np.linalg.norm(pixels[:, LEAF_OUTLINE_POINTS // 2] - pixels[:, 0], axis=1)
        petioles = self._rods(
            view.to_camera(self._leaf_pivots),
            leaves.points_cam[:, 0],
            np.full(len(self._leaf_pivots), PETIOLE_RADIUS_M),
        )
        petiole_colours = (vein_colours * 0.7).tolist()
        distances = np.linalg.norm(view.to_camera(np.asarray(state.leaf_centers_m, float)), axis=1)
        blades, veins = blade_colours.tolist(), vein_colours.tolist()
        draws: list[tuple[float, Draw]] = []
        for j in range(len(self.scene.leaves)):
            if farthest[j] <= NEAR_PLANE_M:
                continue
            if nearest[j] <= NEAR_PLANE_M:
                colour = tuple(float(c) for c in blade_colours[j].mean(axis=0))
                clipped = partial(self._draw_clipped_leaf, j, leaves.points_cam[j], colour)
                draws.append((float(distances[j]), clipped))
                continue
            if not on_screen[j]:
                continue
            leaf = _LeafDraw(
                label=LEAF_LABEL_OFFSET + j,
                points=fixed[j],
                colours=(tuple(blades[j][0]), tuple(blades[j][1])),
                vein=tuple(veins[j]),
                midrib_px=float(midribs_px[j]),
                petiole=petioles[j],
                petiole_colour=tuple(petiole_colours[j]),
            )
            draws.append((float(distances[j]), partial(self._draw_leaf, leaf)))
        return draws

    def _shade_leaves(self, state: WorldState, view: _View, leaves: _PosedLeaves):
        """Flat colours (n, 2, 3) of both blade halves and (n, 3) of the veins of every leaf.

        The blade is folded slightly along the midrib, so its two halves catch the sun
        differently. The camera sees the upper side (leaf colour) or the paler underside; a side
        facing away from the sun glows with the yellower light the leaf transmits.
        """
        centres = np.asarray(state.leaf_centers_m, dtype=float).reshape(-1, 3)
        to_camera = view.camera_m - centres
        to_camera /= np.linalg.norm(to_camera, axis=1, keepdims=True)
        side = np.where(np.sum(leaves.normals * to_camera, axis=1) >= 0.0, 1.0, -1.0)
        albedo = np.where(side[:, None] > 0, self._leaf_upper, self._leaf_lower)
        fold_n, fold_a = math.cos(LEAF_FOLD_RAD), math.sin(LEAF_FOLD_RAD)
        halves = np.stack(
            [
                fold_n * leaves.normals - fold_a * leaves.across,
                fold_n * leaves.normals + fold_a * leaves.across,
            ],
            axis=1,
        )
        halves *= side[:, None, None]
        sun = view.sun_base
        cos_sun = halves @ sun
        apples = np.asarray(state.apple_centers_m, dtype=float).reshape(-1, 3)
        sunlight = view.direct * self._leaf_sunlight(centres, apples, sun)
        front_lit = cos_sun > 0.0
        diffuse = np.where(front_lit, cos_sun, -LEAF_TRANSMISSION * cos_sun) * sunlight[:, None]
        hemisphere = view.ambient * (HEMISPHERE_BASE + HEMISPHERE_GAIN * halves[..., 2])
        half_vectors = to_camera + sun
        half_vectors /= np.maximum(np.linalg.norm(half_vectors, axis=1, keepdims=True), 1e-9)
        cos_half = np.maximum(np.einsum("nhk,nk->nh", halves, half_vectors), 0.0)
        sheen = LEAF_SPECULAR * sunlight[:, None] * cos_half**LEAF_SHININESS * front_lit
        tint = np.where(front_lit[..., None], 1.0, LEAF_TRANSMISSION_TINT)
        light = hemisphere[..., None] + tint * diffuse[..., None]
        blades = albedo[:, None, :] * light + sheen[..., None]
        veins = self._leaf_vein * (hemisphere.mean(axis=1) + diffuse.mean(axis=1))[:, None]
        return blades, veins

    def _leaf_sunlight(self, leaf_centres: np.ndarray, apple_centres: np.ndarray, sun: np.ndarray):
        """Share of direct sun per leaf: each leaf or apple on its sun side close to the sun ray
        through its centre puts it into partial shade (a cheap stand-in for leaf shadow maps)."""
        if not self.scene.sun.shadows:
            return np.ones(len(leaf_centres))
        offsets = leaf_centres[None, :, :] - leaf_centres[:, None, :]
        reach = 0.3 * (self._leaf_lengths[:, None] + self._leaf_lengths[None, :])
        by_leaves = _in_sun_path(offsets, sun, reach, min_along_m=0.01).sum(axis=1)
        offsets = apple_centres[None, :, :] - leaf_centres[:, None, :]
        reach = self._apple_radii[None, :] + 0.2 * self._leaf_lengths[:, None]
        by_apples = _in_sun_path(offsets, sun, reach).sum(axis=1)
        return PARTIAL_SHADE ** (by_leaves + by_apples)

    def _draw_leaf(self, leaf: _LeafDraw, radiance, labels) -> None:
        """Petiole, two blade halves, midrib and (when near) side veins of one leaf."""
        vein = leaf.vein
        if leaf.petiole is not None:
            _draw_rod(leaf.petiole, leaf.petiole_colour, radiance, labels)
        tip = LEAF_OUTLINE_POINTS // 2
        outline = leaf.points[:LEAF_OUTLINE_POINTS]
        second_half = np.concatenate([outline[tip:], outline[:1]])
        cv2.fillPoly(radiance, [outline[: tip + 1]], leaf.colours[0], shift=SUBPIXEL_BITS)
        cv2.fillPoly(radiance, [second_half], leaf.colours[1], shift=SUBPIXEL_BITS)
        cv2.fillPoly(labels, [outline], leaf.label, shift=SUBPIXEL_BITS)
        midrib_width = 2 if leaf.midrib_px > THICK_MIDRIB_LENGTH_PX else 1
        cv2.line(
            radiance,
            tuple(outline[0]),
            tuple(outline[tip]),
            vein,
            midrib_width,
            shift=SUBPIXEL_BITS,
        )
        if leaf.midrib_px > VEIN_MIN_LENGTH_PX:
            vein_points = leaf.points[LEAF_OUTLINE_POINTS:]
            for start in range(0, VEIN_POINTS, 3):
                origin = tuple(vein_points[start])
                for end in (start + 1, start + 2):
                    cv2.line(
                        radiance, origin, tuple(vein_points[end]), vein, 1, shift=SUBPIXEL_BITS
                    )

    def _draw_clipped_leaf(self, j: int, points_cam: np.ndarray, colour, radiance, labels) -> None:
        """A leaf crossing the near plane: its clipped blade in one flat colour."""
        clipped = _clip_polygon_near(points_cam[:LEAF_OUTLINE_POINTS])
        if len(clipped) < 3:
            return
        outline = _fixed_point(self._project(clipped))
        cv2.fillPoly(radiance, [outline], colour, shift=SUBPIXEL_BITS)
        cv2.fillPoly(labels, [outline], LEAF_LABEL_OFFSET + j, shift=SUBPIXEL_BITS)

    # --- branches ------------------------------------------------------------------------------

    def _branch_draws(self, view: _View):
        """Branch pieces as quads of their projected width (flat ends, so that pieces of one
        branch join seamlessly), with a lit stripe on the side facing the sun."""
        if len(self._piece_starts) == 0:
            return []
        starts, ends = view.to_camera(self._piece_starts), view.to_camera(self._piece_ends)
        starts, ends, kept = _clip_segments_near(starts, ends)
        start_px, end_px = self._project(starts), self._project(ends)
        depths = np.maximum(0.5 * (starts[:, 2] + ends[:, 2]), NEAR_PLANE_M)
        widths_px = np.maximum(2.0 * self._piece_radii * self.intrinsics.fx_px / depths, 1.0)
        along = end_px - start_px
        normals = np.column_stack([-along[:, 1], along[:, 0]])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
        normals *= np.where(normals @ view.sun_cam[:2] < 0.0, -1.0, 1.0)[:, None]
        half = normals * (0.5 * widths_px)[:, None]
        body = _fixed_point(
            np.stack([start_px + half, end_px + half, end_px - half, start_px - half], axis=1)
        )
        stripe_centre = normals * (0.22 * widths_px)[:, None]
        stripe_half = normals * (0.14 * widths_px)[:, None]
        stripe = _fixed_point(
            np.stack(
                [
                    start_px + stripe_centre + stripe_half,
                    end_px + stripe_centre + stripe_half,
                    end_px + stripe_centre - stripe_half,
                    start_px + stripe_centre - stripe_half,
                ],
                axis=1,
            )
        )
        shade, lit = self._branch_colours(view)
        distances = np.linalg.norm(0.5 * (starts + ends), axis=1)
        on_screen = self._on_screen(np.stack([start_px, end_px], axis=1))
        draws: list[tuple[float, Draw]] = []
        for k in np.flatnonzero(kept & on_screen):
            has_stripe = widths_px[k] >= BRANCH_STRIPE_MIN_PX
            draw = partial(
                _draw_branch_piece, body[k], stripe[k] if has_stripe else None, shade[k], lit[k]
            )
            draws.append((float(distances[k]), draw))
        return draws

    def _branch_colours(self, view: _View) -> tuple[list, list]:
        """Shaded and sunlit bark colour per piece, from the angle between branch and sun."""
        axes = self._piece_ends - self._piece_starts
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        across_sun = np.sqrt(np.clip(1.0 - (axes @ view.sun_base) ** 2, 0.0, 1.0))
        hemisphere = view.ambient * HEMISPHERE_BASE
        shade = (
            self._piece_albedos * (hemisphere + BRANCH_SHADE * view.direct * across_sun)[:, None]
        )
        lit = self._piece_albedos * (hemisphere + 0.8 * view.direct * across_sun)[:, None]
        return [tuple(c) for c in shade.tolist()], [tuple(c) for c in lit.tolist()]


@dataclass(frozen=True)
class _LeafDraw:
    """A leaf ready to rasterise: label, fixed-point outline and vein points, flat colours of
    the two halves and the veins, projected midrib length (px), the petiole and its colour."""

    label: int
    points: np.ndarray
    colours: tuple[tuple[float, ...], tuple[float, ...]]
    vein: tuple[float, ...]
    midrib_px: float
    petiole: _Rod | None
    petiole_colour: tuple[float, ...]


@dataclass(frozen=True)
class _Rod:
    """A thin cylinder ready to draw: fixed-point end pixels and line width (px)."""

    start: tuple[int, int]
    end: tuple[int, int]
    width_px: int


def _draw_rod(rod: _Rod, colour, radiance, labels) -> None:
    cv2.line(radiance, rod.start, rod.end, colour, rod.width_px, shift=SUBPIXEL_BITS)
    cv2.line(labels, rod.start, rod.end, BRANCH_LABEL, rod.width_px, shift=SUBPIXEL_BITS)


def _draw_branch_piece(body, stripe, shade, lit, radiance, labels) -> None:
    cv2.fillConvexPoly(radiance, body, shade, shift=SUBPIXEL_BITS)
    cv2.fillConvexPoly(labels, body, BRANCH_LABEL, shift=SUBPIXEL_BITS)
    if stripe is not None:
        cv2.fillConvexPoly(radiance, stripe, lit, shift=SUBPIXEL_BITS)


def _bend_into_cavities(polar, ring, m3, cos_sun, cos_half, stem_sun, stem_half):
    """Sun and half-vector cosines with the normals in the stem and calyx cavities tilted.

    In a cavity the wall faces its axis: the normal n becomes n + w (p - (n . p) n), normalised,
    with p the pole (the stem axis e3, or -e3 at the calyx) and w a bump over the angle from the
    pole that vanishes at the cavity's bottom and rim. Writing s = +-w (sign of the pole) and
    using n . e3 = m3, |n x e3| = ring, the tilted cosine with any unit vector l is
    ((1 - s m3) (n . l) + s (e3 . l)) / sqrt(1 + s^2 ring^2): dense and cheap, no gather.
    """
    stem_share = np.minimum(polar * np.float32(1.0 / STEM_CAVITY_RAD), 1.0)
    calyx_share = np.minimum((np.float32(np.pi) - polar) * np.float32(1.0 / CALYX_CAVITY_RAD), 1.0)
    stem_bump = np.float32(4.0 * STEM_CAVITY_SLOPE) * stem_share * (1.0 - stem_share)
    calyx_bump = np.float32(4.0 * CALYX_CAVITY_SLOPE) * calyx_share * (1.0 - calyx_share)
    tilt = (stem_bump - calyx_bump) / np.maximum(ring, 1e-3)
    keep = 1.0 - tilt * m3
    inv_length = 1.0 / np.sqrt(1.0 + (tilt * ring) ** 2)
    bent_sun = (keep * cos_sun + tilt * np.float32(stem_sun)) * inv_length
    bent_half = (keep * cos_half + tilt * stem_half) * inv_length
    return bent_sun, bent_half


# --- background --------------------------------------------------------------------------------


class _Backdrop:
    """The far background: a picture on a vertical plane behind the tree, facing the robot.

    The plane stands ``distance_m`` behind the fruit's centroid as seen from the robot base (the
    origin); its picture is warped into the image by the plane's homography, which gives the
    right perspective for any camera pose (a camera looking up sees more sky). Rays that miss the
    plane (looking back past the robot) see the same picture on a mirror plane behind the robot.
    """

    def __init__(self, scene: SceneSpec, intrinsics: CameraIntrinsics) -> None:
        spec = scene.background
        self.intrinsics = intrinsics
        focus = _scene_focus(scene)
        toward = np.array([focus[0], focus[1], 0.0])
        length = float(np.linalg.norm(toward))
        toward = toward / length if length > 1e-6 else np.array([1.0, 0.0, 0.0])
        plane_distance = float(toward @ focus) + spec.distance_m
        eye_distance = spec.distance_m + EYE_STANDOFF_M
        ground = float(focus[2]) - GROUND_BELOW_FRUIT_M
        half_fov_tan = intrinsics.height_px / (2.0 * intrinsics.fy_px)
        treeline = float(focus[2]) + half_fov_tan * eye_distance * (1.0 - 2.0 * spec.sky_fraction)
        treeline = max(treeline, ground + MIN_CANOPY_HEIGHT_M)
        self.layout = BackdropLayout(
            texel_m=BACKDROP_TEXEL_M,
            half_width_m=BACKDROP_HALF_WIDTH_M,
            top_m=treeline + BACKDROP_ABOVE_M,
            bottom_m=ground - BACKDROP_BELOW_M,
            ground_m=ground,
            treeline_m=treeline,
            eye_height_m=float(focus[2]),
            eye_distance_m=eye_distance,
        )
        self.texture = background_texture(spec, self.layout)
        self._toward = toward
        self._planes = [self._plane(toward, plane_distance), self._plane(-toward, plane_distance)]

    def _plane(self, toward: np.ndarray, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(centre of texel (0, 0), column direction) of the plane ``distance_m`` along
        ``toward``; columns run to the right of a viewer looking along ``toward``, so the picture
        is never mirrored."""
        up = np.array([0.0, 0.0, 1.0])
        right = np.cross(toward, up)
        half_texel = 0.5 * self.layout.texel_m
        origin = (
            toward * distance_m
            + right * (-self.layout.half_width_m + half_texel)
            + up * (self.layout.top_m - half_texel)
        )
        return origin, right

    def render(self, view: _View, sun_factor: float) -> np.ndarray:
        """The background image (H, W, 3) float32 for this view."""
        k = self.intrinsics
        size = (k.width_px, k.height_px)
        facing = self._corner_rays() @ (view.R_cam_base @ self._toward)
        if facing.min() > 0.0:
            image = self._warp(self._planes[0], view, size)
        elif facing.max() <= 0.0:
            image = self._warp(self._planes[1], view, size)
        else:
            image = self._warp(self._planes[0], view, size)
            behind = self._warp(self._planes[1], view, size)
            mask = np.zeros((k.height_px, k.width_px), dtype=np.uint8)
            polygon = _clip_polygon_to_positive(self._corners(), -facing)
            cv2.fillPoly(mask, [_fixed_point(polygon)], 255, shift=SUBPIXEL_BITS)
            cv2.copyTo(behind, mask, image)
        if sun_factor != 1.0:
            image *= np.float32(1.0 - BACKDROP_SUN_SHARE * (1.0 - sun_factor))
        return image

    def _warp(self, plane, view: _View, size: tuple[int, int]) -> np.ndarray:
        """The plane's picture in the image: homography K [R c texel, -R up texel, R o + t]."""
        origin, right = plane
        R = view.R_cam_base
        texel = self.layout.texel_m
        columns = np.column_stack(
            [R @ right * texel, -R[:, 2] * texel, R @ origin + view.t_cam_base]
        )
        return cv2.warpPerspective(
            self.texture,
            self.intrinsics.matrix @ columns,
            size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )

    def _corners(self) -> np.ndarray:
        """The image's outer corners (px)."""
        right, bottom = self.intrinsics.width_px - 0.5, self.intrinsics.height_px - 0.5
        return np.array([[-0.5, -0.5], [right, -0.5], [right, bottom], [-0.5, bottom]])

    def _corner_rays(self) -> np.ndarray:
        """Rays (4, 3) through the image corners, camera frame."""
        return np.column_stack([self.intrinsics.to_normalised(self._corners()), np.ones(4)])


# --- geometry helpers --------------------------------------------------------------------------


def _scene_focus(scene: SceneSpec) -> np.ndarray:
    """Where the tree is (m): the apples' centroid, else the leaves', else 1 m ahead."""
    if scene.apples:
        return np.mean([apple.center_m for apple in scene.apples], axis=0)
    if scene.leaves:
        return np.mean([leaf.center_m for leaf in scene.leaves], axis=0)
    return np.array([1.0, 0.0, 0.0])


def _frame_around(axis: np.ndarray) -> np.ndarray:
    """A right-handed orthonormal frame (columns e1, e2, e3) with e3 along ``axis``."""
    e3 = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    e1, e2 = _perpendicular_pair(e3)
    return np.column_stack([e1, e2, e3])


def _perpendicular_pair(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (u, v) with (u, v, direction) right-handed and orthonormal."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(helper, direction)
    u /= np.linalg.norm(u)
    return u, np.cross(direction, u)


def _in_sun_path(offsets: np.ndarray, sun: np.ndarray, reach_m, min_along_m: float = 0.0):
    """Which offsets (..., 3) from a point lie towards the sun within ``reach_m`` of its ray."""
    along = offsets @ sun
    across_sq = np.sum(offsets * offsets, axis=-1) - along * along
    return (along > min_along_m) & (across_sq < np.square(reach_m))


def _leaf_local_points(length_m: float, width_m: float) -> np.ndarray:
    """The leaf outline (as ``leaf_outline_local``) followed by side-vein points, in the blade's
    (along midrib, across) coordinates (m): per vein pair a start on the midrib and two ends
    towards the margins."""
    outline = leaf_outline_local(length_m, width_m)
    tip = LEAF_OUTLINE_POINTS // 2
    half_length = 0.5 * length_m
    veins = []
    for start in VEIN_STARTS:
        end_along = (start + VEIN_REACH) * half_length
        end_across = VEIN_SPAN * np.interp(end_along, outline[: tip + 1, 0], outline[: tip + 1, 1])
        veins.extend(
            [[start * half_length, 0.0], [end_along, end_across], [end_along, -end_across]]
        )
    return np.concatenate([outline, np.array(veins)])


def _fixed_point(pixels: np.ndarray) -> np.ndarray:
    """Pixel coordinates to OpenCV's fixed-point drawing coordinates (SUBPIXEL_BITS)."""
    return np.round(np.asarray(pixels) * SUBPIXEL_SCALE).astype(np.int32)


def _clip_segments_near(starts: np.ndarray, ends: np.ndarray):
    """Camera-frame segments (n, 3) cut to their parts in front of the near plane; also which
    segments keep any part."""
    z0, z1 = starts[:, 2], ends[:, 2]
    kept = (z0 > NEAR_PLANE_M) | (z1 > NEAR_PLANE_M)
    denominator = np.where(np.abs(z1 - z0) > 1e-12, z1 - z0, 1e-12)
    crossing = starts + (ends - starts) * ((NEAR_PLANE_M - z0) / denominator)[:, None]
    starts = np.where((z0 < NEAR_PLANE_M)[:, None], crossing, starts)
    ends = np.where((z1 < NEAR_PLANE_M)[:, None], crossing, ends)
    return starts, ends, kept


def _clip_polygon_near(polygon: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (n, 3) to Z >= NEAR_PLANE_M."""
    return _clip_polygon_to_positive(polygon, polygon[:, 2] - NEAR_PLANE_M)


def _clip_polygon_to_positive(corners: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The part of a convex polygon where a linear function, given at its corners, is >= 0."""
    kept = []
    count = len(corners)
    for i in range(count):
        j = (i + 1) % count
        if values[i] >= 0.0:
            kept.append(corners[i])
        if (values[i] >= 0.0) != (values[j] >= 0.0):
            share = values[i] / (values[i] - values[j])
            kept.append(corners[i] + share * (corners[j] - corners[i]))
    return np.array(kept).reshape(-1, corners.shape[1])
