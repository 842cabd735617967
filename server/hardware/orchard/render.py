"""The orchard renderer: radiance and object labels of what the simulated Xtion sees.

Drawing order is the painter's algorithm: the background plane is warped in first, then apples,
leaves and branch pieces are drawn from far to near, each sorted by its distance from the camera
(apples by the length of the tangent from the camera to the sphere, which orders
non-intersecting spheres correctly). Objects that interpenetrate (a leaf pushed through an
apple) are therefore resolved as a whole, not per pixel. Apples are ray-traced exactly inside
their projected bounding boxes, so an unoccluded apple's silhouette is the analytic image
ellipse of its sphere; leaves and branches are rasterised as OpenCV polygons. A slight lens blur
(3x3 Gaussian) finally softens the radiance, standing in for optics and anti-aliasing; labels
stay exact.

Labels: -1 background, -2 branches (also apple stems and leaf petioles), 0..n-1 the apple's index
in ``scene.apples``, 1000 + j for leaf j of ``scene.leaves``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial

import cv2
import numpy as np

from server.engine.camera import CameraIntrinsics
from server.engine.features import project_sphere
from server.engine.spatial import invert_transform
from server.hardware.orchard.scene import (
    LEAF_OUTLINE_POINTS,
    BackgroundSpec,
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
    FlatLayout,
    apple_skin_texture,
    background_texture,
    ground_texture,
    leaf_palette,
    overhead_texture,
)

BACKGROUND_LABEL = -1
BRANCH_LABEL = -2
LEAF_LABEL_OFFSET = 1000

# Geometry and rasterisation: near clipping plane (m), lens blur sigma (px), OpenCV fixed point.
NEAR_PLANE_M = 0.02
LENS_BLUR_PX = 0.6
SUBPIXEL_BITS = 4
SUBPIXEL_SCALE = float(1 << SUBPIXEL_BITS)
MAX_DRAW_COORDINATE_PX = 1.0e5

# Sky light: ambient * (BASE + GAIN * n_z), brighter on upward-facing surfaces.
HEMISPHERE_BASE = 0.75
HEMISPHERE_GAIN = 0.25

# Apples: stem rod, cavity tilt (bump height as tan of the tilt), levels of detail, 8-bit skins.

STEM_RADIUS_M = 0.0015
STEM_COLOUR = np.array([0.07, 0.15, 0.20])
STEM_INTO_CAVITY = 0.85
STEM_CAVITY_SLOPE = 1.2
CALYX_CAVITY_SLOPE = 0.6
CAVITY_VISIBLE_COS = 0.5
CAVITY_BOX_MARGIN = 1.25
CAVITY_MIN_APPLE_RADIUS_PX = 48
CAP_OUTLINE_POINTS = 12
SKIN_LEVELS = 255.0
MIN_GLARE_EXPONENT = -40.0
EVERYTHING = slice(None)
CAVITIES = (
    (1.0, STEM_CAVITY_RAD, STEM_CAVITY_SLOPE),
    (-1.0, CALYX_CAVITY_RAD, -CALYX_CAVITY_SLOPE),
)

# Shadows: per-apple map size (px) and reach (apple radii); shares of sunlight blocked/kept.
SHADOW_MAP_PX = 128
SHADOW_MAP_EXTENT = 1.05
LEAF_OPACITY = 0.85
PARTIAL_SHADE = 0.4

# Leaves: fold of the halves, light passing through (share, BGR tint), sheen, veins (fractions
# of the blade length from its centre, px thresholds), point indices of outline and veins.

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
LEAF_POINTS = LEAF_OUTLINE_POINTS + 3 * len(VEIN_STARTS)
FIRST_HALF = np.arange(LEAF_OUTLINE_POINTS // 2 + 1)
SECOND_HALF = np.append(np.arange(LEAF_OUTLINE_POINTS // 2, LEAF_OUTLINE_POINTS), 0)
MIDRIB = np.array([0, LEAF_OUTLINE_POINTS // 2])
VEIN_CHEVRONS = np.array([[3 * k + 1, 3 * k, 3 * k + 2] for k in range(len(VEIN_STARTS))])

# Branches: piece length (m), shading bands (ambient and sun shares), bark fissures.
BRANCH_PIECE_M = 0.12
BRANCH_BANDS_MIN_PX = 4.0
BRANCH_BAND_LIGHT = ((0.7, 0.08), (1.0, 0.4), (1.0, 0.85))
BARK_FISSURES = 4
BARK_FISSURE_MIN_PX = 14.0

# Background pictures (m): the vertical one and the overhead / ground fallbacks.
BACKDROP_TEXEL_M = 0.03
BACKDROP_HALF_WIDTH_M = 25.0
BACKDROP_ABOVE_M = 16.0
BACKDROP_BELOW_M = 6.0
GROUND_BELOW_FRUIT_M = 1.3
MIN_CANOPY_HEIGHT_M = 1.6
EYE_STANDOFF_M = 0.5
BACKDROP_SUN_SHARE = 0.4
OVERHEAD_TEXEL_M = 1.0
OVERHEAD_HALF_SIZE_M = 200.0
OVERHEAD_HEIGHT_M = 30.0
GROUND_TEXEL_M = 0.04
GROUND_HALF_SIZE_M = 15.0
WALL_PYRAMID_LEVELS = 3
WALL_MARGIN_TEXELS = 8

Draw = Callable[[np.ndarray, np.ndarray], None]
Box = tuple[int, int, int, int]
Colour = tuple[float, ...]


def _cap_outline(pole_sign: float, cap_rad: float) -> np.ndarray:
    """Pole and rim points (n, 3) of a spherical cap on the unit sphere, apple-local frame."""
    around = np.linspace(0.0, 2.0 * np.pi, CAP_OUTLINE_POINTS, endpoint=False)
    rim = np.column_stack(
        [
            math.sin(cap_rad) * np.cos(around),
            math.sin(cap_rad) * np.sin(around),
            np.full(CAP_OUTLINE_POINTS, pole_sign * math.cos(cap_rad)),
        ]
    )
    return np.vstack([[0.0, 0.0, pole_sign], rim])


CAP_OUTLINES = tuple(
    _cap_outline(pole_sign, cavity_rad * CAVITY_BOX_MARGIN) for pole_sign, cavity_rad, _ in CAVITIES
)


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
    """Share of direct sun (0..1) reaching an apple past its occluders, mapped orthographically
    along the sun, and the camera-frame axes of the map's plane."""

    sunlight: np.ndarray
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
    box: Box


@dataclass(frozen=True)
class _SphereHits:
    """The pixel rays of an apple's box and where they hit its sphere (camera frame).

    Rays are d = (x, y, 1), with ``x`` and ``y`` (views of the ray images) per pixel; ``t`` is
    the hit distance along d, ``root`` the square root of the discriminant and ``inv_norm``
    1 / |d|. A dot product of the normal n = (t d - c) / r with a fixed vector e is
    (t x) e_x / r + (t y) e_y / r + t e_z / r - (c . e) / r: one weighted sum and one scaled add
    of precomputed images, two OpenCV calls whatever e is.
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    tx: np.ndarray
    ty: np.ndarray
    root: np.ndarray
    inv_norm: np.ndarray
    centre: np.ndarray
    radius: float
    hit: np.ndarray

    def ray_dot(
        self, e: np.ndarray, rows: slice = EVERYTHING, columns: slice = EVERYTHING
    ) -> np.ndarray:
        """d . e per pixel (of a sub-box when given)."""
        x, y = self.x[rows, columns], self.y[rows, columns]
        return cv2.addWeighted(x, float(e[0]), y, float(e[1]), float(e[2]))

    def normal_dot(self, e: np.ndarray, plus: float = 0.0) -> np.ndarray:
        """n . e + plus per pixel."""
        ex, ey, ez = (float(v) / self.radius for v in e)
        offset = plus - float(self.centre @ e) / self.radius
        return cv2.scaleAdd(self.t, ez, cv2.addWeighted(self.tx, ex, self.ty, ey, offset))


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
        self._sun_map_axes = np.column_stack(_perpendicular_pair(self._sun_base))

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
        cv2.GaussianBlur(radiance, (3, 3), LENS_BLUR_PX, dst=radiance)
        return RenderOutput(radiance=radiance, labels=labels)

    # --- preparation ---------------------------------------------------------------------------

    def _prepare_rays(self) -> None:
        """Pixel-centre rays d = (x, y, 1) as images of x and y, with |d|^2 and its inverses,
        for apple boxes to slice."""
        k = self.intrinsics
        columns = ((np.arange(k.width_px) - k.cx_px) / k.fx_px).astype(np.float32)
        rows = ((np.arange(k.height_px) - k.cy_px) / k.fy_px).astype(np.float32)
        self._ray_x, self._ray_y = np.meshgrid(columns, rows)
        norm_sq = self._ray_x**2 + self._ray_y**2 + np.float32(1.0)
        self._ray_norm_sq = norm_sq
        self._inv_ray_norm_sq = np.float32(1.0) / norm_sq
        self._inv_ray_norm = np.sqrt(self._inv_ray_norm_sq)

    def _prepare_apples(self) -> None:
        """Skins (8-bit), radii, rest frames around the stem axis and stem lengths."""
        apples = self.scene.apples
        self._skins = [_to_8bit(apple_skin_texture(apple)) for apple in apples]
        self._apple_radii = np.array([apple.radius_m for apple in apples], dtype=float)
        frames = [_frame_around(apple.stem_dir) for apple in apples]
        self._apple_frames = np.array(frames, dtype=float).reshape(len(apples), 3, 3)
        self._stem_lengths = np.array([apple.stem_length_m for apple in apples], dtype=float)

    def _prepare_leaves(self) -> None:
        """Blade-local outline and vein points, rest axes, pivots and colours of every leaf."""
        leaves = self.scene.leaves
        n = len(leaves)
        local = [_leaf_local_points(leaf.length_m, leaf.width_m) for leaf in leaves]
        self._leaf_local = np.array(local, dtype=float).reshape(n, LEAF_POINTS, 2)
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
        """Cut branches into short pieces: each gets its own depth order and width. Each branch
        also gets a few bark fissures at fixed offsets across it, shared by its pieces so that
        they run on unbroken, and round caps at its two ends (which pieces carry them)."""
        starts, ends, radii, albedos, fissures, caps = [], [], [], [], [], []
        rng = np.random.default_rng([self.scene.seed, 4])
        for branch in self.scene.branches:
            start, end = np.asarray(branch.start_m, float), np.asarray(branch.end_m, float)
            pieces = max(math.ceil(np.linalg.norm(end - start) / BRANCH_PIECE_M), 1)
            cuts = np.linspace(0.0, 1.0, pieces + 1)[:, None]
            points = start + cuts * (end - start)
            starts.extend(points[:-1])
            ends.extend(points[1:])
            radii.extend([branch.radius_m] * pieces)
            albedos.extend([branch.colour_bgr] * pieces)
            fissures.extend([rng.uniform(-0.42, 0.42, BARK_FISSURES)] * pieces)
            caps.extend((k == 0, k == pieces - 1) for k in range(pieces))
        self._piece_starts = np.array(starts, dtype=float).reshape(-1, 3)
        self._piece_ends = np.array(ends, dtype=float).reshape(-1, 3)
        self._piece_radii = np.array(radii, dtype=float)
        self._piece_albedos = np.array(albedos, dtype=float).reshape(-1, 3)
        self._piece_fissures = np.array(fissures, dtype=float).reshape(-1, BARK_FISSURES)
        self._piece_caps = np.array(caps, dtype=bool).reshape(-1, 2)
        self._piece_mids = 0.5 * (self._piece_starts + self._piece_ends)
        lengths = np.linalg.norm(self._piece_ends - self._piece_starts, axis=1)
        self._piece_half_lengths = 0.5 * lengths

    # --- per frame -----------------------------------------------------------------------------

    def _view(self, state: WorldState, T_base_cam: np.ndarray) -> _View:
        """The frame's camera transform, sun and up directions and light levels."""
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

    def _apple_draws(
        self, state: WorldState, view: _View, leaves: _PosedLeaves
    ) -> list[tuple[float, Draw]]:
        """An apple and its stem per visible apple; the stem goes in front of the apple only when
        the camera looks into the stem cavity."""
        centres_base = np.asarray(state.apple_centers_m, dtype=float).reshape(-1, 3)
        centres_cam = view.to_camera(centres_base)
        occluders = self._shadow_casters(state, centres_base, view.sun_base)
        rotations = np.asarray(state.apple_rotations, dtype=float).reshape(-1, 3, 3)
        frames = view.R_cam_base @ rotations @ self._apple_frames
        stems = self._stems(centres_cam, frames[:, :, 2])
        stem_colour = tuple((STEM_COLOUR * (view.ambient + 0.6 * view.direct)).tolist())
        boxes = [self._apple_box(c, r) for c, r in zip(centres_cam, self._apple_radii, strict=True)]
        distances_sq = np.einsum("ij,ij->i", centres_cam, centres_cam)
        tangents = np.sqrt(np.maximum(distances_sq - self._apple_radii**2, 0.0))
        draws: list[tuple[float, Draw]] = []
        for index, centre in enumerate(centres_cam):
            box = boxes[index]
            if box is None or self._hidden_by_nearer_apple(index, boxes, centres_cam, tangents):
                continue
            pose = _ApplePose(index, centre, frames[index], box)
            shadow = self._apple_shadow(index, centres_base, leaves, view, occluders)
            tangent_m = float(tangents[index])
            draws.append((tangent_m, partial(self._draw_apple, pose, shadow, view)))
            if stems[index] is None:
                continue
            into_cavity = -float(frames[index, :, 2] @ centre) / math.sqrt(distances_sq[index])
            stem_order = -1e-6 if into_cavity > CAVITY_VISIBLE_COS else 1e-6
            draws.append((tangent_m + stem_order, partial(_draw_rod, stems[index], stem_colour)))
        return draws

    def _hidden_by_nearer_apple(
        self,
        index: int,
        boxes: list[Box | None],
        centres_cam: np.ndarray,
        tangents: np.ndarray,
    ) -> bool:
        """Whether the apple's whole pixel box lies inside the silhouette of a nearer apple.

        Silhouettes are convex, so the four box corners being inside (their rays hitting the
        nearer sphere) proves the apple invisible and saves ray-tracing it for nothing; only
        apples whose boxes contain this box can qualify.
        """
        u0, u1, v0, v1 = boxes[index]
        nearer = [
            k
            for k, other in enumerate(boxes)
            if other is not None
            and tangents[k] < tangents[index]
            and other[0] <= u0
            and other[1] >= u1
            and other[2] <= v0
            and other[3] >= v1
        ]
        if not nearer:
            return False
        corners = np.array([[u0, v0], [u1 - 1, v0], [u0, v1 - 1], [u1 - 1, v1 - 1]], dtype=float)
        rays = np.column_stack([self.intrinsics.to_normalised(corners), np.ones(4)])
        centres = centres_cam[nearer]
        along = rays @ centres.T
        reach = np.einsum("ij,ij->i", centres, centres) - self._apple_radii[nearer] ** 2
        inside = (along * along > np.sum(rays * rays, axis=1)[:, None] * reach) & (along > 0.0)
        return bool(inside.all(axis=0).any())

    def _stems(self, centres_cam: np.ndarray, stem_axes_cam: np.ndarray) -> list[_Rod | None]:
        """Every apple's stem, from the bottom of its cavity to its pivot, as a rod."""
        radii = self._apple_radii[:, None]
        bases = centres_cam + stem_axes_cam * (radii * STEM_INTO_CAVITY)
        tips = centres_cam + stem_axes_cam * (radii + self._stem_lengths[:, None])
        return self._rods(bases, tips, np.full(len(bases), STEM_RADIUS_M))

    def _rods(
        self, starts_cam: np.ndarray, ends_cam: np.ndarray, radii_m: np.ndarray
    ) -> list[_Rod | None]:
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

    def _apple_box(self, centre_cam: np.ndarray, radius_m: float) -> Box | None:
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

    def _draw_apple(
        self,
        pose: _ApplePose,
        shadow: _ShadowMap | None,
        view: _View,
        radiance: np.ndarray,
        labels: np.ndarray,
    ) -> None:
        """Ray-trace one apple inside its box: exact hits, textured and lit, written in place."""
        hits = self._intersect(pose)
        if hits is None:
            return
        stem = pose.frame[:, 2]
        m1, m2, m3 = (hits.normal_dot(pose.frame[:, k]) for k in range(3))
        ring, azimuth = cv2.cartToPolar(m1, m2)
        polar = cv2.phase(m3, ring)
        sun = view.sun_cam
        half_scale = 1.0 / np.sqrt(np.maximum(2.0 - 2.0 * hits.ray_dot(sun) * hits.inv_norm, 1e-6))
        cos_sun = hits.normal_dot(sun)
        cos_view = cv2.multiply(hits.root, hits.inv_norm, scale=1.0 / hits.radius)
        cos_half = (cos_sun + cos_view) * half_scale
        for rows, columns, from_pole, cavity_rad, slope in self._visible_cavities(pose, polar):
            stem_half = (
                float(stem @ sun) - hits.ray_dot(stem, rows, columns) * hits.inv_norm[rows, columns]
            )
            _bend_into_cavity(
                from_pole,
                ring[rows, columns],
                m3[rows, columns],
                cos_sun[rows, columns],
                cos_half[rows, columns],
                float(stem @ sun),
                stem_half * half_scale[rows, columns],
                cavity_rad,
                slope,
            )
        sunlit = np.maximum(cos_sun, 0.0)
        sun_spec = self.scene.sun
        exponent = cv2.log(np.maximum(cos_half, 1e-6)) * np.float32(sun_spec.shininess)
        glare = cv2.exp(np.maximum(exponent, MIN_GLARE_EXPONENT))
        glare *= sunlit > 0.0
        if shadow is not None:
            visibility = self._sun_visibility(shadow, hits)
            sunlit *= visibility
            glare *= visibility
        sky = view.ambient / SKIN_LEVELS
        light = hits.normal_dot(view.up_cam * (sky * HEMISPHERE_GAIN), sky * HEMISPHERE_BASE)
        light = cv2.scaleAdd(sunlit, view.direct / SKIN_LEVELS, light)
        glare_scale = sun_spec.specular * view.direct / SKIN_LEVELS
        shaded = self._shade_skin(pose.index, azimuth, polar, light, glare, glare_scale)
        u0, u1, v0, v1 = pose.box
        mask = hits.hit.view(np.uint8)
        cv2.copyTo(shaded, mask, radiance[v0:v1, u0:u1])
        cv2.copyTo(np.full(mask.shape, pose.index, np.int32), mask, labels[v0:v1, u0:u1])

    def _intersect(self, pose: _ApplePose) -> _SphereHits | None:
        """Where the pixel rays of the apple's box hit its sphere, or None if none does.

        The ray d = (x, y, 1) hits at t d with t the smaller root of
        |d|^2 t^2 - 2 (d . c) t + |c|^2 - r^2 = 0; the hit test (a positive discriminant) is
        exactly the inside of the analytic image ellipse.
        """
        u0, u1, v0, v1 = pose.box
        x, y = self._ray_x[v0:v1, u0:u1], self._ray_y[v0:v1, u0:u1]
        radius = float(self._apple_radii[pose.index])
        cx, cy, cz = (float(v) for v in pose.centre)
        b = cv2.addWeighted(x, cx, y, cy, cz)
        reach_sq = cx * cx + cy * cy + cz * cz - radius * radius
        disc = cv2.scaleAdd(self._ray_norm_sq[v0:v1, u0:u1], -reach_sq, b * b)
        hit = disc > 0.0
        if cz <= radius:
            hit &= b > 0.0
        if not hit.any():
            return None
        root = np.sqrt(np.maximum(disc, 0.0))
        t = (b - root) * self._inv_ray_norm_sq[v0:v1, u0:u1]
        inv_norm = self._inv_ray_norm[v0:v1, u0:u1]
        return _SphereHits(x, y, t, t * x, t * y, root, inv_norm, pose.centre, radius, hit)

    def _visible_cavities(
        self, pose: _ApplePose, polar: np.ndarray
    ) -> Iterator[tuple[slice, slice, np.ndarray, float, float]]:
        """(rows, columns, angle from the pole, cavity size, tilt) for the stem cavity and the
        calyx wherever they face the camera, each limited to its box in the image. As a level
        of detail, none on apples smaller in the image than CAVITY_MIN_APPLE_RADIUS_PX: the
        texture's darkened cavities are enough there."""
        u0, u1, v0, v1 = pose.box
        if max(u1 - u0, v1 - v0) < 2 * CAVITY_MIN_APPLE_RADIUS_PX:
            return
        for cap, (pole_sign, cavity_rad, slope) in enumerate(CAVITIES):
            region = self._cap_region(pose, cap)
            if region is None:
                continue
            rows, columns = region
            angle = polar[rows, columns]
            from_pole = angle if pole_sign > 0 else np.float32(np.pi) - angle
            yield rows, columns, from_pole, cavity_rad, slope

    def _cap_region(self, pose: _ApplePose, cap: int) -> tuple[slice, slice] | None:
        """Rows and columns (slices of the apple's box) covering the image of a cavity's
        spherical cap (pole and rim points, with a margin), or None when the cap faces away."""
        directions = CAP_OUTLINES[cap] @ pose.frame.T
        points = pose.centre + self._apple_radii[pose.index] * directions
        if not (np.einsum("ij,ij->i", directions, points) < 0.0).any():
            return None
        u0, u1, v0, v1 = pose.box
        if points[:, 2].min() <= NEAR_PLANE_M:
            return slice(0, v1 - v0), slice(0, u1 - u0)
        pixels = self._project(points)
        low_u, low_v = pixels.min(axis=0)
        high_u, high_v = pixels.max(axis=0)
        columns = slice(max(math.floor(low_u) - 2 - u0, 0), max(math.ceil(high_u) + 3 - u0, 0))
        rows = slice(max(math.floor(low_v) - 2 - v0, 0), max(math.ceil(high_v) + 3 - v0, 0))
        if columns.start >= min(columns.stop, u1 - u0) or rows.start >= min(rows.stop, v1 - v0):
            return None
        return rows, columns

    def _shade_skin(
        self,
        index: int,
        azimuth: np.ndarray,
        polar: np.ndarray,
        light: np.ndarray,
        glare: np.ndarray,
        glare_scale: float,
    ) -> np.ndarray:
        """Radiance (h, w, 3) = albedo * light + gloss * glare * glare_scale, with albedo and
        gloss read as 8-bit levels from the apple's skin at its azimuth and polar angle (rad);
        ``light`` is per 8-bit level already."""
        map_x = azimuth * np.float32(SKIN_COLUMNS / (2.0 * np.pi))
        map_y = polar * np.float32(SKIN_ROWS / np.pi)
        texels = cv2.remap(
            self._skins[index], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP
        )
        blue, green, red, gloss = cv2.split(texels)
        specular = cv2.multiply(gloss, glare, scale=glare_scale, dtype=cv2.CV_32F)
        planes = [
            cv2.multiply(plane, light, dtype=cv2.CV_32F) + specular for plane in (blue, green, red)
        ]
        return cv2.merge(planes)

    def _sun_visibility(self, shadow: _ShadowMap, hits: _SphereHits) -> np.ndarray:
        """Share of direct sun (0..1) reaching each surface point, from the apple's shadow map."""
        scale = hits.radius * shadow.px_per_m
        offset = SHADOW_MAP_PX / 2 - 0.5
        map_x = hits.normal_dot(shadow.u_axis_cam * scale, offset)
        map_y = hits.normal_dot(shadow.v_axis_cam * scale, offset)
        return cv2.remap(
            shadow.sunlight,
            map_x,
            map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=1.0,
        )

    def _shadow_casters(
        self, state: WorldState, apple_centres: np.ndarray, sun: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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

    def _apple_shadow(
        self,
        index: int,
        centres_base: np.ndarray,
        leaves: _PosedLeaves,
        view: _View,
        occluders: tuple[np.ndarray, np.ndarray, np.ndarray],
    ) -> _ShadowMap | None:
        """Orthographic shadow map of the occluders between an apple and the sun, rasterised
        onto the plane through the apple's centre perpendicular to the sun; None when nothing
        can shade the apple or shadows are off."""
        by_leaves, by_apples, by_pieces = (matrix[index] for matrix in occluders)
        if not self.scene.sun.shadows or not (
            by_leaves.any() or by_apples.any() or by_pieces.any()
        ):
            return None
        centre = centres_base[index]
        px_per_m = SHADOW_MAP_PX / (2.0 * SHADOW_MAP_EXTENT * self._apple_radii[index])
        axes = self._sun_map_axes * px_per_m
        offset = SHADOW_MAP_PX / 2 - 0.5

        def to_map(points: np.ndarray) -> np.ndarray:
            return _fixed_point((points - centre) @ axes + offset)

        sunlight = np.ones((SHADOW_MAP_PX, SHADOW_MAP_PX), dtype=np.float32)
        for outline in to_map(leaves.points_base[by_leaves, :LEAF_OUTLINE_POINTS]):
            cv2.fillPoly(sunlight, [outline], 1.0 - LEAF_OPACITY, shift=SUBPIXEL_BITS)
        apple_radii_px = np.round(self._apple_radii * px_per_m * SUBPIXEL_SCALE).astype(int)
        for k, centre_px in zip(
            np.flatnonzero(by_apples), to_map(centres_base[by_apples]), strict=True
        ):
            cv2.circle(
                sunlight, tuple(centre_px), int(apple_radii_px[k]), 0.0, -1, shift=SUBPIXEL_BITS
            )
        piece_widths = np.maximum(np.round(2.0 * self._piece_radii * px_per_m), 1).astype(int)
        starts, ends = to_map(self._piece_starts[by_pieces]), to_map(self._piece_ends[by_pieces])
        for k, start, end in zip(np.flatnonzero(by_pieces), starts, ends, strict=True):
            cv2.line(
                sunlight, tuple(start), tuple(end), 0.0, int(piece_widths[k]), shift=SUBPIXEL_BITS
            )
        u_axis_cam, v_axis_cam = (view.R_cam_base @ self._sun_map_axes).T
        return _ShadowMap(sunlight, u_axis_cam, v_axis_cam, px_per_m)

    # --- leaves --------------------------------------------------------------------------------

    def _leaf_draws(
        self, state: WorldState, view: _View, leaves: _PosedLeaves
    ) -> list[tuple[float, Draw]]:
        """Everything per leaf is projected and shaded here at once; each draw only rasterises."""
        if len(self.scene.leaves) == 0:
            return []
        blade_colours, vein_colours = self._shade_leaves(state, view, leaves)
        depths = leaves.points_cam[:, :LEAF_OUTLINE_POINTS, 2]
        nearest, farthest = depths.min(axis=1), depths.max(axis=1)
        pixels = self._project(leaves.points_cam)
        on_screen = self._on_screen(pixels[:, :LEAF_OUTLINE_POINTS])
        fixed = _fixed_point(pixels)
        outlines = fixed[:, :LEAF_OUTLINE_POINTS]
        first_halves = np.ascontiguousarray(fixed[:, FIRST_HALF])
        second_halves = np.ascontiguousarray(fixed[:, SECOND_HALF])
        midribs = np.ascontiguousarray(fixed[:, MIDRIB])
        chevrons = np.ascontiguousarray(fixed[:, LEAF_OUTLINE_POINTS:][:, VEIN_CHEVRONS])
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
            vein_lines = [midribs[j]]
            if midribs_px[j] > VEIN_MIN_LENGTH_PX:
                vein_lines.extend(chevrons[j])
            leaf = _LeafDraw(
                label=LEAF_LABEL_OFFSET + j,
                outline=outlines[j],
                halves=(
                    (first_halves[j], tuple(blades[j][0])),
                    (second_halves[j], tuple(blades[j][1])),
                ),
                vein=tuple(veins[j]),
                vein_lines=vein_lines,
                vein_width=2 if midribs_px[j] > THICK_MIDRIB_LENGTH_PX else 1,
                petiole=petioles[j],
                petiole_colour=tuple(petiole_colours[j]),
            )
            draws.append((float(distances[j]), partial(_draw_leaf, leaf)))
        return draws

    def _shade_leaves(
        self, state: WorldState, view: _View, leaves: _PosedLeaves
    ) -> tuple[np.ndarray, np.ndarray]:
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

    def _leaf_sunlight(
        self, leaf_centres: np.ndarray, apple_centres: np.ndarray, sun: np.ndarray
    ) -> np.ndarray:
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

    def _draw_clipped_leaf(
        self,
        j: int,
        points_cam: np.ndarray,
        colour: Colour,
        radiance: np.ndarray,
        labels: np.ndarray,
    ) -> None:
        """A leaf crossing the near plane: its clipped blade in one flat colour."""
        clipped = _clip_polygon_near(points_cam[:LEAF_OUTLINE_POINTS])
        if len(clipped) < 3:
            return
        outline = _fixed_point(self._project(clipped))
        cv2.fillPoly(radiance, [outline], colour, shift=SUBPIXEL_BITS)
        cv2.fillPoly(labels, [outline], LEAF_LABEL_OFFSET + j, shift=SUBPIXEL_BITS)

    # --- branches ------------------------------------------------------------------------------

    def _branch_draws(self, view: _View) -> list[tuple[float, Draw]]:
        """Branch pieces as quads as wide as the branch at each end's depth (so that the pieces
        of one branch join seamlessly), shaded in three bands across: the side away from the sun,
        the middle and a lit stripe towards the sun; bark fissures on wide pieces."""
        if len(self._piece_starts) == 0:
            return []
        starts, ends = view.to_camera(self._piece_starts), view.to_camera(self._piece_ends)
        starts, ends, kept = _clip_segments_near(starts, ends)
        start_px, end_px = self._project(starts), self._project(ends)
        diameters = 2.0 * self._piece_radii * self.intrinsics.fx_px
        start_widths = np.maximum(diameters / np.maximum(starts[:, 2], NEAR_PLANE_M), 1.0)
        end_widths = np.maximum(diameters / np.maximum(ends[:, 2], NEAR_PLANE_M), 1.0)
        widths_px = np.maximum(start_widths, end_widths)
        along = end_px - start_px
        normals = np.column_stack([-along[:, 1], along[:, 0]])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
        normals *= np.where(normals @ view.sun_cam[:2] < 0.0, -1.0, 1.0)[:, None]
        start_across = normals * start_widths[:, None]
        end_across = normals * end_widths[:, None]

        def band(low: float, high: float) -> np.ndarray:
            corners = [start_px + high * start_across, end_px + high * end_across]
            corners += [end_px + low * end_across, start_px + low * start_across]
            return _fixed_point(np.stack(corners, axis=1))

        body, dark, lit = band(-0.5, 0.5), band(-0.5, -0.22), band(0.08, 0.34)
        offsets = self._piece_fissures[:, :, None]
        fissure_ends = np.stack(
            [
                start_px[:, None] + offsets * start_across[:, None],
                end_px[:, None] + offsets * end_across[:, None],
            ],
            axis=2,
        )
        fissures = _fixed_point(fissure_ends)
        cap_centres = _fixed_point(np.stack([start_px, end_px], axis=1)).tolist()
        cap_radii = np.round(np.column_stack([start_widths, end_widths]) * (0.5 * SUBPIXEL_SCALE))
        cap_radii = cap_radii.astype(int).tolist()
        colours = self._branch_colours(view)
        distances = np.linalg.norm(0.5 * (starts + ends), axis=1)
        on_screen = self._on_screen(np.stack([start_px, end_px], axis=1))
        draws: list[tuple[float, Draw]] = []
        for k in np.flatnonzero(kept & on_screen):
            bands = [(body[k], colours[1][k])]
            if widths_px[k] >= BRANCH_BANDS_MIN_PX:
                bands += [(dark[k], colours[0][k]), (lit[k], colours[2][k])]
            cracks = list(fissures[k]) if widths_px[k] >= BARK_FISSURE_MIN_PX else []
            caps = [
                (centre, width)
                for centre, width, capped in (
                    (cap_centres[k][0], cap_radii[k][0], self._piece_caps[k, 0]),
                    (cap_centres[k][1], cap_radii[k][1], self._piece_caps[k, 1]),
                )
                if capped
            ]
            draw = partial(_draw_branch_piece, body[k], bands, cracks, caps, colours[0][k])
            draws.append((float(distances[k]), draw))
        return draws

    def _branch_colours(self, view: _View) -> tuple[list[Colour], list[Colour], list[Colour]]:
        """Bark colour per piece on its dark side, in the middle and in its lit stripe, from the
        angle between branch and sun."""
        axes = self._piece_ends - self._piece_starts
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        across_sun = np.sqrt(np.clip(1.0 - (axes @ view.sun_base) ** 2, 0.0, 1.0))
        hemisphere = view.ambient * HEMISPHERE_BASE
        colours = []
        for ambient_share, sun_share in BRANCH_BAND_LIGHT:
            light = ambient_share * hemisphere + sun_share * view.direct * across_sun
            colours.append([tuple(c) for c in (self._piece_albedos * light[:, None]).tolist()])
        return colours[0], colours[1], colours[2]


@dataclass(frozen=True)
class _LeafDraw:
    """A leaf ready to rasterise (fixed-point pixels): its label and outline, both blade halves
    with their flat colours, the vein colour, polylines and width, and its petiole."""

    label: int
    outline: np.ndarray
    halves: tuple[tuple[np.ndarray, tuple[float, ...]], ...]
    vein: tuple[float, ...]
    vein_lines: list[np.ndarray]
    vein_width: int
    petiole: _Rod | None
    petiole_colour: tuple[float, ...]


def _draw_leaf(leaf: _LeafDraw, radiance: np.ndarray, labels: np.ndarray) -> None:
    """Petiole, the two blade halves, midrib and (when near) side veins of one leaf."""
    if leaf.petiole is not None:
        _draw_rod(leaf.petiole, leaf.petiole_colour, radiance, labels)
    for polygon, colour in leaf.halves:
        cv2.fillPoly(radiance, [polygon], colour, shift=SUBPIXEL_BITS)
    cv2.fillPoly(labels, [leaf.outline], leaf.label, shift=SUBPIXEL_BITS)
    cv2.polylines(radiance, leaf.vein_lines, False, leaf.vein, leaf.vein_width, shift=SUBPIXEL_BITS)


@dataclass(frozen=True)
class _Rod:
    """A thin cylinder ready to draw: fixed-point end pixels and line width (px)."""

    start: tuple[int, int]
    end: tuple[int, int]
    width_px: int


def _draw_rod(rod: _Rod, colour: Colour, radiance: np.ndarray, labels: np.ndarray) -> None:
    """A rod in its colour, labelled as branch."""
    cv2.line(radiance, rod.start, rod.end, colour, rod.width_px, shift=SUBPIXEL_BITS)
    cv2.line(labels, rod.start, rod.end, BRANCH_LABEL, rod.width_px, shift=SUBPIXEL_BITS)


def _draw_branch_piece(
    outline: np.ndarray,
    bands: list[tuple[np.ndarray, Colour]],
    fissures: list[np.ndarray],
    caps: list[tuple[list[int], int]],
    fissure_colour: Colour,
    radiance: np.ndarray,
    labels: np.ndarray,
) -> None:
    """A branch piece: label and shading bands, bark fissures, and round caps at branch ends
    (drawn in the piece's middle colour, the first band's)."""
    cv2.fillConvexPoly(labels, outline, BRANCH_LABEL, shift=SUBPIXEL_BITS)
    for centre, radius in caps:
        cv2.circle(radiance, tuple(centre), radius, bands[0][1], -1, shift=SUBPIXEL_BITS)
        cv2.circle(labels, tuple(centre), radius, BRANCH_LABEL, -1, shift=SUBPIXEL_BITS)
    for quad, colour in bands:
        cv2.fillConvexPoly(radiance, quad, colour, shift=SUBPIXEL_BITS)
    if fissures:
        cv2.polylines(radiance, fissures, False, fissure_colour, 1, shift=SUBPIXEL_BITS)


def _bend_into_cavity(
    from_pole: np.ndarray,
    ring: np.ndarray,
    m3: np.ndarray,
    cos_sun: np.ndarray,
    cos_half: np.ndarray,
    stem_sun: float,
    stem_half: np.ndarray,
    cavity_rad: float,
    slope: float,
) -> None:
    """Tilt the normals inside a cavity towards its axis: updates cos_sun and cos_half in place.

    A cavity's wall faces its axis, so the normal n becomes n + w (p - (n . p) n), normalised,
    with p the pole (the stem axis e3, or -e3 at the calyx) and w a bump over the angle from the
    pole that vanishes at the bottom and at the rim. With s = +-w (the sign of the pole),
    n . e3 = m3 and |n x e3| = ring, the new cosine with any unit vector l is
    ((1 - s m3) (n . l) + s (e3 . l)) / sqrt(1 + s^2 ring^2): dense, no gather of pixels.
    """
    share = np.minimum(from_pole * np.float32(1.0 / cavity_rad), 1.0)
    tilt = np.float32(4.0 * slope) * share * (1.0 - share) / np.maximum(ring, 1e-3)
    keep = 1.0 - tilt * m3
    inv_length = 1.0 / np.sqrt(1.0 + (tilt * ring) ** 2)
    cos_sun[...] = (keep * cos_sun + tilt * np.float32(stem_sun)) * inv_length
    cos_half[...] = (keep * cos_half + tilt * stem_half) * inv_length


# --- background --------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Picture:
    """A texture lying on a plane: the centre of texel (0, 0) and the base-frame steps (m) of
    one column and of one row. ``levels`` are the texture and its successive halvings
    (cv2.pyrDown), for views that shrink it. A texture may carry ``margin_texels`` of repeated
    edge texels around its picture: warped with ``border`` = BORDER_CONSTANT (much faster than
    repeating edges on the fly) its edges then stay clean."""

    levels: tuple[np.ndarray, ...]
    origin_m: np.ndarray
    column_step_m: np.ndarray
    row_step_m: np.ndarray
    margin_texels: int = 0
    border: int = cv2.BORDER_REPLICATE

    @property
    def texture(self) -> np.ndarray:
        """The full-resolution texture."""
        return self.levels[0]

    def level_for(
        self, homography: np.ndarray, points_px: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(texture, homography) of the level matching how much the view shrinks the texture
        around ``points_px``: the median over them of the texels crossed per pixel step. A level
        halved L times has texel i where the full texture has texel 2^L i."""
        inverse = np.linalg.inv(homography)
        steps = []
        for offset in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)):
            texels = _homogeneous(points_px + offset) @ inverse.T
            steps.append(texels[:, :2] / texels[:, 2:3])
        per_pixel = np.maximum(
            np.linalg.norm(steps[1] - steps[0], axis=1), np.linalg.norm(steps[2] - steps[0], axis=1)
        )
        shrink = float(np.median(per_pixel))
        level = min(int(math.log2(shrink)) if shrink > 1.0 else 0, len(self.levels) - 1)
        scale = float(2**level)
        return self.levels[level], homography @ np.diag([scale, scale, 1.0])

    def homography(self, view: _View, camera_matrix: np.ndarray) -> np.ndarray:
        """Texel to pixel homography K [R column, R row, R origin + t]."""
        R = view.R_cam_base
        steps = [R @ self.column_step_m, R @ self.row_step_m]
        return camera_matrix @ np.column_stack([*steps, R @ self.origin_m + view.t_cam_base])

    def seen_polygon(self, homography: np.ndarray, corners_px: np.ndarray) -> np.ndarray:
        """The part of the image (a convex polygon, px) whose rays meet the texture in front of
        the camera: the image rectangle clipped by the half-planes of :meth:`_bounds`."""
        polygon = corners_px
        for functional in self._bounds(homography):
            polygon = _clip_polygon_to_positive(polygon, _homogeneous(polygon) @ functional)
            if len(polygon) < 3:
                break
        return polygon

    def fills(self, homography: np.ndarray, corners_px: np.ndarray) -> bool:
        """Whether every image corner, hence (the seen part being convex) every pixel, sees
        the texture."""
        return all((_homogeneous(corners_px) @ f >= 0.0).all() for f in self._bounds(homography))

    def _bounds(self, homography: np.ndarray) -> tuple[np.ndarray, ...]:
        """Linear functionals of the homogeneous pixel (u, v, 1), non-negative where the ray
        meets the picture (inside the margin) in front of the camera: with
        (x, y, w) = H^-1 (u, v, 1) and m the margin, they are w, x - m w, (columns - 1 - m) w - x,
        y - m w and (rows - 1 - m) w - y."""
        x, y, w = np.linalg.inv(homography)
        rows, columns = self.texture.shape[:2]
        m = self.margin_texels
        return w, x - m * w, (columns - 1 - m) * w - x, y - m * w, (rows - 1 - m) * w - y


class _Backdrop:
    """The far background: pictures on planes, warped into the image by their homographies,
    which gives the right perspective for any camera pose (a camera looking up sees more sky).

    The main picture (the next tree row and the sky, or a lab wall) stands on a vertical plane
    ``distance_m`` behind the fruit's centroid as seen from the robot base (the origin), facing
    the robot; a mirror plane behind the robot carries it for cameras looking back. Views that
    see past a picture's edges (steeply up or down, or along the row) fall back on a cloud deck
    (or ceiling) above and the ground (or floor) below, with the vertical pictures laid over
    them where they are seen.
    """

    def __init__(self, scene: SceneSpec, intrinsics: CameraIntrinsics) -> None:
        spec = scene.background
        self.intrinsics = intrinsics
        focus = _scene_focus(scene)
        toward = np.array([focus[0], focus[1], 0.0])
        length = float(np.linalg.norm(toward))
        toward = toward / length if length > 1e-6 else np.array([1.0, 0.0, 0.0])
        self.layout = self._layout(spec, focus, intrinsics)
        eye_height = float(focus[2])
        overhead = FlatLayout(OVERHEAD_TEXEL_M, OVERHEAD_HALF_SIZE_M, OVERHEAD_HEIGHT_M)
        ground = FlatLayout(GROUND_TEXEL_M, GROUND_HALF_SIZE_M, self.layout.ground_m - eye_height)
        self._overhead = self._flat(overhead_texture(spec, overhead), overhead, focus, eye_height)
        self._ground = self._flat(ground_texture(spec, ground), ground, focus, eye_height)
        texture = background_texture(spec, self.layout)
        plane_distance = float(toward @ focus) + spec.distance_m
        eye = toward * (float(toward @ focus) - EYE_STANDOFF_M) + np.array([0.0, 0.0, eye_height])
        self._show_ground_below(texture, toward, plane_distance, eye)
        self._walls = [
            self._wall(texture, toward, plane_distance),
            self._wall(texture, -toward, plane_distance),
        ]

    @staticmethod
    def _layout(
        spec: BackgroundSpec, focus: np.ndarray, intrinsics: CameraIntrinsics
    ) -> BackdropLayout:
        """Heights on the main picture: the ground 1.3 m below the fruit, the treeline where it
        leaves ``sky_fraction`` of a level view from the fruit's height, EYE_STANDOFF_M in front
        of the fruit, as sky."""
        eye_distance = spec.distance_m + EYE_STANDOFF_M
        ground = float(focus[2]) - GROUND_BELOW_FRUIT_M
        half_fov_tan = intrinsics.height_px / (2.0 * intrinsics.fy_px)
        treeline = float(focus[2]) + half_fov_tan * eye_distance * (1.0 - 2.0 * spec.sky_fraction)
        treeline = max(treeline, ground + MIN_CANOPY_HEIGHT_M)
        return BackdropLayout(
            texel_m=BACKDROP_TEXEL_M,
            half_width_m=BACKDROP_HALF_WIDTH_M,
            top_m=treeline + BACKDROP_ABOVE_M,
            bottom_m=ground - BACKDROP_BELOW_M,
            ground_m=ground,
            treeline_m=treeline,
        )

    def _show_ground_below(
        self, texture: np.ndarray, toward: np.ndarray, plane_distance: float, eye: np.ndarray
    ) -> None:
        """Repaint the main picture below its ground line with the ground picture as an eye at
        ``eye`` (base frame, m) sees it through the plane, so that views looking down across the
        ground line see one consistent ground: each texel's ray from the eye meets the ground at
        the fraction s = (eye_z - ground) / (eye_z - z) of the way to the plane."""
        layout = self.layout
        first_row = layout.row_of(layout.ground_m) + 1
        heights = layout.heights_m()[first_row:].astype(float)
        offsets = layout.offsets_m().astype(float)
        right = np.cross(toward, np.array([0.0, 0.0, 1.0]))
        share = (eye[2] - layout.ground_m) / (eye[2] - heights)
        ground = self._ground
        maps = []
        for axis in (0, 1):
            on_plane = toward[axis] * plane_distance + right[axis] * offsets
            on_ground = eye[axis] + share * (on_plane - eye[axis])
            texels = (on_ground - ground.origin_m[axis]) / np.linalg.norm(ground.column_step_m)
            maps.append(texels.astype(np.float32))
        texture[first_row:] = cv2.remap(
            ground.texture, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )

    def _wall(self, texture: np.ndarray, toward: np.ndarray, distance_m: float) -> _Picture:
        """The main picture on the vertical plane ``distance_m`` along ``toward``; columns run to
        the right of a viewer looking along ``toward``, so it is never mirrored."""
        up = np.array([0.0, 0.0, 1.0])
        right = np.cross(toward, up)
        texel = self.layout.texel_m
        margin = WALL_MARGIN_TEXELS
        origin = (
            toward * distance_m
            + right * (-self.layout.half_width_m + (0.5 - margin) * texel)
            + up * (self.layout.top_m - (0.5 - margin) * texel)
        )
        levels = [cv2.copyMakeBorder(texture, *[margin] * 4, cv2.BORDER_REPLICATE)]
        for _ in range(WALL_PYRAMID_LEVELS - 1):
            levels.append(cv2.pyrDown(levels[-1]))
        steps = right * texel, -up * texel
        return _Picture(tuple(levels), origin, *steps, margin, cv2.BORDER_CONSTANT)

    @staticmethod
    def _flat(
        texture: np.ndarray, layout: FlatLayout, focus: np.ndarray, eye_height_m: float
    ) -> _Picture:
        """A picture on the horizontal plane ``layout.height_m`` above the eye, centred over the
        focus (columns along +X, rows along +Y of the base frame)."""
        corner = -layout.half_size_m + 0.5 * layout.texel_m
        origin = np.array([focus[0] + corner, focus[1] + corner, eye_height_m + layout.height_m])
        column = np.array([layout.texel_m, 0.0, 0.0])
        row = np.array([0.0, layout.texel_m, 0.0])
        return _Picture((texture,), origin, column, row)

    def render(self, view: _View, sun_factor: float) -> np.ndarray:
        """The background image (H, W, 3) float32 for this view."""
        image = self._single_picture(view)
        if image is None:
            image = self._layered(view)
        if sun_factor != 1.0:
            image *= np.float32(1.0 - BACKDROP_SUN_SHARE * (1.0 - sun_factor))
        return image

    def _single_picture(self, view: _View) -> np.ndarray | None:
        """The common case: one vertical picture fills the whole view."""
        matrix = self.intrinsics.matrix
        for wall in self._walls:
            homography = wall.homography(view, matrix)
            if wall.fills(homography, self._corners()):
                return self._warp(*wall.level_for(homography, self._corners()), wall.border)
        return None

    def _layered(self, view: _View) -> np.ndarray:
        """Overhead above the horizon and ground below it, then each vertical picture over them
        where it is seen."""
        k = self.intrinsics
        image = np.zeros((k.height_px, k.width_px, 3), dtype=np.float32)
        up = self._corner_rays() @ view.up_cam
        for picture, side in ((self._overhead, up), (self._ground, -up)):
            polygon = _clip_polygon_to_positive(self._corners(), side)
            homography = picture.homography(view, k.matrix)
            self._paint(image, picture.texture, homography, polygon, picture.border)
        for wall in self._walls:
            homography = wall.homography(view, k.matrix)
            polygon = wall.seen_polygon(homography, self._corners())
            if len(polygon) >= 3:
                self._paint(image, *wall.level_for(homography, polygon), polygon, wall.border)
        return image

    def _paint(
        self,
        image: np.ndarray,
        texture: np.ndarray,
        homography: np.ndarray,
        polygon: np.ndarray,
        border: int,
    ) -> None:
        """Warp a picture into the image inside a convex polygon (px), warping only the
        polygon's bounding box: most of a picture seen past its edge lies outside, and those
        pixels cost the warp the most."""
        if len(polygon) < 3:
            return
        k = self.intrinsics
        low = np.maximum(np.floor(polygon.min(axis=0)).astype(int), 0)
        high = np.minimum(np.ceil(polygon.max(axis=0)).astype(int) + 1, [k.width_px, k.height_px])
        (u0, v0), (u1, v1) = low, high
        if u0 >= u1 or v0 >= v1:
            return
        to_box = np.array([[1.0, 0.0, -u0], [0.0, 1.0, -v0], [0.0, 0.0, 1.0]])
        patch = cv2.warpPerspective(
            texture,
            to_box @ homography,
            (int(u1 - u0), int(v1 - v0)),
            flags=cv2.INTER_LINEAR,
            borderMode=border,
        )
        inside = np.zeros(patch.shape[:2], dtype=np.uint8)
        cv2.fillPoly(inside, [_fixed_point(polygon - low)], 1, shift=SUBPIXEL_BITS)
        cv2.copyTo(patch, inside, image[v0:v1, u0:u1])

    def _warp(self, texture: np.ndarray, homography: np.ndarray, border: int) -> np.ndarray:
        """A texture through a homography into a new image of the camera's size."""
        size = (self.intrinsics.width_px, self.intrinsics.height_px)
        return cv2.warpPerspective(
            texture, homography, size, flags=cv2.INTER_LINEAR, borderMode=border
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


def _in_sun_path(
    offsets: np.ndarray, sun: np.ndarray, reach_m: np.ndarray, min_along_m: float = 0.0
) -> np.ndarray:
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


def _to_8bit(texture: np.ndarray) -> np.ndarray:
    """A [0, 1] float texture as uint8: a quarter of the memory, and 8-bit remapping is the
    fastest OpenCV lookup."""
    return np.round(np.clip(texture, 0.0, 1.0) * SKIN_LEVELS).astype(np.uint8)


def _homogeneous(points_px: np.ndarray) -> np.ndarray:
    """Pixels (n, 2) as homogeneous (n, 3) rows (u, v, 1)."""
    return np.column_stack([points_px, np.ones(len(points_px))])


def _fixed_point(pixels: np.ndarray) -> np.ndarray:
    """Pixel coordinates to OpenCV's fixed-point drawing coordinates (SUBPIXEL_BITS)."""
    return np.round(np.asarray(pixels) * SUBPIXEL_SCALE).astype(np.int32)


def _clip_segments_near(
    starts: np.ndarray, ends: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
