"""Procedural textures of the orchard, drawn once per scene from seeds.

Apple skins are equirectangular albedo maps over the apple's own polar angle (from the stem) and
azimuth; the far background is a picture of the next tree row and the sky (or of a lab wall)
painted in metres on a vertical plane, with a cloud deck (or ceiling) and the ground (or floor)
on horizontal planes for views past its edges. Everything is float32 BGR in the renderer's
linear units: albedo in [0, 1] for surfaces, radiance for the background (1 ~ white in full
sun). Only seeded numpy generators are used, so the same seeds always give bit-identical
textures.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from server.hardware.orchard.scene import AppleSpec, BackgroundSpec, DiseaseSpec, LeafSpec

SKIN_ROWS = 256
SKIN_COLUMNS = 512
STEM_CAVITY_RAD = 0.38
CALYX_CAVITY_RAD = 0.26
CALYX_SEPALS = 5

Colour = tuple[float, float, float]

# BGR albedo of skins, rot and leaves (linear, 0..1).

DARK_RED: Colour = (0.035, 0.025, 0.22)
BRIGHT_RED: Colour = (0.05, 0.05, 0.55)
RED_GROUND: Colour = (0.10, 0.40, 0.45)
GOLD: Colour = (0.10, 0.52, 0.68)
GREEN_GOLD: Colour = (0.13, 0.56, 0.52)
ORANGE_BLUSH: Colour = (0.08, 0.28, 0.66)
BICOLOUR_GROUND: Colour = (0.12, 0.50, 0.62)
BLUSH_LIGHT: Colour = (0.07, 0.10, 0.58)
BLUSH_DARK: Colour = (0.04, 0.04, 0.30)
FUJI_GROUND: Colour = (0.18, 0.42, 0.16)
"""Pale yellow-green, chosen so that the rendered ground (the `fuji` scenario's first frame) has a
CIE Lab hue of about 89 deg and a chroma of about 25 like the unblushed skin of the Fuji apples
in the real photographs (hue 80-110 deg, median chroma 22): barely warmer than a leaf, where the
simulated bicolour ground is hue 70 deg, chroma 30 once rendered."""
FUJI_BLUSH: Colour = (0.10, 0.12, 0.44)
"""Pinkish red, Lab about (50, 32, 18)."""
FUJI_BLUSH_DARK: Colour = (0.06, 0.06, 0.26)
"""The blush's darker streaks, Lab about (38, 30, 14)."""
LENTICEL: Colour = (0.33, 0.55, 0.62)
RUSSET: Colour = (0.07, 0.18, 0.24)
CALYX_BROWN: Colour = (0.04, 0.09, 0.11)
ROT_BROWN: Colour = (0.025, 0.045, 0.075)
ROT_BLACK: Colour = (0.012, 0.014, 0.018)
HOLE_BLACK: Colour = (0.006, 0.006, 0.008)

LEAF_UNDERSIDE: Colour = (0.22, 0.34, 0.28)
LEAF_VEIN: Colour = (0.30, 0.62, 0.50)


def smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    """Hermite step from 0 at edge0 to 1 at edge1 (either order), as float32."""
    s = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return (s * s * (3.0 - 2.0 * s)).astype(np.float32)


def mix(a: np.ndarray | Colour, b: np.ndarray | Colour, weight: np.ndarray) -> np.ndarray:
    """Per-texel blend (1 - w) a + w b of two colours or colour images; weight is (H, W).

    The weight is expanded to three channels with OpenCV first: numpy's broadcasting of an
    (H, W, 1) array over channels is several times slower on pictures of a million texels.
    """
    a, b = np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32)
    weight = np.ascontiguousarray(weight, dtype=np.float32)
    return a + (b - a) * cv2.merge([weight, weight, weight])


def value_noise(
    shape: tuple[int, int], cells: tuple[int, int], rng: np.random.Generator, wrap_x: bool = False
) -> np.ndarray:
    """Smooth random field in about [0, 1]: a coarse (rows, columns) grid upsampled bicubically.

    With ``wrap_x`` the field is periodic across the left and right edges (for azimuth maps): the
    grid is tiled three times, upsampled, and the middle tile kept.
    """
    height, width = shape
    cells_y, cells_x = max(int(cells[0]), 1), max(int(cells[1]), 1)
    grid = rng.random((cells_y, cells_x), dtype=np.float32)
    if not wrap_x:
        return cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
    tiled = cv2.resize(np.tile(grid, (1, 3)), (3 * width, height), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(tiled[:, width : 2 * width])


def fractal_noise(
    shape: tuple[int, int],
    cells: tuple[int, int],
    octaves: int,
    rng: np.random.Generator,
    wrap_x: bool = False,
) -> np.ndarray:
    """Sum of value-noise octaves (each twice as fine, half as strong), normalised to ~[0, 1]."""
    total = np.zeros(shape, dtype=np.float32)
    weight_sum = 0.0
    for octave in range(octaves):
        scale = 2**octave
        weight = 0.5**octave
        octave_cells = (cells[0] * scale, cells[1] * scale)
        total += np.float32(weight) * value_noise(shape, octave_cells, rng, wrap_x)
        weight_sum += weight
    return total / np.float32(weight_sum)


# --- apple skins -------------------------------------------------------------------------------


def skin_polar_grid() -> tuple[np.ndarray, np.ndarray]:
    """Polar angle theta (from the stem) and azimuth phi (rad) of every skin texel centre:
    texel (i, j) sits at theta = i pi / SKIN_ROWS, phi = j 2 pi / SKIN_COLUMNS, so a lookup
    needs no half-texel shift."""
    theta = np.arange(SKIN_ROWS + 1, dtype=np.float32) * np.float32(np.pi / SKIN_ROWS)
    phi = np.arange(SKIN_COLUMNS, dtype=np.float32) * np.float32(2 * np.pi / SKIN_COLUMNS)
    return np.meshgrid(theta, phi, indexing="ij")


def apple_skin_texture(apple: AppleSpec) -> np.ndarray:
    """The apple's skin: (SKIN_ROWS + 1, SKIN_COLUMNS, 4) float32, BGR albedo and gloss.

    Rows run over the polar angle from the stem (row 0) to the calyx (row SKIN_ROWS), columns
    over the azimuth in [0, 2 pi) (see :func:`skin_polar_grid`). Gloss (0..1) scales the
    specular highlight: lenticels, russet, rot and holes are matt. Seeded from the apple's
    texture_seed and id.
    """
    rng = np.random.default_rng([apple.texture_seed, apple.apple_id, 1])
    theta, phi = skin_polar_grid()
    shape = theta.shape
    mottling = fractal_noise(shape, (3, 6), 4, rng, wrap_x=True)
    streaks = fractal_noise(shape, (3, 110), 3, rng, wrap_x=True)
    streakiness = value_noise(shape, (3, 7), rng, wrap_x=True)
    azimuth_of_blush = np.float32(rng.uniform(0.0, 2.0 * np.pi))
    blush_side = np.cos(phi - azimuth_of_blush) * np.sqrt(np.maximum(np.sin(theta), 0.0))
    painters = {
        "red": _red_skin,
        "yellow": _yellow_skin,
        "bicolour": _bicolour_skin,
        "fuji": _fuji_skin,
    }
    albedo = painters[apple.variety](mottling, (streaks - 0.5) * streakiness, blush_side)
    gloss = np.clip(0.85 + 0.4 * (mottling - 0.5), 0.0, 1.0).astype(np.float32)
    lenticels = _lenticel_mask(shape, theta, rng)
    albedo = mix(albedo, LENTICEL, 0.6 * lenticels)
    gloss *= 1.0 - 0.5 * lenticels
    albedo, gloss = _stem_cavity(albedo, gloss, theta, rng)
    albedo, gloss = _calyx(albedo, gloss, theta, phi, rng)
    if apple.disease is not None:
        albedo, gloss = _disease(albedo, gloss, theta, phi, apple.disease, rng)
    return np.dstack([albedo, gloss]).astype(np.float32)


def _red_skin(mottling: np.ndarray, streaks: np.ndarray, blush_side: np.ndarray) -> np.ndarray:
    """A red variety: dark-to-bright red with faint streaks, a little yellow-green ground.

    For all varieties, ``mottling`` is a smooth field in [0, 1], ``streaks`` a signed field
    around 0 varying fast in azimuth and slowly towards the poles, and ``blush_side`` (-1..1)
    peaks on the side that faced the sun on the tree.
    """
    red_share = smoothstep(-1.0, -0.35, blush_side + 1.2 * (mottling - 0.5))
    brightness = np.clip(0.45 + 1.2 * streaks + 0.6 * (mottling - 0.5) + 0.25 * blush_side, 0, 1)
    red = mix(DARK_RED, BRIGHT_RED, brightness.astype(np.float32))
    return mix(RED_GROUND, red, red_share)


def _yellow_skin(mottling: np.ndarray, streaks: np.ndarray, blush_side: np.ndarray) -> np.ndarray:
    """A yellow variety: golden to greenish, with a faint orange blush on the sunny side."""
    base = mix(GOLD, GREEN_GOLD, np.clip(mottling + 0.3 * streaks, 0, 1))
    blush = 0.35 * smoothstep(0.3, 1.0, blush_side + 0.6 * (mottling - 0.5))
    return mix(base, ORANGE_BLUSH, blush)


def _bicolour_skin(mottling: np.ndarray, streaks: np.ndarray, blush_side: np.ndarray) -> np.ndarray:
    """A bicolour variety: yellow ground, a streaky red blush covering one side."""
    side = blush_side + 0.9 * (mottling - 0.5)
    blush = smoothstep(-0.45, 0.45, side)
    striped = smoothstep(0.0, 0.12, streaks) * smoothstep(-0.9, -0.1, side)
    coverage = np.clip(blush * (0.8 + 0.8 * streaks) + 0.5 * striped, 0.0, 1.0)
    red = mix(BLUSH_LIGHT, BLUSH_DARK, np.clip(0.45 + 1.6 * streaks, 0.0, 1.0))
    return mix(BICOLOUR_GROUND, red, coverage)


def _fuji_skin(mottling: np.ndarray, streaks: np.ndarray, blush_side: np.ndarray) -> np.ndarray:
    """A Fuji-like apple: a pale yellow-green ground that is barely warmer than a leaf, and a
    streaky pink blush over about half of it, fading into stripes on the shaded half."""
    side = blush_side + 0.9 * (mottling - 0.5)
    blush = smoothstep(-0.2, 0.5, side)
    striped = smoothstep(0.02, 0.15, streaks) * smoothstep(-0.8, 0.0, side)
    coverage = np.clip(blush * (0.6 + 0.8 * streaks) + 0.6 * striped, 0.0, 1.0)
    red = mix(FUJI_BLUSH, FUJI_BLUSH_DARK, np.clip(0.4 + 1.6 * streaks, 0.0, 1.0))
    return mix(FUJI_GROUND, red, coverage)


def _lenticel_mask(
    shape: tuple[int, int], theta: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Coverage (0..1) of lenticels: small pale dots spread uniformly over the sphere.

    A dot of fixed size on the sphere is wider in azimuth texels by 1/sin(theta); dots too close
    to the poles (hidden by the cavities anyway) are left out.
    """
    mask = np.zeros(shape, dtype=np.float32)
    count = 320
    cos_theta = rng.uniform(-0.93, 0.93, count)
    azimuth = rng.uniform(0.0, 2.0 * np.pi, count)
    size_texels = rng.uniform(0.6, 1.4, count)
    strength = rng.uniform(0.25, 0.7, count)
    rows = np.arccos(cos_theta) / np.pi * SKIN_ROWS
    columns = azimuth / (2.0 * np.pi) * SKIN_COLUMNS
    stretch = 1.0 / np.sqrt(1.0 - cos_theta**2)
    for row, column, size, stretch_x, value in zip(
        rows, columns, size_texels, stretch, strength, strict=True
    ):
        axes = (max(round(size * stretch_x), 1), max(round(size), 1))
        for wrapped_column in (column - SKIN_COLUMNS, column, column + SKIN_COLUMNS):
            centre = (round(wrapped_column), round(row))
            cv2.ellipse(mask, centre, axes, 0.0, 0.0, 360.0, float(value), -1)
    return cv2.GaussianBlur(mask, (3, 3), 0.6)


def _stem_cavity(
    albedo: np.ndarray, gloss: np.ndarray, theta: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Darken the stem cavity (ambient occlusion) and paint radiating russet in it."""
    radial = fractal_noise(theta.shape, (2, 40), 2, rng, wrap_x=True)
    occlusion = 0.3 + 0.7 * smoothstep(0.0, STEM_CAVITY_RAD, theta)
    russet = 0.85 * smoothstep(STEM_CAVITY_RAD * 1.1, STEM_CAVITY_RAD * 0.4, theta)
    albedo = mix(albedo, RUSSET, russet * (0.4 + 0.6 * radial)) * occlusion[..., None]
    return albedo, gloss * (1.0 - 0.8 * russet)


def _calyx(
    albedo: np.ndarray,
    gloss: np.ndarray,
    theta: np.ndarray,
    phi: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """The calyx at the opposite pole: a shallow dark cavity with a small star of dry sepals."""
    from_calyx = np.float32(np.pi) - theta
    occlusion = 0.4 + 0.6 * smoothstep(0.0, CALYX_CAVITY_RAD, from_calyx)
    star_phase = np.float32(rng.uniform(0.0, 2.0 * np.pi))
    star = 0.5 + 0.5 * np.cos(CALYX_SEPALS * (phi - star_phase))
    sepal_length = 0.05 + 0.09 * star
    sepals = smoothstep(0.0, 0.02, sepal_length - from_calyx)
    albedo = mix(albedo, CALYX_BROWN, sepals) * occlusion[..., None]
    return albedo, gloss * (1.0 - sepals)


def _disease(
    albedo: np.ndarray,
    gloss: np.ndarray,
    theta: np.ndarray,
    phi: np.ndarray,
    disease: DiseaseSpec,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Dark rot patches with ragged edges and holes (very dark pits with a brown rim)."""
    directions = np.stack(
        [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1
    )
    ragged = fractal_noise(theta.shape, (4, 8), 3, rng, wrap_x=True)
    for centre in _random_directions(disease.n_patches, rng):
        angle = np.arccos(np.clip(directions @ centre, -1.0, 1.0)) / (0.7 + 0.6 * ragged)
        patch = smoothstep(disease.patch_radius_rad, 0.8 * disease.patch_radius_rad, angle)
        core = patch * smoothstep(0.45, 0.7, ragged)
        albedo = mix(mix(albedo, ROT_BROWN, patch), ROT_BLACK, core)
        gloss = gloss * (1.0 - 0.8 * patch)
    for centre in _random_directions(disease.n_holes, rng):
        angle = np.arccos(np.clip(directions @ centre, -1.0, 1.0))
        rim = smoothstep(disease.hole_radius_rad * 1.3, disease.hole_radius_rad, angle)
        pit = smoothstep(disease.hole_radius_rad * 0.75, disease.hole_radius_rad * 0.55, angle)
        albedo = mix(mix(albedo, ROT_BROWN, rim), HOLE_BLACK, pit)
        gloss = gloss * (1.0 - rim)
    return albedo, gloss


def _random_directions(count: int, rng: np.random.Generator) -> np.ndarray:
    """Unit vectors (count, 3) away from the poles, where rot and holes would be hidden."""
    cos_theta = rng.uniform(-0.8, 0.8, count)
    azimuth = rng.uniform(0.0, 2.0 * np.pi, count)
    sin_theta = np.sqrt(1.0 - cos_theta**2)
    return np.column_stack(
        [sin_theta * np.cos(azimuth), sin_theta * np.sin(azimuth), cos_theta]
    ).astype(np.float32)


# --- leaves ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LeafPalette:
    """A leaf's colours (BGR albedo): upper side, the paler underside and the midrib."""

    upper_bgr: np.ndarray
    lower_bgr: np.ndarray
    vein_bgr: np.ndarray


def leaf_palette(leaf: LeafSpec, index: int, scene_seed: int) -> LeafPalette:
    """Per-leaf colour variation around ``leaf.colour_bgr``: brightness and yellowness jitter.

    Seeded from the scene seed, the leaf's position in the scene and its texture_seed, so that
    leaves sharing a texture_seed still differ.
    """
    rng = np.random.default_rng([scene_seed, index, leaf.texture_seed, 2])
    brightness = rng.uniform(0.85, 1.15)
    yellowness = rng.uniform(-0.7, 0.7)
    hue = np.array([1.0 - 0.12 * yellowness, 1.0, 1.0 + 0.3 * yellowness])
    upper = np.clip(np.asarray(leaf.colour_bgr) * brightness * hue, 0.0, 1.0)
    lower = 0.65 * upper + 0.35 * np.asarray(LEAF_UNDERSIDE)
    vein = 0.5 * upper + 0.5 * np.asarray(LEAF_VEIN)
    return LeafPalette(upper, lower, vein)


# --- background --------------------------------------------------------------------------------


@dataclass(frozen=True)
class BackdropLayout:
    """Where the background picture lies on its vertical plane (all in m).

    Texel (row 0, column 0) is at lateral offset -half_width_m and height top_m; texels are
    square, ``texel_m`` wide. ``ground_m`` is the ground (or lab floor) line, ``treeline_m`` the
    mean height of the tree crowns.
    """

    texel_m: float
    half_width_m: float
    top_m: float
    bottom_m: float
    ground_m: float
    treeline_m: float

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the picture."""
        rows = round((self.top_m - self.bottom_m) / self.texel_m)
        columns = round(2.0 * self.half_width_m / self.texel_m)
        return rows, columns

    def heights_m(self) -> np.ndarray:
        """Height (m) of every row's centre, as a column vector (rows, 1)."""
        rows = self.shape[0]
        return (self.top_m - (np.arange(rows) + 0.5) * self.texel_m)[:, None].astype(np.float32)

    def offsets_m(self) -> np.ndarray:
        """Lateral offset (m) of every column's centre, as a row vector (1, columns)."""
        columns = self.shape[1]
        offsets = -self.half_width_m + (np.arange(columns) + 0.5) * self.texel_m
        return offsets[None, :].astype(np.float32)

    def row_of(self, height_m: float) -> int:
        """The row at a height (m)."""
        return round((self.top_m - height_m) / self.texel_m - 0.5)

    def column_of(self, offset_m: float) -> int:
        """The column at a lateral offset (m)."""
        return round((offset_m + self.half_width_m) / self.texel_m - 0.5)

    def texels(self, length_m: float) -> int:
        """A length (m) in whole texels, at least one."""
        return max(round(length_m / self.texel_m), 1)


def background_texture(spec: BackgroundSpec, layout: BackdropLayout) -> np.ndarray:
    """The background picture (rows, columns, 3) float32 BGR radiance: orchard or lab wall."""
    rng = np.random.default_rng([spec.seed, 3])
    if spec.indoor:
        return _lab_wall(layout, rng)
    return _orchard_backdrop(layout, rng)


@dataclass(frozen=True)
class FlatLayout:
    """A square picture on a horizontal plane (the sky's cloud deck, or the ground), centred
    over the tree, ``height_m`` above (positive) or below (negative) the eye; texels are
    ``texel_m`` wide and the picture reaches ``half_size_m`` from its centre (m)."""

    texel_m: float
    half_size_m: float
    height_m: float

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the picture."""
        size = round(2.0 * self.half_size_m / self.texel_m)
        return size, size

    def distances_m(self) -> np.ndarray:
        """Horizontal distance (m) of every texel centre from the picture's centre."""
        offsets = -self.half_size_m + (np.arange(self.shape[0]) + 0.5) * self.texel_m
        return np.hypot(offsets[:, None], offsets[None, :]).astype(np.float32)


def overhead_texture(spec: BackgroundSpec, layout: FlatLayout) -> np.ndarray:
    """What a camera looking steeply up sees: sky with clouds outdoors, the ceiling indoors.

    The sky is pale near the horizon and blue above SKY_HAZE_ELEVATION_RAD, matching the
    background plane's picture (pale just above the treeline, blue well above it) wherever the
    two meet; clouds gather only above ~70 deg of elevation, beyond the top of that picture
    (whose own clouds thin out towards its top), and the edge is uniform where the warp
    repeats it.
    """
    rng = np.random.default_rng([spec.seed, 5])
    if spec.indoor:
        blotches = fractal_noise(layout.shape, (8, 8), 3, rng)
        return _plain(CEILING, layout.shape) * (0.97 + 0.06 * blotches[..., None])
    elevation = np.arctan2(np.float32(layout.height_m), layout.distances_m())
    sky = _sky_colour(elevation / np.float32(SKY_HAZE_ELEVATION_RAD))
    cloudiness = fractal_noise(layout.shape, (12, 12), 5, rng)
    cover = smoothstep(0.5, 0.68, cloudiness) * smoothstep(1.2, 1.4, elevation)
    clouds = mix(CLOUD_SHADE, CLOUD_WHITE, smoothstep(0.5, 0.8, cloudiness))
    return mix(sky, clouds, cover)


def _plain(colour: Colour, shape: tuple[int, int]) -> np.ndarray:
    """A picture of one colour (rows, columns, 3) float32."""
    return np.full((*shape, 3), colour, dtype=np.float32)


def ground_texture(spec: BackgroundSpec, layout: FlatLayout) -> np.ndarray:
    """What a camera looking steeply down sees: grass outdoors, the lab floor indoors."""
    rng = np.random.default_rng([spec.seed, 6])
    rows, columns = layout.shape
    patches = fractal_noise(layout.shape, (rows // 25, columns // 25), 4, rng)
    if spec.indoor:
        return _plain(FLOOR, layout.shape) * (0.95 + 0.1 * patches[..., None])
    return mix(GRASS, GRASS_DRY, smoothstep(0.35, 0.75, patches))


# Background radiance (BGR): sky, clouds, the next row, ground; the lab's wall, floor, ceiling.
SKY_HAZE_HEIGHT_M = 3.0
SKY_HAZE_ELEVATION_RAD = 0.4
SKY_HORIZON: Colour = (1.00, 0.95, 0.90)
SKY_ZENITH: Colour = (0.95, 0.66, 0.42)
CLOUD_WHITE: Colour = (1.15, 1.15, 1.13)
CLOUD_SHADE: Colour = (0.80, 0.78, 0.76)
FAR_FOLIAGE: Colour = (0.26, 0.40, 0.32)
CANOPY_DARK: Colour = (0.03, 0.09, 0.05)
CANOPY_LIT: Colour = (0.07, 0.25, 0.14)
UNDER_CANOPY: Colour = (0.08, 0.16, 0.12)
BARK: Colour = (0.09, 0.12, 0.15)
POST_GREY: Colour = (0.30, 0.31, 0.31)
WIRE_GREY: Colour = (0.26, 0.27, 0.27)
GRASS: Colour = (0.05, 0.19, 0.11)
GRASS_DRY: Colour = (0.08, 0.21, 0.21)
WALL: Colour = (0.60, 0.56, 0.52)
FLOOR: Colour = (0.28, 0.30, 0.32)
SKIRTING: Colour = (0.16, 0.16, 0.17)
CEILING: Colour = (0.78, 0.78, 0.77)


def _orchard_backdrop(layout: BackdropLayout, rng: np.random.Generator) -> np.ndarray:
    """Sky with clouds, a hazy far row, the next row's canopy on trunks and posts, grass below.

    Painted back to front; a slight blur at the end stands for the defocus of far objects.
    """
    heights, offsets = layout.heights_m(), layout.offsets_m()
    picture = _sky(layout, heights, rng)
    far_crowns = _crown_line(layout, offsets, rng, spacing_m=(1.8, 3.0), height_m=0.25)
    far_row = heights < far_crowns + 0.45
    haze = fractal_noise(layout.shape, (6, 60), 3, rng)
    picture[far_row] = mix(FAR_FOLIAGE, SKY_HORIZON, 0.25 + 0.2 * haze)[far_row]
    under = (heights < layout.ground_m + 0.9) & (heights >= layout.ground_m)
    picture[np.broadcast_to(under, far_row.shape)] = UNDER_CANOPY
    _draw_trunks(picture, layout, rng)
    crowns = _crown_line(layout, offsets, rng, spacing_m=(0.9, 1.5), height_m=0.35)
    _draw_canopy(picture, layout, heights, crowns, rng)
    _draw_posts_and_wires(picture, layout, rng)
    _draw_grass(picture, layout, heights, rng)
    return cv2.GaussianBlur(picture, (0, 0), 0.8)


def _sky(layout: BackdropLayout, heights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Sky, pale in a haze band just above the treeline and blue above it, with clouds that
    thin out towards the picture's top, where the overhead picture takes over.

    The band follows height above the treeline rather than elevation from one eye: a flat
    picture seen obliquely (along the row) would otherwise show the wrong shade of sky.
    """
    above_trees = heights - np.float32(layout.treeline_m)
    zenith_share = np.clip(above_trees / np.float32(SKY_HAZE_HEIGHT_M), 0.0, 1.0)
    sky = _sky_colour(np.broadcast_to(zenith_share, layout.shape))
    rows, columns = layout.shape
    cloudiness = fractal_noise(layout.shape, (max(rows // 60, 2), columns // 90), 5, rng)
    below_top = smoothstep(layout.top_m, layout.top_m - 4.0, heights)
    clear_of_trees = smoothstep(0.5, 3.0, above_trees)
    cover = smoothstep(0.5, 0.68, cloudiness) * clear_of_trees * below_top
    shading = smoothstep(0.5, 0.8, cloudiness)
    clouds = mix(CLOUD_SHADE, CLOUD_WHITE, shading)
    return mix(sky, clouds, cover)


def _sky_colour(zenith_share: np.ndarray) -> np.ndarray:
    """Clear sky from the pale horizon (share 0) to full blue (share 1)."""
    return mix(SKY_HORIZON, SKY_ZENITH, np.clip(zenith_share, 0.0, 1.0) ** 0.7)


def _crown_line(
    layout: BackdropLayout,
    offsets: np.ndarray,
    rng: np.random.Generator,
    spacing_m: tuple[float, float],
    height_m: float,
) -> np.ndarray:
    """Top of a row of tree crowns (m) per column: round crowns of random size and spacing."""
    top = np.full(offsets.shape, layout.treeline_m - height_m, dtype=np.float32)
    position = -layout.half_width_m
    while position < layout.half_width_m:
        half_width = rng.uniform(0.5, 0.8) * (spacing_m[0] + spacing_m[1]) / 2
        crown_height = layout.treeline_m + rng.uniform(-0.5, 1.0) * height_m
        inside = np.clip(1.0 - ((offsets - position) / half_width) ** 2, 0.0, None)
        top = np.maximum(top, crown_height - height_m + height_m * np.sqrt(inside))
        position += rng.uniform(*spacing_m)
    ripple = value_noise(offsets.shape, (1, offsets.shape[1] // 6), rng)
    return top + 0.12 * (ripple - 0.5)


def _draw_trunks(picture: np.ndarray, layout: BackdropLayout, rng: np.random.Generator) -> None:
    """Tree trunks of the next row from the ground up into the canopy, every ~1 m."""
    position = -layout.half_width_m
    bottom_row = layout.row_of(layout.ground_m)
    while position < layout.half_width_m:
        half_width = layout.texels(rng.uniform(0.04, 0.07))
        column = layout.column_of(position)
        top_row = layout.row_of(layout.ground_m + rng.uniform(0.9, 1.3))
        shade = float(rng.uniform(0.8, 1.2))
        colour = tuple(float(v) * shade for v in BARK)
        corners = (column - half_width, top_row), (column + half_width, bottom_row)
        cv2.rectangle(picture, *corners, colour, -1)
        position += rng.uniform(0.8, 1.3)


def _draw_canopy(
    picture: np.ndarray,
    layout: BackdropLayout,
    heights: np.ndarray,
    crowns: np.ndarray,
    rng: np.random.Generator,
) -> None:
    """The canopy: dark foliage masses of overlapping leaf clusters, lit from above.

    Cluster blobs are painted into a foliage layer, which is then cut out by the crown line and
    a ragged canopy bottom.
    """
    foliage = _plain(CANOPY_DARK, picture.shape[:2])
    rows, columns = layout.shape
    top_row = layout.row_of(layout.treeline_m + 0.6)
    bottom_row = layout.row_of(layout.ground_m + 0.7)
    count = int(columns * (bottom_row - top_row) / 18)
    ys = rng.integers(top_row, bottom_row, count)
    xs = rng.integers(0, columns, count)
    radii = rng.integers(layout.texels(0.05), layout.texels(0.18) + 1, count)
    height_share = (bottom_row - ys) / max(bottom_row - top_row, 1)
    brightness = np.clip(rng.uniform(0.0, 0.8, count) + 0.4 * height_share, 0.0, 1.0)
    dark, lit = np.asarray(CANOPY_DARK), np.asarray(CANOPY_LIT)
    for y, x, radius, light in zip(ys, xs, radii, brightness, strict=True):
        colour = dark + (lit - dark) * light
        cv2.circle(foliage, (int(x), int(y)), int(radius), tuple(float(c) for c in colour), -1)
        highlight = tuple(float(c) for c in np.minimum(colour * 1.35, 1.0))
        offset = max(int(radius) // 3, 1)
        cv2.circle(foliage, (int(x) - offset, int(y) - offset), int(radius) // 2, highlight, -1)
    ragged = fractal_noise(layout.shape, (rows // 12, columns // 12), 3, rng)
    canopy_bottom = layout.ground_m + 0.55 + 0.3 * (ragged - 0.5)
    crown_edge = crowns + 0.25 * (ragged - 0.5)
    inside = (heights < crown_edge) & (heights > canopy_bottom)
    picture[inside] = foliage[inside]


def _draw_posts_and_wires(
    picture: np.ndarray, layout: BackdropLayout, rng: np.random.Generator
) -> None:
    """Trellis posts every ~6 m and two wires between them, in front of the canopy."""
    post_top = layout.row_of(layout.treeline_m + 0.1)
    ground_row = layout.row_of(layout.ground_m)
    position = -layout.half_width_m + rng.uniform(0.0, 6.0)
    half_width = layout.texels(0.05)
    while position < layout.half_width_m:
        column = layout.column_of(position)
        cv2.rectangle(
            picture,
            (column - half_width, post_top),
            (column + half_width, ground_row),
            POST_GREY,
            -1,
        )
        position += rng.uniform(5.0, 7.0)
    for wire_height_m in (layout.ground_m + 1.0, layout.ground_m + 1.7):
        row = layout.row_of(wire_height_m)
        cv2.line(picture, (0, row), (layout.shape[1] - 1, row), WIRE_GREY, 1)


def _draw_grass(
    picture: np.ndarray, layout: BackdropLayout, heights: np.ndarray, rng: np.random.Generator
) -> None:
    """Grass with dry patches below the ground line."""
    ground = np.broadcast_to(heights < layout.ground_m, picture.shape[:2])
    rows, columns = layout.shape
    dryness = fractal_noise(layout.shape, (rows // 20, columns // 20), 4, rng)
    grass = mix(GRASS, GRASS_DRY, smoothstep(0.35, 0.75, dryness))
    picture[ground] = grass[ground]


def _lab_wall(layout: BackdropLayout, rng: np.random.Generator) -> np.ndarray:
    """A plain lab wall (grey-blue, brighter towards the ceiling lights) over a grey floor."""
    heights = layout.heights_m()
    rows, columns = layout.shape
    ceiling_m = layout.ground_m + 3.0
    brightening = 0.9 + 0.15 * smoothstep(layout.ground_m, ceiling_m, heights)
    blotches = fractal_noise(layout.shape, (rows // 40, columns // 40), 3, rng)
    picture = _plain(WALL, (rows, columns))
    picture *= (brightening * (0.97 + 0.06 * blotches))[..., None]
    floor = np.broadcast_to(heights < layout.ground_m, (rows, columns))
    picture[floor] = (np.float32(FLOOR) * (0.95 + 0.1 * blotches[..., None]))[floor]
    skirting = (heights >= layout.ground_m) & (heights < layout.ground_m + 0.1)
    picture[np.broadcast_to(skirting, (rows, columns))] = SKIRTING
    picture[np.broadcast_to(heights > ceiling_m, (rows, columns))] = CEILING
    return cv2.GaussianBlur(picture, (0, 0), 0.8)
