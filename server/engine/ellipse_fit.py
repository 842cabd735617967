"""Robust ellipse fitting to boundary points: RANSAC on 5-point conics, refined by least squares.

The paper fits the target's boundary (its longest chain-code contour) with RANSAC so that points
that do not belong to the apple's outline (defects, holes, a leaf's edge, a specular blob) are
rejected. Hypotheses are exact conics through 5 random points, solved for all hypotheses at once
(batched SVD); points are scored by their Sampson distance (first-order geometric distance, px);
the best hypothesis's inliers are refitted with OpenCV's least-squares ellipse fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from server.engine.features import Ellipse, axis_angle_rad

MIN_POINTS = 6

MIN_OUTLINE_FALL = 0.1
"""Smallest fall of fruit membership across a colour edge for it to be taken as the outline
(`refine_to_colour_edges`): a tenth of the way from background to fruit."""
OUTLINE_FALL_SPAN_PX = 1.5
"""How far (px) on either side of a colour edge the membership fall is measured: beyond the
blur of both maps."""


@dataclass(frozen=True)
class RansacConfig:
    """RANSAC parameters: hypotheses per fit, inlier distance (px), and the sanity gate."""

    iterations: int = 25
    """Hypotheses per batch; batches are drawn until the standard RANSAC bound for the best
    inlier ratio so far is met (``confidence``), at most ``max_iterations``. Small batches let
    the bound stop the search early: along bottom-up's approach the fitted outline's inlier
    ratio is 0.68-0.98 from the 5th to the 95th percentile (median 0.84), which needs 43-3
    five-point samples at 99.9 % (13 at the median; outdoor-wind: 0.70-0.79, 38-19), and every
    batch also draws as many three-point circles; one batch of 100 was drawn every frame
    before."""
    max_iterations: int = 800
    confidence: float = 0.999
    """99.9 % rather than the textbook 99 %: the bound assumes that any all-inlier sample gives
    the right ellipse, which noise and a structured outlier set (a leaf's edge across the
    outline) belie. With half of the points on a line across an ellipse, batches of 25 at
    99 % (150 hypotheses drawn) missed the ellipse in 56 of 200 seeds, batches of 100 at 99 %
    (200 drawn) in 23, batches of 25 at 99.9 % (200 drawn) in 19
    (`test_ransac_finds_an_ellipse_half_lost_in_a_leaf_edge`). Along bottom-up's approach,
    the three timed on the same point sets in one run: median 0.88 ms per fit at 99.9 %,
    0.73 ms at 99 %, 1.23 ms with batches of 100."""
    inlier_threshold_px: float = 1.5
    min_axis_ratio: float = 0.5
    max_radius_factor: float = 1.5
    max_scoring_points: int = 150
    """Hypotheses are scored on an evenly spaced subset of at most about this many points (the
    contour is ordered, so the subset covers the whole outline); inliers use every point."""
    refine_rounds: int = 2
    prior_reach_px: float = 3.0
    """With a prior (the predicted outline), the points within this distance of it (px: the
    prediction's error over one frame of motion) are refitted first, before any random
    hypothesis (`ransac_ellipse`)."""
    prior_shortcut_ratio: float = 0.7
    """If that refit holds at least this share of all points within ``inlier_threshold_px``
    it is the fit, and no hypotheses are drawn: a clean outline near its predicted place,
    most frames while tracking. Below it (a leaf's edge, a neighbour, a jump) RANSAC decides.
    A clean outline's own inlier ratio is well below 1 (contour pixels, shading): along
    bottom-up's approach 0.68-0.99 from the 5th to the 95th percentile, median 0.84, for the
    refit and for RANSAC alike; where the refit holds 70 % its centre is within 0.4 px of
    RANSAC's fit in 95 % of those frames (0.04 px median)."""


@dataclass(frozen=True)
class EllipseFit:
    """A fitted ellipse (px) with the points that support it."""

    ellipse: Ellipse
    inliers: np.ndarray
    inlier_ratio: float


_MINOR_COLUMNS = np.array([[j for j in range(6) if j != i] for i in range(6)])
_COFACTOR_SIGNS = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


def conic_from_points(points: np.ndarray) -> np.ndarray:
    """Conic coefficients (A, B, C, D, E, F), unit norm, through five points (5, 2) or batched
    (K, 5, 2): A x^2 + B x y + C y^2 + D x + E y + F = 0.

    The coefficients are the null vector of the 5 x 6 design matrix, i.e. its signed 5 x 5
    minors (the generalised cross product of its rows): half the cost of a batched SVD. Five
    points on no unique conic (four collinear) give the zero vector, which no test accepts."""
    x, y = points[..., 0], points[..., 1]
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1)
    minors = np.linalg.det(design[..., _MINOR_COLUMNS].swapaxes(-3, -2))
    conics = minors * _COFACTOR_SIGNS
    norm = np.linalg.norm(conics, axis=-1, keepdims=True)
    return conics / np.maximum(norm, 1e-300)


def circle_conics(triples: np.ndarray) -> np.ndarray:
    """Conics (K, 6), unit norm, of the circles through point triples (K, 3, 2).

    An apple's image is nearly a circle, and a circle needs three points where a general
    conic needs five: among outline points diluted by a leaf's edge, an all-inlier triple is far
    more likely to be drawn. Collinear triples give degenerate rows that fail the shape test.
    """
    p1, p2, p3 = triples[:, 0], triples[:, 1], triples[:, 2]
    a = p2 - p1
    b = p3 - p1
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    safe = np.where(np.abs(cross) > 1e-12, cross, 1e-12)
    a2, b2 = (a * a).sum(1), (b * b).sum(1)
    cx = p1[:, 0] + (b[:, 1] * a2 - a[:, 1] * b2) / (2.0 * safe)
    cy = p1[:, 1] + (a[:, 0] * b2 - b[:, 0] * a2) / (2.0 * safe)
    r2 = (p1[:, 0] - cx) ** 2 + (p1[:, 1] - cy) ** 2
    ones = np.ones_like(cx)
    conics = np.column_stack([ones, 0 * ones, ones, -2 * cx, -2 * cy, cx * cx + cy * cy - r2])
    return conics / np.linalg.norm(conics, axis=1, keepdims=True)


def _values_and_gradients(
    conics: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f(p), df/dx and df/dy of conics (K, 6) at points (N, 2), each (K, N). The conic and its
    gradient are linear in the coefficients: one matrix product with the monomials of f,
    df/dx and df/dy side by side (6 x 3N) scores every hypothesis at once."""
    x, y = points[:, 0], points[:, 1]
    ones, zeros = np.ones_like(x), np.zeros_like(x)
    monomials = np.array(
        [
            [x * x, 2 * x, zeros],
            [x * y, y, x],
            [y * y, zeros, 2 * y],
            [x, ones, zeros],
            [y, zeros, ones],
            [ones, zeros, zeros],
        ]
    )
    value, gx, gy = np.moveaxis((conics @ monomials.reshape(6, -1)).reshape(-1, 3, len(x)), 1, 0)
    return value, gx, gy


def sampson_distance(conics: np.ndarray, points: np.ndarray) -> np.ndarray:
    """|f(p)| / |grad f(p)| for conics (K, 6) and points (N, 2): (K, N), in point units."""
    value, gx, gy = _values_and_gradients(conics, points)
    return np.abs(value) / np.maximum(np.hypot(gx, gy), 1e-12)


def within_sampson_distance(conics: np.ndarray, points: np.ndarray, distance: float) -> np.ndarray:
    """Whether each point (N, 2) lies within ``distance`` (point units) of each conic (K, 6) by
    the Sampson distance: (K, N) booleans, compared in squares (no root, no division)."""
    value, gx, gy = _values_and_gradients(conics, points)
    return value * value < distance * distance * (gx * gx + gy * gy)


def ellipse_from_conic(conic: np.ndarray) -> Ellipse | None:
    """The ellipse a conic describes, or None for a hyperbola, parabola or empty conic."""
    A, B, C, D, E, F = conic
    M = np.array([[A, B / 2.0], [B / 2.0, C]])
    if np.linalg.det(M) <= 0.0:
        return None
    centre = np.linalg.solve(M, -0.5 * np.array([D, E]))
    value_at_centre = F + 0.5 * (D * centre[0] + E * centre[1])
    eigenvalues, eigenvectors = np.linalg.eigh(M / -value_at_centre)
    if eigenvalues[0] <= 0.0:
        return None
    semi_axes = 1.0 / np.sqrt(eigenvalues)
    angle = axis_angle_rad(eigenvectors[:, 0])
    return Ellipse(
        float(centre[0]), float(centre[1]), float(semi_axes[0]), float(semi_axes[1]), angle
    )


def ellipse_to_conic(ellipse: Ellipse) -> np.ndarray:
    """Conic coefficients (unit norm) of an ellipse."""
    c, s = np.cos(ellipse.angle_rad), np.sin(ellipse.angle_rad)
    a2, b2 = ellipse.semi_major**2, ellipse.semi_minor**2
    A = c * c / a2 + s * s / b2
    B = 2.0 * c * s * (1.0 / a2 - 1.0 / b2)
    C = s * s / a2 + c * c / b2
    x0, y0 = ellipse.xc, ellipse.yc
    D = -2.0 * A * x0 - B * y0
    E = -B * x0 - 2.0 * C * y0
    F = A * x0 * x0 + B * x0 * y0 + C * y0 * y0 - 1.0
    conic = np.array([A, B, C, D, E, F])
    return conic / np.linalg.norm(conic)


def least_squares_ellipse(points: np.ndarray) -> Ellipse | None:
    """OpenCV's least-squares ellipse through >= 6 points (px), as an :class:`Ellipse`."""
    if len(points) < MIN_POINTS:
        return None
    (xc, yc), (width, height), angle_deg = cv2.fitEllipseDirect(points.astype(np.float32))
    if not (np.isfinite([xc, yc, width, height]).all() and width > 0 and height > 0):
        return None
    angle = np.radians(angle_deg)
    major, minor = width / 2.0, height / 2.0
    if height > width:
        major, minor = minor, major
        angle += np.pi / 2
    angle = axis_angle_rad(np.array([np.cos(angle), np.sin(angle)]))
    return Ellipse(float(xc), float(yc), float(major), float(minor), angle)


def ransac_ellipse(
    points: np.ndarray,
    rng: np.random.Generator,
    config: RansacConfig,
    prior: Ellipse | None = None,
    gate_px: float = np.inf,
) -> EllipseFit | None:
    """The ellipse best supported by ``points`` (N, 2) px, or None.

    With a ``prior`` (the predicted target), hypotheses whose centre lies farther than
    ``gate_px`` from the prior's centre or whose mean radius differs by more than a factor
    ``max_radius_factor``
    are discarded: the fit must describe the tracked apple, not a neighbour whose outline happens
    to be in the same boundary. The prior's own neighbourhood is tried first: when the points
    near the predicted outline refit to an ellipse that passes the same tests and holds
    ``prior_shortcut_ratio`` of all points, that refit is the answer without any hypothesis
    (a tracked apple's outline seldom moves more than ``prior_reach_px`` between frames).
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < MIN_POINTS:
        return None
    if prior is not None:
        near_prior = _refit_near(points, prior, config)
        if (
            near_prior is not None
            and near_prior.inlier_ratio >= config.prior_shortcut_ratio
            and _passes_prior_tests(near_prior, config, prior, gate_px)
        ):
            return near_prior
    origin = points.mean(axis=0)
    scale = max(float(np.abs(points - origin).max()), 1.0)
    unit = (points - origin) / scale
    scoring = unit[:: max(1, len(points) // config.max_scoring_points)]
    best, best_support, drawn = None, 0, 0
    while drawn < _required_iterations(best_support / len(scoring), config):
        samples = rng.integers(0, len(points), size=(config.iterations, 5))
        drawn += config.iterations
        conics = np.concatenate(
            [conic_from_points(unit[samples]), circle_conics(unit[samples[:, :3]])]
        )
        conics = conics[_plausible(conics, config, prior, gate_px, origin, scale)]
        if not len(conics):
            continue
        threshold = config.inlier_threshold_px / scale
        support = within_sampson_distance(conics, scoring, threshold).sum(1)
        if support.max() > best_support:
            best, best_support = conics[int(np.argmax(support))], int(support.max())
    if best is None:
        return None
    inliers = within_sampson_distance(best[None, :], unit, config.inlier_threshold_px / scale)[0]
    return _refine(points, inliers, config)


def _refit_near(points: np.ndarray, prior: Ellipse, config: RansacConfig) -> EllipseFit | None:
    """`_refine` started from the points within ``prior_reach_px`` of the prior outline."""
    near = within_sampson_distance(ellipse_to_conic(prior)[None, :], points, config.prior_reach_px)
    if near[0].sum() < MIN_POINTS:
        return None
    return _refine(points, near[0], config)


def _passes_prior_tests(
    fit: EllipseFit, config: RansacConfig, prior: Ellipse, gate_px: float
) -> bool:
    """Whether a fit passes the shape and prior tests `_plausible` puts hypotheses to."""
    conic = ellipse_to_conic(fit.ellipse)[None, :]
    return bool(_plausible(conic, config, prior, gate_px, np.zeros(2), 1.0)[0])


def _required_iterations(inlier_ratio: float, config: RansacConfig) -> int:
    """Hypotheses needed to draw one all-inlier 5-point sample with probability
    ``config.confidence`` at this inlier ratio, between one batch and ``max_iterations``."""
    all_inliers = inlier_ratio**5
    if all_inliers >= 1.0:
        return config.iterations
    if all_inliers <= 0.0:
        return config.max_iterations
    needed = np.log(1.0 - config.confidence) / np.log(1.0 - all_inliers)
    return int(min(max(needed, config.iterations), config.max_iterations))


def conic_geometry(conics: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Batched shape of conics (K, 6): centres (K, 2), semi-axes major/minor (K,) and whether
    each is a real ellipse (the closed form of :func:`ellipse_from_conic`, vectorised)."""
    A, B, C, D, E, F = (conics[:, i] for i in range(6))
    det = A * C - B * B / 4.0
    safe_det = np.where(np.abs(det) > 1e-15, det, 1e-15)
    cx = (-D * C / 2.0 + E * B / 4.0) / safe_det
    cy = (-E * A / 2.0 + D * B / 4.0) / safe_det
    value_at_centre = F + 0.5 * (D * cx + E * cy)
    safe_value = np.where(np.abs(value_at_centre) > 1e-15, value_at_centre, 1e-15)
    half_trace = (A + C) / 2.0
    spread = np.sqrt(((A - C) / 2.0) ** 2 + B * B / 4.0)
    lam_small = (half_trace - spread) / -safe_value
    lam_large = (half_trace + spread) / -safe_value
    is_ellipse = (det > 0) & (np.minimum(lam_small, lam_large) > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        axis_a = 1.0 / np.sqrt(np.abs(lam_small))
        axis_b = 1.0 / np.sqrt(np.abs(lam_large))
    major, minor = np.maximum(axis_a, axis_b), np.minimum(axis_a, axis_b)
    return np.column_stack([cx, cy]), major, minor, is_ellipse


def _plausible(
    conics: np.ndarray,
    config: RansacConfig,
    prior: Ellipse | None,
    gate_px: float,
    origin: np.ndarray,
    scale: float,
) -> np.ndarray:
    """Which hypotheses are ellipses of a sane shape (and near the prior, if one is given)."""
    centres, major, minor, valid = conic_geometry(conics)
    valid &= minor >= config.min_axis_ratio * major
    if prior is not None:
        centres_px = origin + scale * centres
        radius_px = scale * np.sqrt(major * minor)
        prior_radius = np.sqrt(prior.semi_major * prior.semi_minor)
        ratio = radius_px / prior_radius
        valid &= np.hypot(*(centres_px - (prior.xc, prior.yc)).T) <= gate_px
        limit = config.max_radius_factor
        valid &= (ratio > 1.0 / limit) & (ratio < limit)
    return valid


def _refine(points: np.ndarray, inliers: np.ndarray, config: RansacConfig) -> EllipseFit | None:
    """Least-squares refits on the inliers, re-selecting inliers after each."""
    ellipse = None
    for _ in range(config.refine_rounds):
        candidate = least_squares_ellipse(points[inliers])
        if candidate is None:
            break
        ellipse = candidate
        distances = sampson_distance(ellipse_to_conic(ellipse)[None, :], points)[0]
        inliers = distances < config.inlier_threshold_px
    if ellipse is None or inliers.sum() < MIN_POINTS:
        return None
    return EllipseFit(ellipse, points[inliers], float(inliers.mean()))


def outward_normals(ellipse: Ellipse, points: np.ndarray) -> np.ndarray:
    """Unit outward normals (N, 2) of the ellipse's level set through each point (px)."""
    c, s = np.cos(ellipse.angle_rad), np.sin(ellipse.angle_rad)
    dx, dy = points[:, 0] - ellipse.xc, points[:, 1] - ellipse.yc
    u = (c * dx + s * dy) / ellipse.semi_major**2
    v = (-s * dx + c * dy) / ellipse.semi_minor**2
    normals = np.column_stack([c * u - s * v, s * u + c * v])
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def _normal_samples(
    fit: EllipseFit, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The inliers' outward normals (N, 2) and the image points (x and y, N x T float32 px) at
    the given offsets (T,) along them."""
    normals = outward_normals(fit.ellipse, fit.inliers)
    samples_x, samples_y = (
        (fit.inliers[:, i, None] + offsets[None, :] * normals[:, i, None]).astype(np.float32)
        for i in range(2)
    )
    return normals, samples_x, samples_y


def _sampled(
    image: np.ndarray, x_px: np.ndarray, y_px: np.ndarray, origin_px: tuple[int, int]
) -> np.ndarray:
    """``image`` (covering the frame from origin_px) at image points (float32 arrays, px),
    bilinear."""
    map_x = x_px - np.float32(origin_px[0])
    map_y = y_px - np.float32(origin_px[1])
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _strongest_change(
    changes: np.ndarray, offsets: np.ndarray, step_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``changes`` (N, T - 1: the change between consecutive samples at offsets,
    px), where along the normal the change peaks (px, parabolic sub-sample interpolation) and
    its peak value."""
    return _peak_at(changes, np.argmax(changes, axis=1), offsets, step_px)


def parabolic_offset(left: np.ndarray, mid: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Sub-sample position in [-0.5, 0.5] of the maxima `mid` between their neighbours: the
    vertex of the parabola through the three samples (0 where they are not concave)."""
    curvature = left - 2.0 * mid + right
    concave = curvature < 0
    offset = np.where(concave, 0.5 * (left - right) / np.where(concave, curvature, -1.0), 0.0)
    return np.clip(offset, -0.5, 0.5)


def _peak_at(
    changes: np.ndarray, best: np.ndarray, offsets: np.ndarray, step_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """`_strongest_change` at given sample indices ``best`` (N,) of the rows of ``changes``."""
    rows = np.arange(len(changes))
    left = changes[rows, np.clip(best - 1, 0, changes.shape[1] - 1)]
    right = changes[rows, np.clip(best + 1, 0, changes.shape[1] - 1)]
    peak = changes[rows, best]
    shift = parabolic_offset(left, peak, right)
    return offsets[best] + step_px / 2.0 + shift * step_px, peak


def _climb(values: np.ndarray, start: np.ndarray, steps: int) -> np.ndarray:
    """From the indices ``start`` (N,) into the rows of ``values``, up to ``steps`` moves to
    the larger neighbour while it is larger: the nearest local maximum uphill (not the largest
    value nearby, which may be a neighbouring edge)."""
    rows = np.arange(len(values))
    index = start.copy()
    last = values.shape[1] - 1
    for _ in range(steps):
        here = values[rows, index]
        left = np.maximum(index - 1, 0)
        right = np.minimum(index + 1, last)
        index = np.where(
            values[rows, right] > np.maximum(here, values[rows, left]),
            right,
            np.where(values[rows, left] > here, left, index),
        )
    return index


def refine_to_edges(
    fit: EllipseFit,
    membership: np.ndarray,
    origin_px: tuple[int, int],
    search_px: float = 4.0,
    step_px: float = 0.5,
    min_drop: float = 0.02,
) -> EllipseFit:
    """Move each inlier to the steepest fall of ``membership`` along its outward normal and refit.

    A threshold contour sits where membership crosses the threshold, which on the shaded side of
    an apple (weaker colour) lies inside the true outline; the steepest fall does not depend on
    the level. ``membership`` covers the image from ``origin_px`` (x0, y0); positions are px.
    """
    offsets = np.arange(-search_px, search_px + step_px / 2, step_px)
    normals, samples_x, samples_y = _normal_samples(fit, offsets)
    values = _sampled(membership, samples_x, samples_y, origin_px)
    along, peak = _strongest_change(values[:, :-1] - values[:, 1:], offsets, step_px)
    keep = peak > min_drop
    edges = fit.inliers[keep] + along[keep, None] * normals[keep]
    refined = least_squares_ellipse(edges)
    if refined is None:
        return fit
    return EllipseFit(refined, edges, fit.inlier_ratio)


def refine_to_colour_edges(
    fit: EllipseFit,
    colour: np.ndarray,
    colour_origin_px: tuple[int, int],
    channel_units: np.ndarray,
    membership: np.ndarray,
    membership_origin_px: tuple[int, int],
    search_px: float = 3.0,
    step_px: float = 0.5,
    min_step: float = 2.0,
    min_fall: float = MIN_OUTLINE_FALL,
) -> EllipseFit:
    """Move each inlier to the strongest colour change along its outward normal that is also a
    fall of fruit membership, and refit.

    ``colour`` (H x W x 3, float32, smoothed; it covers the image from colour_origin_px) is a
    Lab image whose channels, times ``channel_units``, are L*, a* and b* up to offsets, so that
    the change between samples is their CIE76 colour difference per px. The membership's
    steepest fall (`refine_to_edges`) weighs only the warm chroma, which changes gradually
    across the pale side of an apple and so puts the outline a little inside the skin; the
    colour difference peaks on the outline itself, whatever the two colours. Each colour
    change is weighed by the fall of ``membership`` (covering the image from
    membership_origin_px) across it, from OUTLINE_FALL_SPAN_PX inside to as far outside: the
    outline parts fruit from what is not fruit, while the edge of a cast shadow or of a sunlit
    crescent on the skin parts fruit from fruit. The best-weighed change picks the edge; the
    point moves to that edge's own colour peak, the nearest maximum of the colour change
    uphill (the weight would pull it towards the membership's fall), if that peak is at least
    ``min_step`` (Lab units per px) with a fall of at least ``min_fall`` there; otherwise it
    stays where it is.
    """
    span = max(1, round(OUTLINE_FALL_SPAN_PX / step_px))
    offsets = np.arange(-search_px, search_px + step_px / 2, step_px)
    reach = np.arange(-span, len(offsets) + span) * step_px + offsets[0]
    normals, samples_x, samples_y = _normal_samples(fit, reach)
    fruit = _sampled(membership, samples_x, samples_y, membership_origin_px)
    values = _sampled(colour, samples_x, samples_y, colour_origin_px)[:, span:-span]
    differences = (values[:, 1:] - values[:, :-1]) * channel_units
    changes = np.sqrt(np.einsum("ijk,ijk->ij", differences, differences)) / step_px
    falls = fruit[:, : -2 * span - 1] - fruit[:, 2 * span + 1 :]
    chosen = np.argmax(changes * np.maximum(falls, 0.0), axis=1)
    chosen = _climb(changes, chosen, 2 * span)
    along, peak = _peak_at(changes, chosen, offsets, step_px)
    outline = (peak >= min_step) & (falls[np.arange(len(falls)), chosen] >= min_fall)
    moved = np.where(outline[:, None], along[:, None] * normals, 0.0)
    edges = fit.inliers + moved
    refined = least_squares_ellipse(edges)
    if refined is None:
        return fit
    return EllipseFit(refined, edges, fit.inlier_ratio)
