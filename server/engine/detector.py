"""Apple candidate detector: the paper's adaptive Hough transform (HT) over the whole image.

The paper (section "The Visual Feature Tracker") searches each acquired image for possible target
apples F_i(x_i, y_i, r_i) with a Hough transform whose parameters are varied from coarse to fine,
so that no parameter has to be tuned per image. This module implements that search:

1. Colour: every pixel gets a soft apple-colour membership (`fruit_probability`) from its CIE
   Lab chroma projected on a warm hue axis between red and yellow. Green leaves and blue sky
   project below zero, grey bark, posts and specular highlights near zero, red, yellow and
   bicolour skin above; shadows darken but keep the hue.
2. Coarse to fine Hough: the radius range is split into bands of at most `band_ratio`; each band
   is searched on a copy of the membership map downscaled so that its smallest radius becomes
   `hough_radius_px` (the speed knob), with coarse-to-fine passes whose threshold demands a
   decreasing fraction of a full circle's outline: one cv2.HoughCirclesWithAccumulator
   transform at the loosest threshold, whose votes per circle tell the stricter passes it meets.
3. Duplicates across passes and bands are merged (centre distance and radius ratio); how many
   passes found a circle is kept as evidence.
4. Each merged circle with a fruit-to-background edge on at least a quarter of its rim is
   refined on a pyramid level of the membership map by an integro-differential search (the
   circle across which the ray-averaged membership falls most, robust to partial occlusion),
   then measured: the fraction of rays crossing an outline at its radius (boundary support),
   the fill, and the contrast across the visible arc only (a leaf over the middle of an
   occluded apple does not count against it, so the circle of the whole apple is kept).
   Circles with too little support or contrast are dropped. The survivors must also show a
   colour edge that points along the ray on at least half of the rim (a cue beyond colour
   membership: a circle laid over foliage or over the blush half of an apple meets edges in
   every direction); the rest are scored in [0, 1] and de-duplicated (non-maximum suppression).

Bad input: anything that is not a non-empty H x W x 3 uint8 array raises ValueError (a programming
error in the caller). A well-formed image without usable content (all black, saturated, uniform,
or smaller than the smallest apple) is a legitimate frame without apples and gives an empty list.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from server.engine.ellipse_fit import parabolic_offset

WARM_HUE_AXIS_DEG = 15.0
"""Lab hue angle (deg) of the warm axis. Projected on an axis at angle t, a colour of hue h and
chroma C gives C cos(h - t): green leaves (h ~ 105-140 deg) and blue sky (h ~ 240-290 deg) must
come out negative, red to magenta (h ~ -15-40 deg) and yellow (h ~ 70-95 deg) apple skin
positive. That holds for t in (0, 30) deg; 15 deg is the middle of that interval."""

FRUIT_CHROMA_LAB = 5.0
"""Warm chroma (Lab units) at which a pixel is as likely fruit as not: about two
just-noticeable colour differences (Delta E ~ 2.3) above neutral grey. Leaves and sky lie below
zero by construction of the axis; bark and posts lie near zero."""

FRUIT_CHROMA_SOFTNESS_LAB = 2.0
"""Width (Lab units) of the logistic ramp from background to fruit: one just-noticeable
difference, so sensor noise does not flip membership."""


@dataclass(frozen=True)
class Candidate:
    """A possible target apple: circle centre and radius (px, image origin top-left) and a score
    in [0, 1] (higher is more apple-like)."""

    x_px: float
    y_px: float
    r_px: float
    score: float


@dataclass(frozen=True)
class DetectorConfig:
    """Parameters of the adaptive Hough search; none of them is meant to be tuned per image.

    The radius range comes from the camera and the working distances (`for_camera`) or, for an
    arbitrary photograph, from the image size (`for_image`). Speed knobs: `hough_radius_px`
    (the downscale of the coarse passes) and the finest of `boundary_fractions` (the loosest
    pass finds most circles and costs most, in the Hough transform and in the refinement). The
    defaults take about 20 ms per 640 x 480 frame on one core (benchmarks/detector_real.py
    prints the figure; this VM's timings drift by tens of percent).
    """

    min_radius_px: float
    max_radius_px: float
    band_ratio: float = 2.0
    """Largest max/min radius ratio searched by one Hough band."""
    hough_radius_px: float = 12.0
    """Each band is downscaled so that its smallest radius becomes this (px): the speed knob of
    the coarse passes (smaller is faster and coarser; the refinement restores full precision).
    Measured with three Hough transforms per band (before the one-transform passes): 10 px
    cost 14 % less of the detector's time and the real photographs could not tell the two
    apart (fuji_sfm F1 0.540 against 0.525, inside the 90 % bootstrap interval 0.46-0.60 of
    `benchmarks/detector_split.py`), but its coarser circles miss the prefilter on an apple
    with a leaf over 30-50 % of its outline (tests/test_detector.py)."""
    boundary_fractions: tuple[float, ...] = (0.6, 0.4, 0.25)
    """Vote thresholds of the passes, coarse to fine, as a fraction of the votes a complete,
    ideal circle collects (about pi r): the loosest is the transform's accumulator threshold
    at the band's smallest radius, the stricter ones are applied to each circle's votes at its
    own radius (`_hough_band`)."""
    min_edge_drop: float = 0.25
    """Smallest fall of fruit membership across the boundary on one ray for it to count as an
    apple outline there."""
    min_boundary_support: float = 0.5
    """Smallest fraction of rays that cross an apple outline on the circle: the paper's tracker
    loses apples with more than half of the boundary occluded."""
    min_contrast: float = 0.3
    """Smallest median fall of membership from just inside the outline to the wide outer ring,
    over the rays that cross the outline."""
    min_outline_support: float = 0.5
    """Smallest fraction of rays that cross a radial colour edge at the outline (see
    `_radial_edge_support`; tested on the circles that pass the membership tests): as for the
    boundary support, the paper's tracker loses apples with more than half of the outline
    hidden. 0 switches the test off."""
    max_candidates: int = 64
    """Upper bound on Hough circles kept per radius band, in OpenCV's order (the centres with
    the most votes first; bounds the run time on cluttered images)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_radius_px) and math.isfinite(self.max_radius_px)):
            raise ValueError("radius range must be finite")
        if self.min_radius_px < 2.0:
            raise ValueError(f"min_radius_px must be >= 2 px, got {self.min_radius_px}")
        if self.max_radius_px < self.min_radius_px:
            raise ValueError(
                f"max_radius_px ({self.max_radius_px}) must be >= min_radius_px "
                f"({self.min_radius_px})"
            )
        if self.band_ratio <= 1.0:
            raise ValueError("band_ratio must be > 1")
        if self.hough_radius_px < 4.0:
            raise ValueError("hough_radius_px must be >= 4 px")
        if not self.boundary_fractions or not all(0 < f <= 1 for f in self.boundary_fractions):
            raise ValueError("boundary_fractions must be a non-empty tuple of values in (0, 1]")
        if self.max_candidates < 1:
            raise ValueError("max_candidates must be >= 1")

    @classmethod
    def for_camera(
        cls,
        focal_length_px: float,
        min_distance_m: float,
        max_distance_m: float,
        apple_radius_m: float = 0.038,
        apple_radius_tolerance: float = 0.2,
    ) -> DetectorConfig:
        """Radius range of apples seen between the two working distances (camera to apple
        centre, m), with apple radii within +-tolerance (relative) of `apple_radius_m`."""
        r_min, r_max = projected_radius_range_px(
            focal_length_px, min_distance_m, max_distance_m, apple_radius_m, apple_radius_tolerance
        )
        return cls(min_radius_px=r_min, max_radius_px=r_max)

    @classmethod
    def for_image(cls, width_px: int, height_px: int) -> DetectorConfig:
        """Default for photographs of unknown scale: radii from 1/50 to 1/6 of the shorter side
        (far-row fruit that small is not a servo target; a nearer apple fills the frame)."""
        short_side = min(width_px, height_px)
        return cls(min_radius_px=max(4.0, short_side / 50.0), max_radius_px=short_side / 6.0)


def projected_radius_range_px(
    focal_length_px: float,
    min_distance_m: float,
    max_distance_m: float,
    apple_radius_m: float = 0.038,
    apple_radius_tolerance: float = 0.2,
) -> tuple[float, float]:
    """Smallest and largest image radius (px) of a spherical apple between the two distances.

    A sphere of radius R at distance Z projects (on the optical axis) to a circle of radius
    f R / sqrt(Z^2 - R^2) px; off-axis it becomes a slightly larger ellipse.
    """
    if focal_length_px <= 0 or apple_radius_m <= 0 or not 0 <= apple_radius_tolerance < 1:
        raise ValueError("focal length and apple radius must be positive, tolerance in [0, 1)")
    small_m = apple_radius_m * (1.0 - apple_radius_tolerance)
    large_m = apple_radius_m * (1.0 + apple_radius_tolerance)
    if not large_m < min_distance_m <= max_distance_m:
        raise ValueError(
            f"need apple radius ({large_m} m) < min_distance_m ({min_distance_m}) <= "
            f"max_distance_m ({max_distance_m})"
        )
    r_min = focal_length_px * small_m / math.sqrt(max_distance_m**2 - small_m**2)
    r_max = focal_length_px * large_m / math.sqrt(min_distance_m**2 - large_m**2)
    return r_min, r_max


def lab_planes(image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CIE L* (0-100), a* and b* of a BGR image (float32)."""
    return lab_planes_of_u8(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2LAB))


def lab_planes_of_u8(lab_u8: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CIE L* (0-100), a* and b* (float32) of an image in OpenCV's 8-bit Lab encoding (uint8).
    The planes are split apart before they are converted: contiguous planes convert faster
    than the strided channels of a float copy of the image."""
    lightness, a_u8, b_u8 = cv2.split(lab_u8)
    offset = np.float32(128.0)
    return (
        lightness.astype(np.float32) * np.float32(100.0 / 255.0),
        a_u8.astype(np.float32) - offset,
        b_u8.astype(np.float32) - offset,
    )


def logistic(ramp: np.ndarray) -> np.ndarray:
    """1 / (1 + exp(-ramp)), the soft membership ramps' shape, as (1 + tanh(ramp / 2)) / 2: the
    same function without exp's overflow for large negative ramps, in half the time (three
    passes in place over a float32 plane instead of clip, exp, add and divide)."""
    half = np.multiply(ramp, np.float32(0.5), dtype=np.float32)
    np.tanh(half, out=half)
    half += np.float32(1.0)
    half *= np.float32(0.5)
    return half


def warm_chroma_of(a_star: np.ndarray, b_star: np.ndarray) -> np.ndarray:
    """Lab a* and b* (float32 planes) projected on the `WARM_HUE_AXIS_DEG` axis."""
    axis = math.radians(WARM_HUE_AXIS_DEG)
    return a_star * np.float32(math.cos(axis)) + b_star * np.float32(math.sin(axis))


def _fruit_ramp_of_lab_u8() -> np.ndarray:
    """The 1 x 4 affine map from OpenCV's 8-bit Lab (L, a* + 128, b* + 128) to the fruit ramp
    (warm chroma - FRUIT_CHROMA_LAB) / FRUIT_CHROMA_SOFTNESS_LAB: one cv2.transform pass over
    the frame instead of splitting it into planes (a third less time for `fruit_probability`)."""
    axis = math.radians(WARM_HUE_AXIS_DEG)
    cos_t, sin_t = math.cos(axis), math.sin(axis)
    offset = -(128.0 * (cos_t + sin_t) + FRUIT_CHROMA_LAB)
    return np.array([[0.0, cos_t, sin_t, offset]], dtype=np.float32) / FRUIT_CHROMA_SOFTNESS_LAB


_FRUIT_RAMP_OF_LAB_U8 = _fruit_ramp_of_lab_u8()


def fruit_probability(image_bgr: np.ndarray) -> np.ndarray:
    """Soft apple-colour membership in [0, 1] (float32): a logistic ramp of the warm chroma
    centred at `FRUIT_CHROMA_LAB`, `FRUIT_CHROMA_SOFTNESS_LAB` wide.

    Working on membership instead of raw chroma makes an apple a uniform blob: the desaturated
    sunlit side and the saturated shaded side of the skin both saturate near 1, so the only
    strong edges left are the apple's outline against leaves, sky and bark.
    """
    return fruit_probability_of_lab_u8(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2LAB))


def fruit_probability_of_lab_u8(lab_u8: np.ndarray) -> np.ndarray:
    """`fruit_probability` of an image in OpenCV's 8-bit Lab."""
    return logistic(cv2.transform(lab_u8.astype(np.float32), _FRUIT_RAMP_OF_LAB_U8))


@dataclass(frozen=True)
class _HoughCircle:
    """A circle from one band's Hough transform, in full-resolution px, with its votes as a
    fraction of a full outline's (pi r at the band's scale) and how many of the coarse-to-fine
    passes they meet (strictest first: 1 = only the loosest)."""

    x_px: float
    y_px: float
    r_px: float
    band: int
    outline_votes: float
    passes_met: int


@dataclass
class _Cluster:
    """Hough circles from several passes that describe the same apple."""

    x_px: float
    y_px: float
    r_px: float
    passes: set[tuple[int, int]]


def radius_bands(
    min_radius_px: float, max_radius_px: float, band_ratio: float
) -> list[tuple[float, float]]:
    """Split [min, max] (px) geometrically into bands whose max/min ratio is at most band_ratio."""
    n_bands = max(1, math.ceil(math.log(max_radius_px / min_radius_px) / math.log(band_ratio)))
    ratio = (max_radius_px / min_radius_px) ** (1.0 / n_bands)
    return [(min_radius_px * ratio**i, min_radius_px * ratio ** (i + 1)) for i in range(n_bands)]


OPENING_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
"""3 x 3 disc for the openings that remove one-pixel fringes from membership masks."""

CANNY_HIGH = 220.0
"""Canny high threshold (Sobel L1 magnitude) on the 8-bit membership map (255 = fruit): an
outline blurred over about three pixels gives some 2.7 times its step, so this keeps outlines
where membership falls by about 0.3, the smallest contrast an apple is accepted with."""


def _hough_band(
    small_membership: np.ndarray,
    band: int,
    r_lo_px: float,
    r_hi_px: float,
    config: DetectorConfig,
    full_size: tuple[int, int],
) -> list[_HoughCircle]:
    """The passes of one radius band, on the membership map downscaled to the band's coarse
    scale (`_band_images`), from one accumulator.

    A 3 x 3 opening removes the thin colour fringes JPEG and lens aberration leave along
    high-contrast leaf and wire edges; apples at this scale are 2 hough_radius_px or more across.
    The transform runs once, at the loosest pass's threshold; the votes OpenCV reports for each
    circle (edge points at its radius) say which stricter passes it meets: a pass demands votes
    for `boundary_fractions[k]` of the circle's full outline (pi r, see `boundary_fractions`).
    One transform per pass (three) costs twice as much; on the real photographs
    (benchmarks/detector_split.py) three gave fuji_sfm F1 0.525 and a mean centre error of
    10.0 px, one (with the best-voted circle representing a cluster, `_cluster_passes`) 0.533
    and 10.0 px.
    """
    width, height = full_size
    sx, sy = width / small_membership.shape[1], height / small_membership.shape[0]
    scale = min(1.0, config.hough_radius_px / r_lo_px)
    r_lo, r_hi = r_lo_px * scale, r_hi_px * scale
    small = cv2.morphologyEx(small_membership, cv2.MORPH_OPEN, OPENING_KERNEL)
    small = cv2.GaussianBlur((small * 255.0).astype(np.uint8), (0, 0), 1.0)
    circles = cv2.HoughCirclesWithAccumulator(
        small,
        cv2.HOUGH_GRADIENT,
        dp=1,
        minDist=r_lo,
        param1=CANNY_HIGH,
        param2=max(4.0, min(config.boundary_fractions) * math.pi * r_lo),
        minRadius=math.floor(r_lo),
        maxRadius=math.ceil(r_hi),
    )
    if circles is None:
        return []
    strict_first = sorted(config.boundary_fractions, reverse=True)
    found = []
    for x, y, r, votes in circles[0, : config.max_candidates]:
        outline_votes = float(votes) / (math.pi * r)
        met = sum(1 for fraction in strict_first[:-1] if outline_votes >= fraction)
        found.append(_HoughCircle(x * sx, y * sy, r * (sx + sy) / 2, band, outline_votes, met + 1))
    return found


def _band_images(
    membership: np.ndarray, bands: list[tuple[float, float]], hough_radius_px: float
) -> Iterator[np.ndarray]:
    """The membership map downscaled for each band, so that the band's smallest radius becomes
    `hough_radius_px`: each copy is area-averaged from the previous one (the bands' scales
    differ by `band_ratio`), in 55 % of the time of averaging every copy from the full frame
    (1.4 against 2.6 ms at 640 x 480)."""
    height, width = membership.shape
    source = membership
    for r_lo, _ in bands:
        scale = min(1.0, hough_radius_px / r_lo)
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        if size != (source.shape[1], source.shape[0]):
            source = cv2.resize(source, size, interpolation=cv2.INTER_AREA)
        yield source


def _cluster_passes(circles: list[_HoughCircle]) -> list[_Cluster]:
    """Merge duplicate Hough circles, the best-voted first (the largest share of a full
    outline); a circle joins the first cluster whose centre is within half the smaller radius
    and whose radius differs by less than a factor 1.4 (the matching tolerance of a
    detection). The first circle of a cluster represents it, so that of a whole apple's circle
    and a fragment's that merge, the whole one is refined; the cluster collects every (band,
    pass) its circles meet."""
    ordered = sorted(circles, key=lambda c: -c.outline_votes)
    xyr = np.array([(c.x_px, c.y_px, c.r_px) for c in ordered]).reshape(-1, 3)
    small = np.minimum(xyr[:, None, 2], xyr[None, :, 2])
    large = np.maximum(xyr[:, None, 2], xyr[None, :, 2])
    distance = np.hypot(xyr[:, None, 0] - xyr[None, :, 0], xyr[:, None, 1] - xyr[None, :, 1])
    same = (distance < 0.5 * small) & (large < 1.4 * small)
    clusters: list[_Cluster] = []
    cluster_of = np.full(len(ordered), -1)  # index into clusters of its representative, or -1
    for i, c in enumerate(ordered):
        passes = {(c.band, k) for k in range(c.passes_met)}
        joinable = cluster_of[:i][same[i, :i] & (cluster_of[:i] >= 0)]
        if len(joinable) == 0:
            cluster_of[i] = len(clusters)
            clusters.append(_Cluster(c.x_px, c.y_px, c.r_px, passes))
        else:
            clusters[joinable.min()].passes.update(passes)
    return clusters


EVIDENCE_RAYS = 64
"""Rays cast from a candidate's centre to measure its evidence (angular resolution 5.6 deg)."""

SEARCH_RAYS = 32
"""Rays per centre hypothesis in the circle search (the mean over rays needs fewer)."""

REFINE_RADIUS_PX = 24.0
"""Refinement samples the pyramid level where the candidate radius is 24-48 px: enough pixels
for sub-pixel circles, and the pyramid's smoothing matches the sampling step."""

PREFILTER_RADIUS_PX = 12.0
"""The prefilter samples the coarser level where the Hough radius is 12-24 px."""

PREFILTER_MIN_SUPPORT = 0.35
"""A Hough circle is refined only if at least a quarter of its rays cross a fruit-to-background
edge near its radius (with half the usual fall, in the wide rim rings): a loose bound (the
circle is not yet refined, and half of an accepted apple's outline may be hidden) that skips
most circles on leaves."""

RIM_INNER, RIM_OUTER = (0.7, 0.95), (1.05, 1.3)
"""Radial extents (multiples of r) of the rings the prefilter compares: wide enough to hold the
outline of a Hough circle whose radius or centre is off by a tenth of the radius."""

EDGE_HALF_WIDTH_PX = 1.5
"""Half the span (px at the sampled level) over which the fall across the outline is taken:
the blur of a sharp outline after the pyramid's smoothing."""

INNER_RING = (0.55, 0.9)
OUTER_RING = (1.1, 1.45)
"""Radial extents (multiples of r) of the wide rings whose membership gives fill and contrast."""

NEAR_INNER, NEAR_OUTER = (0.85, 0.95), (1.05, 1.15)
"""Radial extents (multiples of r) of the narrow rings whose membership fall tells whether a ray
crosses an outline at r."""

EVIDENCE_RADII = np.linspace(0.5, 1.5, 41)
"""Ray samples (multiples of r) for the evidence."""

MIN_SEARCH_RADIUS_PX = 3.0
"""Radii (level px) below which a circle cannot be told from blur; the search clamps to it."""

REMAP_MAX_ROWS = 16384
"""cv2.remap takes maps of fewer than 32767 rows: longer ray batches are split."""


@dataclass(frozen=True)
class _Search:
    """One stage of the circle search; all lengths are multiples of the current radius."""

    grid_step: float
    """Step of the 3 x 3 grid of centre hypotheses."""
    radius_range: tuple[float, float]
    radius_step: float
    iterations: int
    """Grid searches in a row, each centred on the previous best (a hill climb)."""


COARSE_SEARCH = _Search(0.1, (0.55, 1.6), 0.04, 1)
"""The grid covers the Hough centre error (about one coarse pixel, under 0.1 r); the radius
range covers the width of a band and the Hough radius error."""

FINE_SEARCH = _Search(0.025, (0.85, 1.15), 0.02, 2)
"""Two climbs of 0.025 r, then parabolic interpolation: sub-pixel centres and radii. Radii are
stepped by 0.02 r (0.5-1 px at the refinement level) and interpolated: steps of 0.01 r take
twice the fine search's ray samples and gave the same F1 on the real photographs (0.479 against
0.481)."""


@dataclass(frozen=True)
class _Evidence:
    """Evidence that circles outline apples (arrays, one value per circle)."""

    support: np.ndarray
    """Fraction of rays that cross a fruit-to-background outline at r."""
    fill: np.ndarray
    """Mean membership of the inner ring."""
    contrast: np.ndarray
    """Median, over the rays that cross the outline, of the fall from the narrow inner ring to
    the wide outer ring: measured on the visible arc only, so a leaf over the middle of the
    apple (or over half its outline) does not lower it, and high only when the background
    stays non-fruit beyond the outline."""


def _pyramid(membership: np.ndarray, levels: int) -> list[np.ndarray]:
    """Gaussian pyramid of the membership map; level k samples full-resolution px 2^k i."""
    pyramid = [cv2.GaussianBlur(membership, (0, 0), 1.0)]
    for _ in range(levels):
        if min(pyramid[-1].shape) < 8:
            break
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    return pyramid


def _octave(r_px: np.ndarray, level_radius_px: float) -> np.ndarray:
    """Octave of each radius relative to level_radius_px (negative below it)."""
    return np.floor(np.log2(np.maximum(r_px, 1.0) / level_radius_px)).astype(int)


@functools.lru_cache(maxsize=64)
def _ray_offsets(n_rays: int, radii_rel: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """x and y offsets (n_rays x T, float32, multiples of the radius) of the samples along
    n_rays evenly spaced rays at the given multiples of the radius: the same few ray patterns
    serve every circle of every frame, so they are computed once."""
    angles = np.linspace(0.0, 2.0 * np.pi, n_rays, endpoint=False)
    radii = np.asarray(radii_rel)
    unit_x = (np.cos(angles)[:, None] * radii[None, :]).astype(np.float32)
    unit_y = (np.sin(angles)[:, None] * radii[None, :]).astype(np.float32)
    unit_x.flags.writeable = unit_y.flags.writeable = False
    return unit_x, unit_y


def _sample_rays(
    level_image: np.ndarray, circles: np.ndarray, radii_rel: np.ndarray, n_rays: int
) -> np.ndarray:
    """Values of a (one- or multi-channel) level image along n_rays rays from each circle's
    centre (circles C x 3: x, y, r in level px) at the given multiples of its radius: an array
    C x n_rays x T (x channels)."""
    unit_x, unit_y = _ray_offsets(n_rays, tuple(radii_rel.tolist()))
    x, y, r = (circles[:, i, None, None].astype(np.float32) for i in range(3))
    n, t = len(circles) * n_rays, len(radii_rel)
    map_x, map_y = (x + r * unit_x).reshape(n, t), (y + r * unit_y).reshape(n, t)
    chunks = [
        cv2.remap(
            level_image,
            map_x[start : start + REMAP_MAX_ROWS],
            map_y[start : start + REMAP_MAX_ROWS],
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        for start in range(0, n, REMAP_MAX_ROWS)
    ]
    samples = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
    return samples.reshape(len(circles), n_rays, t, *level_image.shape[2:])


def _peak_with_offset(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Sub-sample offsets of the maxima at `index` along the last axis of 2-D `values`."""
    rows = np.arange(len(values))
    inner = np.clip(index, 1, values.shape[1] - 2)
    offset = parabolic_offset(values[rows, inner - 1], values[rows, inner], values[rows, inner + 1])
    return np.where(inner == index, offset, 0.0)


def _search_circles(
    level_image: np.ndarray, circles: np.ndarray, search: _Search
) -> tuple[np.ndarray, np.ndarray]:
    """Integro-differential circle search (as Daugman's for irises): around each circle
    (C x 3, level px of similar size), the circle where the ray-averaged membership falls the
    most. Occluded rays add a constant and do not move the maximum. Returns the circles and
    their falls."""
    n = len(circles)
    r = np.maximum(circles[:, 2], MIN_SEARCH_RADIUS_PX)
    smallest = float(r.min())
    reach = 3.0 * EDGE_HALF_WIDTH_PX / smallest
    step = max(search.radius_step, 0.25 / smallest)
    lo = max(0.25, min(search.radius_range[0], 1.0 - reach))
    hi = max(search.radius_range[1], 1.0 + reach)
    radii_rel = np.arange(lo, hi + step / 2, step)
    offsets = np.arange(-1, 2) * search.grid_step
    off_x, off_y = (grid.ravel() for grid in np.meshgrid(offsets, offsets))
    hypotheses = np.stack(
        [
            circles[:, None, 0] + off_x[None] * r[:, None],
            circles[:, None, 1] + off_y[None] * r[:, None],
            np.repeat(r[:, None], len(off_x), axis=1),
        ],
        axis=2,
    ).reshape(-1, 3)
    profiles = _sample_rays(level_image, hypotheses, radii_rel, SEARCH_RAYS).mean(axis=1)
    half = max(1, round(EDGE_HALF_WIDTH_PX / (step * smallest)))
    falls = profiles[:, : -2 * half] - profiles[:, 2 * half :]
    best_t = falls.argmax(axis=1)
    peak = falls[np.arange(len(falls)), best_t]
    t_rel = radii_rel[0] + (best_t + half + _peak_with_offset(falls, best_t)) * step
    grid = peak.reshape(n, 3, 3)
    best = grid.reshape(n, 9).argmax(axis=1)
    row, col = np.divmod(best, 3)
    sub_x = _peak_with_offset(grid[np.arange(n), row, :], col)
    sub_y = _peak_with_offset(grid[np.arange(n), :, col], row)
    chosen = np.arange(n) * 9 + best
    refined = np.column_stack(
        [
            hypotheses[chosen, 0] + sub_x * search.grid_step * r,
            hypotheses[chosen, 1] + sub_y * search.grid_step * r,
            t_rel[chosen] * r,
        ]
    )
    return refined, peak[chosen]


def _ring_mean(profiles: np.ndarray, ring: tuple[float, float]) -> np.ndarray:
    """Mean of ray profiles sampled at EVIDENCE_RADII over a ring (multiples of r)."""
    inside = (ring[0] <= EVIDENCE_RADII) & (ring[1] >= EVIDENCE_RADII)
    return profiles[..., inside].mean(axis=-1)


def _evidence(level_image: np.ndarray, circles: np.ndarray, min_edge_drop: float) -> _Evidence:
    """Support, fill and contrast of circles (C x 3, level px), see `_Evidence`."""
    profiles = _sample_rays(level_image, circles, EVIDENCE_RADII, EVIDENCE_RAYS)
    near_inner = _ring_mean(profiles, NEAR_INNER)
    crossing = near_inner - _ring_mean(profiles, NEAR_OUTER) >= min_edge_drop
    rim_contrast = np.where(crossing, near_inner - _ring_mean(profiles, OUTER_RING), np.nan)
    contrast = _median_of_finite(rim_contrast)
    return _Evidence(
        support=crossing.mean(axis=1),
        fill=_ring_mean(profiles, INNER_RING).mean(axis=1),
        contrast=contrast,
    )


def _median_of_finite(values: np.ndarray) -> np.ndarray:
    """Median of each row's finite values (0 for a row without any): np.nanmedian's result,
    from one sort (NaNs sort last), without its per-row masked-array path (3 ms a frame)."""
    ordered = np.sort(values, axis=1)
    count = np.isfinite(values).sum(axis=1)
    rows = np.arange(len(values))
    low = ordered[rows, np.maximum(count - 1, 0) // 2]
    high = ordered[rows, count // 2]
    return np.where(count > 0, 0.5 * (low + high), 0.0)


OUTLINE_RADII = np.linspace(0.9, 1.1, 5)
"""Ray samples (multiples of r) searched for the outline's colour edge: the refined circle is
within a few percent of the outline, the rest is the outline's own blur."""


LAB_UNITS_OF_LAB_U8 = np.array([100.0 / 255.0, 1.0, 1.0], dtype=np.float32)
"""Per-channel scale from OpenCV's 8-bit Lab to L*, a* and b* units (the offsets of a* and b*
do not change gradients)."""

OUTLINE_MARGIN_PX = 4.0
"""Margin (px of the sampled level) around a circle's outer samples in the window whose
gradients are computed: the reach of the blur and the 3 x 3 Sobel kernel."""


def _lab_gradients_around(
    lab_u8: np.ndarray, circle: np.ndarray, level: int
) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
    """Sobel gradients (Lab units per px of the level, h x w x 3) of a window around one circle
    (x, y, r full-resolution px), downscaled to the pyramid level where its evidence was taken
    and smoothed like that level, and the circle in the window's level px. Only the candidates'
    windows are differentiated: they cover a small part of the frame."""
    scale = 2.0**level
    height, width = lab_u8.shape[:2]
    reach = OUTLINE_RADII[-1] * circle[2] + OUTLINE_MARGIN_PX * scale
    x0, y0 = (max(0, math.floor(v - reach)) for v in circle[:2])
    x1, y1 = (
        min(width, math.ceil(circle[0] + reach) + 1),
        min(height, math.ceil(circle[1] + reach) + 1),
    )
    window = lab_u8[y0:y1, x0:x1]
    if level > 0:
        size = (max(1, round((x1 - x0) / scale)), max(1, round((y1 - y0) / scale)))
        window = cv2.resize(window, size, interpolation=cv2.INTER_AREA)
    window = window.astype(np.float32) * LAB_UNITS_OF_LAB_U8
    window = cv2.GaussianBlur(window, (0, 0), 1.0)
    gradients = tuple(
        cv2.Sobel(window, cv2.CV_32F, dx, 1 - dx, ksize=3, scale=0.125) for dx in (1, 0)
    )
    local = np.array([[(circle[0] - x0) / scale, (circle[1] - y0) / scale, circle[2] / scale]])
    return gradients, local


RADIAL_COHERENCE = 0.75
"""Smallest fraction of a colour gradient's energy along the ray for the edge to count as
radial: the gradient within 30 deg of the ray (cos^2 30 deg = 0.75), the tolerance of an
outline that is a circle only to within the apple's ellipticity."""

MIN_OUTLINE_STEP = 2.0
"""Smallest colour gradient (Lab units per px of the sampled level) of an outline: a Delta E 5
step (about two just-noticeable differences) blurred over the level's 2.5 px."""


def _gradient_samples(
    level_gradients: tuple[np.ndarray, np.ndarray], circles: np.ndarray
) -> np.ndarray:
    """The level's Lab gradients (x and y, H x W x 3 each) at OUTLINE_RADII on EVIDENCE_RAYS
    rays of each circle (C x 3, level px): C x rays x radii x 3 (Lab) x 2 (x, y)."""
    return np.stack(
        [_sample_rays(grad, circles, OUTLINE_RADII, EVIDENCE_RAYS) for grad in level_gradients],
        axis=-1,
    )


def _radial_edge_support(gradient_samples: np.ndarray) -> np.ndarray:
    """Per circle (its `_gradient_samples`), the fraction of EVIDENCE_RAYS rays whose strongest
    colour edge near r is at least MIN_OUTLINE_STEP and points along the ray
    (RADIAL_COHERENCE). An apple's outline is a step across the ray on its whole visible arc,
    whatever the colours on either side; a circle laid over foliage meets as many edges, but
    pointing every way."""
    gx, gy = gradient_samples[..., 0], gradient_samples[..., 1]
    angles = np.linspace(0.0, 2.0 * np.pi, EVIDENCE_RAYS, endpoint=False)
    cos, sin = np.cos(angles)[None, :, None, None], np.sin(angles)[None, :, None, None]
    radial = ((gx * cos + gy * sin) ** 2).sum(axis=-1)
    tangential = ((gy * cos - gx * sin) ** 2).sum(axis=-1)
    best = radial.argmax(axis=-1)[..., None]
    radial = np.take_along_axis(radial, best, axis=-1)[..., 0]
    tangential = np.take_along_axis(tangential, best, axis=-1)[..., 0]
    coherent = radial >= RADIAL_COHERENCE * np.maximum(radial + tangential, 1e-6)
    return (coherent & (radial >= MIN_OUTLINE_STEP**2)).mean(axis=1)


def _rim_support(level_image: np.ndarray, circles: np.ndarray, min_edge_drop: float) -> np.ndarray:
    """Fraction of rays of unrefined circles (C x 3, level px) whose wide rim rings differ by
    half the outline fall (see PREFILTER_MIN_SUPPORT)."""
    profiles = _sample_rays(level_image, circles, EVIDENCE_RADII, SEARCH_RAYS)
    falls = _ring_mean(profiles, RIM_INNER) - _ring_mean(profiles, RIM_OUTER)
    return (falls >= 1.0 * min_edge_drop).mean(axis=1)


def _by_octave(
    circles: np.ndarray, n_levels: int, level_radius_px: float
) -> Iterator[tuple[np.ndarray, int, float]]:
    """Yield (indices, level, scale) for groups of circles (full-resolution px) of the same
    octave; each group is handled on the level where its radii are near level_radius_px."""
    octaves = _octave(circles[:, 2], level_radius_px)
    for octave in np.unique(octaves):
        level = int(min(n_levels - 1, max(0, octave)))
        yield np.flatnonzero(octaves == octave), level, 2.0**level


def _prefilter(pyramid: list[np.ndarray], circles: np.ndarray, min_edge_drop: float) -> np.ndarray:
    """Mask of the raw Hough circles (full-resolution px) worth refining."""
    keep = np.zeros(len(circles), dtype=bool)
    for index, level, scale in _by_octave(circles, len(pyramid), PREFILTER_RADIUS_PX):
        support = _rim_support(pyramid[level], circles[index] / scale, min_edge_drop)
        keep[index] = support >= PREFILTER_MIN_SUPPORT
    return keep


def _outline_support(lab_u8: np.ndarray, circles: np.ndarray, levels: int) -> np.ndarray:
    """`_radial_edge_support` of refined circles (full-resolution px), each measured on the
    pyramid level (of `levels`) where its evidence was taken (REFINE_RADIUS_PX)."""
    samples = np.empty((len(circles), EVIDENCE_RAYS, len(OUTLINE_RADII), 3, 2), np.float32)
    for index, level, _ in _by_octave(circles, levels, REFINE_RADIUS_PX):
        for i in index:
            gradients, local = _lab_gradients_around(lab_u8, circles[i], level)
            samples[i] = _gradient_samples(gradients, local)[0]
    return _radial_edge_support(samples)


def _refine(
    pyramid: list[np.ndarray], circles: np.ndarray, min_edge_drop: float
) -> tuple[np.ndarray, _Evidence]:
    """Refined circles (full-resolution px) and their evidence, coarse then fine search."""
    refined = np.empty_like(circles)
    support, fill, contrast = (np.zeros(len(circles)) for _ in range(3))
    for index, level, scale in _by_octave(circles, len(pyramid), REFINE_RADIUS_PX):
        image = pyramid[level]
        found = circles[index] / scale
        for search in (COARSE_SEARCH, FINE_SEARCH):
            for _ in range(search.iterations):
                found, falls = _search_circles(image, found, search)
        evidence = _evidence(image, found, min_edge_drop)
        refined[index] = found * scale
        support[index] = np.where(falls > 0, evidence.support, 0.0)
        fill[index], contrast[index] = evidence.fill, evidence.contrast
    return refined, _Evidence(support, fill, contrast)


def _validate_image(image_bgr: np.ndarray) -> None:
    """Raise ValueError unless the image is a non-empty H x W x 3 uint8 array."""
    if not isinstance(image_bgr, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image_bgr).__name__}")
    if image_bgr.dtype != np.uint8:
        raise ValueError(f"image must be uint8 BGR, got dtype {image_bgr.dtype}")
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise ValueError(f"image must be H x W x 3 (BGR), got shape {image_bgr.shape}")
    if image_bgr.shape[0] == 0 or image_bgr.shape[1] == 0:
        raise ValueError(f"image is empty, shape {image_bgr.shape}")


def _scores(evidence: _Evidence, pass_evidence: np.ndarray) -> np.ndarray:
    """Scores in [0, 1], a weighted mean of four numbers in [0, 1]: the visible outline fraction
    (the paper's occlusion limit, so the largest weight), the fruit-coloured fill, the contrast
    across the outline and the fraction of coarse-to-fine passes that found the circle."""
    return (
        0.4 * evidence.support
        + 0.25 * np.clip(evidence.fill, 0.0, 1.0)
        + 0.2 * np.clip(evidence.contrast, 0.0, 1.0)
        + 0.15 * pass_evidence
    )


def _overlap_of_smaller(a: Candidate, b: Candidate) -> float:
    """Fraction of the smaller disc's area that lies inside the other disc."""
    r_small, r_large = sorted((a.r_px, b.r_px))
    d = math.hypot(a.x_px - b.x_px, a.y_px - b.y_px)
    if d >= r_small + r_large:
        return 0.0
    if d <= r_large - r_small:
        return 1.0
    alpha = math.acos((d * d + r_small * r_small - r_large * r_large) / (2 * d * r_small))
    beta = math.acos((d * d + r_large * r_large - r_small * r_small) / (2 * d * r_large))
    lens = r_small * r_small * (alpha - math.sin(2 * alpha) / 2)
    lens += r_large * r_large * (beta - math.sin(2 * beta) / 2)
    return lens / (math.pi * r_small * r_small)


MAX_OVERLAP = 0.6
"""Two apples can overlap in the image, but one whose disc lies mostly inside another's would be
hidden behind it: keep only the better-scored of such a pair."""


def _suppress_overlaps(candidates: list[Candidate]) -> list[Candidate]:
    """Greedy non-maximum suppression, best score first; the result is sorted by score."""
    kept: list[Candidate] = []
    for c in sorted(candidates, key=lambda c: (-c.score, c.x_px, c.y_px, c.r_px)):
        if all(_overlap_of_smaller(c, k) < MAX_OVERLAP for k in kept):
            kept.append(c)
    return kept


RADIUS_SLACK = 1.25
"""Refined radii may leave the configured range by this factor (the range is a prior, and an
apple at its edge refines to either side)."""


def _accepted(
    circles: np.ndarray, evidence: _Evidence, config: DetectorConfig, max_radius_px: float
) -> np.ndarray:
    """Mask of refined circles that look like apples."""
    r = circles[:, 2]
    return (
        (evidence.support >= config.min_boundary_support)
        & (evidence.contrast >= config.min_contrast)
        & (r >= config.min_radius_px / RADIUS_SLACK)
        & (r <= max_radius_px * RADIUS_SLACK)
    )


def _hough_clusters(
    membership: np.ndarray, config: DetectorConfig, max_radius_px: float
) -> list[_Cluster]:
    """The coarse-to-fine Hough passes of every radius band, merged."""
    bands = radius_bands(config.min_radius_px, max_radius_px, config.band_ratio)
    height, width = membership.shape
    images = _band_images(membership, bands, config.hough_radius_px)
    circles = [
        circle
        for band, ((r_lo, r_hi), image) in enumerate(zip(bands, images, strict=True))
        for circle in _hough_band(image, band, r_lo, r_hi, config, (width, height))
    ]
    return _cluster_passes(circles)


@dataclass(frozen=True)
class DetectionStages:
    """What each stage of the search kept (circles as N x 3 arrays of x, y, r in px): tells at
    which stage a missed apple was lost (the real-photograph benchmark's error breakdown)."""

    hough_px: np.ndarray
    """Merged Hough circles of every band and pass."""
    prefiltered_px: np.ndarray
    """The Hough circles worth refining (an outline on enough of the rim)."""
    refined_px: np.ndarray
    """The prefiltered circles after refinement, one per prefiltered circle."""
    accepted: np.ndarray
    """Which refined circles have the evidence of an apple (bool per refined circle)."""
    candidates: list[Candidate]
    """The accepted circles after overlap suppression, best score first: the result."""


_NO_CIRCLES = np.zeros((0, 3))


def _stages_up_to(hough: np.ndarray) -> DetectionStages:
    """The stages of a search that ended before refinement (nothing prefiltered)."""
    return DetectionStages(hough, _NO_CIRCLES, _NO_CIRCLES, np.zeros(0, dtype=bool), [])


def detect_candidates(image_bgr: np.ndarray, config: DetectorConfig) -> list[Candidate]:
    """Possible target apples in the whole image, best score first.

    Raises ValueError for input that is not a non-empty H x W x 3 uint8 array; returns an empty
    list for an image without usable content (see the module docstring).
    """
    return detection_stages(image_bgr, config).candidates


def detection_stages(image_bgr: np.ndarray, config: DetectorConfig) -> DetectionStages:
    """`detect_candidates` with what every stage kept (see `DetectionStages`)."""
    _validate_image(image_bgr)
    image_bgr = np.ascontiguousarray(image_bgr)
    height, width = image_bgr.shape[:2]
    max_radius = min(config.max_radius_px, max(height, width) / 2.0)
    if max_radius < config.min_radius_px:
        return _stages_up_to(_NO_CIRCLES)
    lab_u8 = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2LAB)
    membership = fruit_probability_of_lab_u8(lab_u8)
    clusters = _hough_clusters(membership, config, max_radius)
    if not clusters:
        return _stages_up_to(_NO_CIRCLES)
    circles = np.array([(c.x_px, c.y_px, c.r_px) for c in clusters], dtype=np.float64)
    passes = np.array([len(c.passes) for c in clusters], dtype=np.float64)
    deepest_level = int(_octave(np.array([max_radius]), PREFILTER_RADIUS_PX)[0]) + 1
    pyramid = _pyramid(membership, deepest_level)
    worth = _prefilter(pyramid, circles, config.min_edge_drop)
    if not worth.any():
        return _stages_up_to(circles)
    refined, evidence = _refine(pyramid, circles[worth], config.min_edge_drop)
    pass_evidence = np.minimum(1.0, passes[worth] / len(config.boundary_fractions))
    scores = _scores(evidence, pass_evidence)
    accepted = _accepted(refined, evidence, config, max_radius)
    if config.min_outline_support > 0 and accepted.any():
        outline = _outline_support(lab_u8, refined[accepted], len(pyramid))
        accepted[accepted] = outline >= config.min_outline_support
    candidates = [
        Candidate(float(x), float(y), float(r), float(score))
        for (x, y, r), score in zip(refined[accepted], scores[accepted], strict=True)
    ]
    return DetectionStages(
        circles, circles[worth], refined, accepted, _suppress_overlaps(candidates)
    )


def plain_hough_baseline(
    image_bgr: np.ndarray, min_radius_px: float, max_radius_px: float
) -> list[Candidate]:
    """cv2.HoughCircles on the grey image with textbook parameters (blur 9x9 sigma 2, dp 1,
    Canny 100, accumulator 30) over the same radius range (px), centres at least the smallest
    radius apart: the baseline of the real-image benchmark. Every circle gets score 1 (the
    plain transform gives no confidence). Raises ValueError like `detect_candidates`."""
    _validate_image(image_bgr)
    grey = cv2.GaussianBlur(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY), (9, 9), 2)
    circles = cv2.HoughCircles(
        grey,
        cv2.HOUGH_GRADIENT,
        dp=1,
        minDist=max(1.0, min_radius_px),
        param1=100,
        param2=30,
        minRadius=math.floor(min_radius_px),
        maxRadius=math.ceil(max_radius_px),
    )
    if circles is None:
        return []
    return [Candidate(float(x), float(y), float(r), 1.0) for x, y, r in circles[0]]
