"""Apple candidate detector: the paper's adaptive Hough transform (HT) over the whole image.

The paper (section "The Visual Feature Tracker") searches each acquired image for possible target
apples F_i(x_i, y_i, r_i) with a Hough transform whose parameters are varied from coarse to fine,
so that no parameter has to be tuned per image. This module implements that search:

1. A colour channel in which apples stand out: the CIE Lab chroma projected on a warm hue axis
   (red through yellow), see `fruit_channel`. Leaves (green), sky (blue) and grey bark, posts and
   specular highlights (no chroma) all map low; red, yellow and bicolour apples map high, and
   shadows keep the hue, so they lower the contrast but do not invert it.
2. Radius bands: the radius range is split into bands of at most `band_ratio`; each band is
   searched on a copy downscaled so that its smallest radius becomes `hough_radius_px` (coarse
   scale, cheap), with cv2.HoughCircles run at accumulator thresholds that demand a decreasing
   fraction of the circle's boundary (coarse to fine).
3. Duplicates across passes and bands are merged (non-maximum suppression by centre distance and
   radius ratio); how many passes found a circle is kept as evidence.
4. Each survivor is refined and scored at full resolution: the boundary is located on rays cast
   from the centre (the strongest inside-to-outside drop of the channel), a circle is fitted to
   those edge points by RANSAC (occluders and holes produce outliers), and the score combines the
   fraction of the boundary that supports the fit, the colour contrast across it and the pass
   evidence. Candidates whose boundary support or contrast is too low to be an apple are dropped.

Bad input: anything that is not a non-empty H x W x 3 uint8 array raises ValueError (a programming
error in the caller). A well-formed image without usable content (all black, saturated, uniform,
or smaller than the smallest apple) is a legitimate frame without apples and gives an empty list.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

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
    arbitrary photograph, from the image size (`for_image`).
    """

    min_radius_px: float
    max_radius_px: float
    band_ratio: float = 2.0
    """Largest max/min radius ratio searched by one Hough band."""
    hough_radius_px: float = 12.0
    """Each band is downscaled so that its smallest radius becomes this (px): the speed knob of
    the coarse passes (smaller is faster and coarser; the refinement restores full precision)."""
    boundary_fractions: tuple[float, ...] = (0.6, 0.4, 0.25)
    """Accumulator thresholds of the passes, coarse to fine, as a fraction of the votes a
    complete, ideal circle at the band's smallest radius collects (about pi r)."""
    min_edge_drop: float = 0.25
    """Smallest fall of fruit membership across the boundary on one ray for it to count as an
    apple outline there."""
    min_boundary_support: float = 0.3
    """Smallest fraction of rays whose outline lies on the fitted circle."""
    min_fill: float = 0.4
    """Smallest fraction of the disc that must be fruit-coloured: the paper's tracker loses
    apples more than half occluded."""
    max_candidates: int = 64
    """Upper bound on Hough circles kept per pass (bounds the run time on cluttered images)."""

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


def warm_chroma(image_bgr: np.ndarray) -> np.ndarray:
    """Lab a* and b* projected on the `WARM_HUE_AXIS_DEG` axis (Lab units, float32)."""
    lab = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2LAB)
    a_star = lab[..., 1].astype(np.float32) - 128.0
    b_star = lab[..., 2].astype(np.float32) - 128.0
    axis = math.radians(WARM_HUE_AXIS_DEG)
    return a_star * math.cos(axis) + b_star * math.sin(axis)


def fruit_probability(image_bgr: np.ndarray) -> np.ndarray:
    """Soft apple-colour membership in [0, 1] (float32): a logistic ramp of the warm chroma
    centred at `FRUIT_CHROMA_LAB`, `FRUIT_CHROMA_SOFTNESS_LAB` wide.

    Working on membership instead of raw chroma makes an apple a uniform blob: the desaturated
    sunlit side and the saturated shaded side of the skin both saturate near 1, so the only
    strong edges left are the apple's outline against leaves, sky and bark.
    """
    ramp = (warm_chroma(image_bgr) - FRUIT_CHROMA_LAB) / FRUIT_CHROMA_SOFTNESS_LAB
    return 1.0 / (1.0 + np.exp(-ramp))


@dataclass(frozen=True)
class _HoughCircle:
    """A circle from one Hough pass, in full-resolution px, with the pass that found it."""

    x_px: float
    y_px: float
    r_px: float
    band: int
    pass_index: int


@dataclass
class _Cluster:
    """Hough circles from several passes that describe the same apple."""

    x_px: float
    y_px: float
    r_px: float
    passes: set[tuple[int, int]]


def radius_bands(min_radius_px: float, max_radius_px: float, band_ratio: float) -> list[tuple]:
    """Split [min, max] (px) geometrically into bands whose max/min ratio is at most band_ratio."""
    n_bands = max(1, math.ceil(math.log(max_radius_px / min_radius_px) / math.log(band_ratio)))
    ratio = (max_radius_px / min_radius_px) ** (1.0 / n_bands)
    return [(min_radius_px * ratio**i, min_radius_px * ratio ** (i + 1)) for i in range(n_bands)]


CANNY_HIGH = 150.0
"""Canny high threshold on the 8-bit membership map (255 = fruit): a fall of membership of
about 0.25 spread over the few pixels of a blurred outline."""


def _hough_band(
    membership: np.ndarray, band: int, r_lo_px: float, r_hi_px: float, config: DetectorConfig
) -> list[_HoughCircle]:
    """All passes of one radius band on a copy downscaled to the band's coarse scale.

    A 3 x 3 opening removes the thin colour fringes JPEG and lens aberration leave along
    high-contrast leaf and wire edges; apples at this scale are at least 24 px across.
    """
    scale = min(1.0, config.hough_radius_px / r_lo_px)
    height, width = membership.shape
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    small = cv2.resize(membership, size, interpolation=cv2.INTER_AREA)
    small = cv2.morphologyEx(
        small, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    )
    small = cv2.GaussianBlur((small * 255.0).astype(np.uint8), (0, 0), 1.0)
    r_lo, r_hi = r_lo_px * scale, r_hi_px * scale
    sx, sy = width / size[0], height / size[1]
    found: list[_HoughCircle] = []
    for pass_index, fraction in enumerate(config.boundary_fractions):
        circles = cv2.HoughCircles(
            small,
            cv2.HOUGH_GRADIENT,
            dp=1,
            minDist=r_lo,
            param1=CANNY_HIGH,
            param2=max(4.0, fraction * math.pi * r_lo),
            minRadius=math.floor(r_lo),
            maxRadius=math.ceil(r_hi),
        )
        if circles is None:
            continue
        for x, y, r in circles[0, : config.max_candidates]:
            found.append(_HoughCircle(x * sx, y * sy, r * (sx + sy) / 2, band, pass_index))
    return found


def _same_apple(x1, y1, r1, x2, y2, r2) -> bool:
    """Two circles are one apple when the centres are within half the smaller radius and the
    radii differ by less than the matching tolerance of a detection."""
    small, large = min(r1, r2), max(r1, r2)
    return math.hypot(x1 - x2, y1 - y2) < 0.5 * small and large < 1.4 * small


def _cluster_passes(circles: list[_HoughCircle]) -> list[_Cluster]:
    """Merge duplicate Hough circles; the strictest pass's circle represents its cluster."""
    clusters: list[_Cluster] = []
    for c in sorted(circles, key=lambda c: c.pass_index):
        for cluster in clusters:
            if _same_apple(c.x_px, c.y_px, c.r_px, cluster.x_px, cluster.y_px, cluster.r_px):
                cluster.passes.add((c.band, c.pass_index))
                break
        else:
            clusters.append(_Cluster(c.x_px, c.y_px, c.r_px, {(c.band, c.pass_index)}))
    return clusters


N_RAYS = 64
"""Rays cast from a candidate's centre: angular resolution of the outline evidence."""

REFINE_RADIUS_PX = 24.0
"""Refinement samples the pyramid level where the candidate radius is 24-48 px: enough pixels
for sub-pixel circles, and the pyramid's smoothing matches the sampling step."""

COARSE_SEARCH = (0.08, (0.55, 1.6), 0.025)
"""First refinement stage: centre grid step, radius range and radius step (multiples of the
Hough radius). The 5 x 5 grid covers the Hough centre error (about one coarse pixel, under
0.1 r) and the radius range the width of a band."""

FINE_SEARCH = (0.025, (0.85, 1.15), 0.01)
"""Second stage around the first stage's best circle (multiples of its radius)."""

EDGE_HALF_WIDTH_PX = 1.5
"""Half the span (px at the sampled level) over which the fall across the outline is taken:
the blur of a sharp outline after the pyramid's smoothing."""

INNER_RING = (0.55, 0.9)
OUTER_RING = (1.1, 1.45)
NEAR_INNER, NEAR_OUTER = (0.85, 0.95), (1.05, 1.15)
"""Radial extents (multiples of r) of the rings compared across the outline: the wide rings
measure fill and contrast, the narrow ones whether a ray crosses an outline at r."""


@dataclass(frozen=True)
class _Fit:
    """A refined circle (full-resolution px) with the evidence that it outlines an apple."""

    x_px: float
    y_px: float
    r_px: float
    support: float
    """Fraction of rays that cross a fruit-to-background outline at r."""
    fill: float
    """Mean membership of the inner ring."""
    contrast: float
    """Median over rays of inner minus outer ring membership."""


def _pyramid(membership: np.ndarray, levels: int) -> list[np.ndarray]:
    """Gaussian pyramid of the membership map; level k samples full-resolution px 2^k i."""
    pyramid = [cv2.GaussianBlur(membership, (0, 0), 1.0)]
    for _ in range(levels):
        if min(pyramid[-1].shape) < 8:
            break
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    return pyramid


def _level_for(r_px: float, n_levels: int) -> int:
    return min(n_levels - 1, max(0, math.floor(math.log2(max(r_px, 1.0) / REFINE_RADIUS_PX))))


def _ray_angles() -> np.ndarray:
    return np.linspace(0.0, 2.0 * np.pi, N_RAYS, endpoint=False)


def _sample_rays(level_image: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Membership along N_RAYS rays from each centre (C x 2, level px) at the radii (T, level
    px): an array C x N_RAYS x T."""
    angles = _ray_angles()
    dx = np.cos(angles)[:, None] * radii[None, :]
    dy = np.sin(angles)[:, None] * radii[None, :]
    map_x = (centres[:, 0, None, None] + dx[None]).astype(np.float32)
    map_y = (centres[:, 1, None, None] + dy[None]).astype(np.float32)
    n, t = len(centres) * N_RAYS, len(radii)
    samples = cv2.remap(
        level_image,
        map_x.reshape(n, t),
        map_y.reshape(n, t),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return samples.reshape(len(centres), N_RAYS, t)


def _parabolic_peak(values: np.ndarray, index: int) -> float:
    """Sub-sample offset in [-0.5, 0.5] of the maximum at `index` of a 1-D array."""
    if index <= 0 or index >= len(values) - 1:
        return 0.0
    left, mid, right = values[index - 1], values[index], values[index + 1]
    curvature = left - 2.0 * mid + right
    return float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5)) if curvature < 0 else 0.0


def _best_circle(
    level_image: np.ndarray, x: float, y: float, r: float, search: tuple
) -> tuple[float, float, float, float]:
    """Integro-differential circle search (as Daugman's for irises) on a grid of centres around
    (x, y): the circle where the ray-averaged membership falls the most. Occluded rays add a
    constant and do not move the maximum. Returns x, y, r (level px) and the fall."""
    grid_step, (t_lo, t_hi), t_step = search
    offsets = np.arange(-2, 3) * grid_step * r
    gx, gy = np.meshgrid(x + offsets, y + offsets)
    centres = np.column_stack([gx.ravel(), gy.ravel()])
    radii = np.arange(t_lo, t_hi + t_step / 2, t_step) * r
    mean_profiles = _sample_rays(level_image, centres, radii).mean(axis=1)
    half = max(1, round(EDGE_HALF_WIDTH_PX / (t_step * r)))
    falls = mean_profiles[:, : -2 * half] - mean_profiles[:, 2 * half :]
    best_radius = falls.argmax(axis=1)
    peak = falls[np.arange(len(falls)), best_radius]
    best = int(peak.argmax())
    row, col = divmod(best, 5)
    grid = peak.reshape(5, 5)
    sub_x = _parabolic_peak(grid[row], col)
    sub_y = _parabolic_peak(grid[:, col], row)
    sub_r = _parabolic_peak(falls[best], int(best_radius[best]))
    return (
        float(gx.ravel()[best] + sub_x * grid_step * r),
        float(gy.ravel()[best] + sub_y * grid_step * r),
        float(radii[0] + (best_radius[best] + half + sub_r) * t_step * r),
        float(peak[best]),
    )


def _ring_mean(profiles: np.ndarray, radii_rel: np.ndarray, ring: tuple) -> np.ndarray:
    inside = (radii_rel >= ring[0]) & (radii_rel <= ring[1])
    return profiles[..., inside].mean(axis=-1)


def _evidence(
    level_image: np.ndarray, x: float, y: float, r: float, min_edge_drop: float
) -> tuple[float, float, float]:
    """Support, fill and contrast of the circle (level px), see `_Fit`."""
    radii_rel = np.linspace(0.5, 1.5, 41)
    profiles = _sample_rays(level_image, np.array([[x, y]]), radii_rel * r)[0]
    falls = _ring_mean(profiles, radii_rel, NEAR_INNER) - _ring_mean(
        profiles, radii_rel, NEAR_OUTER
    )
    inner = _ring_mean(profiles, radii_rel, INNER_RING)
    outer = _ring_mean(profiles, radii_rel, OUTER_RING)
    support = float((falls >= min_edge_drop).mean())
    return support, float(inner.mean()), float(np.median(inner - outer))


def _boundary_fit(
    pyramid: list[np.ndarray], x: float, y: float, r: float, config: DetectorConfig
) -> _Fit | None:
    """Refine a Hough circle (full-resolution px) in two stages on a suitable pyramid level,
    then measure its evidence. None when the refined circle has no outline at all."""
    level = _level_for(r, len(pyramid))
    scale = 2.0**level
    image = pyramid[level]
    xl, yl, rl = x / scale, y / scale, r / scale
    xl, yl, rl, _ = _best_circle(image, xl, yl, rl, COARSE_SEARCH)
    xl, yl, rl, fall = _best_circle(image, xl, yl, rl, FINE_SEARCH)
    if fall <= 0 or rl <= 0:
        return None
    support, fill, contrast = _evidence(image, xl, yl, rl, config.min_edge_drop)
    return _Fit(xl * scale, yl * scale, rl * scale, support, fill, contrast)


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


def _score(fit: _Fit, pass_evidence: float) -> float:
    """Score in [0, 1]: the visible outline fraction, the fruit-coloured fill and the contrast
    across the outline, and how many coarse-to-fine passes found the circle."""
    return float(
        0.4 * fit.support + 0.25 * fit.fill + 0.2 * max(fit.contrast, 0.0) + 0.15 * pass_evidence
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
    kept: list[Candidate] = []
    for c in sorted(candidates, key=lambda c: -c.score):
        if all(_overlap_of_smaller(c, k) < MAX_OVERLAP for k in kept):
            kept.append(c)
    return kept


def _accepted(fit: _Fit | None, config: DetectorConfig, max_radius_px: float) -> bool:
    if fit is None or fit.support < config.min_boundary_support or fit.fill < config.min_fill:
        return False
    return config.min_radius_px * 0.8 <= fit.r_px <= max_radius_px * 1.25


def _hough_clusters(
    membership: np.ndarray, config: DetectorConfig, max_radius_px: float
) -> list[_Cluster]:
    bands = radius_bands(config.min_radius_px, max_radius_px, config.band_ratio)
    circles = [
        circle
        for band, (r_lo, r_hi) in enumerate(bands)
        for circle in _hough_band(membership, band, r_lo, r_hi, config)
    ]
    return _cluster_passes(circles)


def detect_candidates(image_bgr: np.ndarray, config: DetectorConfig) -> list[Candidate]:
    """Possible target apples in the whole image, best score first.

    Raises ValueError for input that is not a non-empty H x W x 3 uint8 array; returns an empty
    list for an image without usable content (see the module docstring).
    """
    _validate_image(image_bgr)
    image_bgr = np.ascontiguousarray(image_bgr)
    height, width = image_bgr.shape[:2]
    max_radius = min(config.max_radius_px, max(height, width) / 2.0)
    if max_radius < config.min_radius_px:
        return []
    membership = fruit_probability(image_bgr)
    pyramid = _pyramid(membership, _level_for(max_radius * COARSE_SEARCH[1][1], 32) + 1)
    candidates = []
    for cluster in _hough_clusters(membership, config, max_radius):
        fit = _boundary_fit(pyramid, cluster.x_px, cluster.y_px, cluster.r_px, config)
        if _accepted(fit, config, max_radius):
            evidence = min(1.0, len(cluster.passes) / len(config.boundary_fractions))
            candidates.append(Candidate(fit.x_px, fit.y_px, fit.r_px, _score(fit, evidence)))
    return _suppress_overlaps(candidates)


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
