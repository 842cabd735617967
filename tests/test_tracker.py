"""The feature tracker on synthetic frames whose apples are known exactly."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from server.engine.camera import CameraIntrinsics
from server.engine.detector import Candidate, DetectorConfig, fruit_probability, lab_planes
from server.engine.ellipse_fit import (
    EllipseFit,
    RansacConfig,
    conic_from_points,
    ellipse_to_conic,
    ransac_ellipse,
    refine_to_colour_edges,
    refine_to_edges,
)
from server.engine.features import Ellipse
from server.engine.tracker import (
    AppleTracker,
    RoiColour,
    SkinColour,
    TrackerConfig,
    TrackerState,
    saturation_of,
)

INTRINSICS = CameraIntrinsics()
RED_BGR = (30, 40, 200)


def leafy_background(seed: int) -> np.ndarray:
    """A 640 x 480 frame of green foliage noise."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, 1.0, (60, 80)).astype(np.float32)
    texture = cv2.resize(noise, (640, 480), interpolation=cv2.INTER_CUBIC)
    image = np.empty((480, 640, 3), np.float32)
    image[..., 0] = 40 + 10 * texture
    image[..., 1] = 110 + 25 * texture
    image[..., 2] = 50 + 10 * texture
    return np.clip(image, 0, 255).astype(np.uint8)


def draw_apple(image: np.ndarray, x: float, y: float, r: float) -> None:
    """A red disc with sub-pixel precision (shift 4)."""
    cv2.circle(image, (round(x * 16), round(y * 16)), round(r * 16), RED_BGR, -1, cv2.LINE_AA, 4)


def make_tracker(**overrides) -> AppleTracker:
    config = TrackerConfig(**overrides)
    return AppleTracker(INTRINSICS, DetectorConfig(15.0, 120.0), 40.0, config)


def test_ransac_rejects_a_notch_and_a_leaf_edge() -> None:
    truth = Ellipse(300.4, 220.7, 60.0, 52.0, 0.4)
    rng = np.random.default_rng(3)
    outline = truth.boundary(400)
    keep = outline[80:]  # 20 % of the outline hidden...
    notch_t = np.linspace(0, 1, 60)[:, None]
    notch = outline[80] + notch_t * (truth.xc - outline[80][0], truth.yc - outline[80][1]) * 0.4
    leaf_edge = np.column_stack([np.linspace(230, 380, 120), np.full(120, 165.0)])
    points = np.concatenate([keep, notch, leaf_edge]) + rng.normal(0, 0.25, (320 + 60 + 120, 2))
    fit = ransac_ellipse(points, rng, RansacConfig())
    assert fit is not None
    assert np.hypot(fit.ellipse.xc - truth.xc, fit.ellipse.yc - truth.yc) < 0.3
    assert fit.ellipse.semi_major == pytest.approx(truth.semi_major, abs=0.3)
    assert fit.ellipse.semi_minor == pytest.approx(truth.semi_minor, abs=0.3)
    assert fit.inlier_ratio == pytest.approx(320 / 500, abs=0.03)


class _CountingRng:
    """A random generator that counts the hypotheses RANSAC draws."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.drawn = 0

    def integers(self, low: int, high: int, size: tuple[int, int]) -> np.ndarray:
        self.drawn += size[0]
        return self.rng.integers(low, high, size=size)


def _outline_and_leaf_edge() -> tuple[Ellipse, np.ndarray, np.ndarray]:
    """An ellipse's outline (400 points, 0.25 px noise) and as many points on a straight leaf
    edge across it."""
    truth = Ellipse(320.2, 240.9, 70.0, 64.0, 0.3)
    noise = np.random.default_rng(5)
    outline = truth.boundary(400) + noise.normal(0, 0.25, (400, 2))
    leaf_edge = np.column_stack([np.linspace(240, 400, 400), 200 + 0.2 * np.arange(400)])
    return truth, outline, leaf_edge


def test_ransac_stops_when_the_standard_bound_is_met() -> None:
    """A clean outline (inlier ratio 1) needs one batch; with half the points a leaf's edge,
    the bound for 5-point samples at the configured confidence (184 at the ratio 0.52 found)
    asks for several."""
    _, outline, leaf_edge = _outline_and_leaf_edge()
    config = RansacConfig()
    clean = _CountingRng(1)
    assert ransac_ellipse(outline, clean, config) is not None
    assert clean.drawn == config.iterations
    mixed = _CountingRng(2)
    assert ransac_ellipse(np.concatenate([outline, leaf_edge]), mixed, config) is not None
    assert 6 * config.iterations <= mixed.drawn <= config.max_iterations


def test_ransac_finds_an_ellipse_half_lost_in_a_leaf_edge() -> None:
    """Over 200 seeds the fit is the drawn ellipse (centre within 0.3 px) at least as often
    as with the earlier batches of 100 hypotheses at 99 % confidence (177 of 200); batches of
    25 at 99 % stopped after 150 hypotheses and found it 144 times."""
    truth, outline, leaf_edge = _outline_and_leaf_edge()
    points = np.concatenate([outline, leaf_edge])
    found = 0
    for seed in range(200):
        fit = ransac_ellipse(points, np.random.default_rng(seed), RansacConfig())
        assert fit is not None
        found += np.hypot(fit.ellipse.xc - truth.xc, fit.ellipse.yc - truth.yc) < 0.3
    assert found >= 177


def test_ransac_refits_near_a_close_prior_without_drawing_hypotheses() -> None:
    """A clean outline 1.5 px from where it was predicted is refitted from the prior's
    neighbourhood: no random hypothesis is drawn and the fit is the drawn ellipse."""
    truth, outline, _ = _outline_and_leaf_edge()
    prior = replace(truth, xc=truth.xc + 1.2, yc=truth.yc - 0.9)
    rng = _CountingRng(3)
    fit = ransac_ellipse(outline, rng, RansacConfig(), prior=prior, gate_px=14.0)
    assert fit is not None and rng.drawn == 0
    assert np.hypot(fit.ellipse.xc - truth.xc, fit.ellipse.yc - truth.yc) < 0.1
    assert fit.ellipse.semi_major == pytest.approx(truth.semi_major, abs=0.1)


def test_ransac_with_a_prior_still_rejects_a_leaf_edge() -> None:
    """With half the points on a leaf's edge the prior's neighbourhood refits to an ellipse
    that holds too few of them: RANSAC draws hypotheses and finds the ellipse, not a
    compromise with the edge, whether the prior is 1 px or 8 px off."""
    truth, outline, leaf_edge = _outline_and_leaf_edge()
    points = np.concatenate([outline, leaf_edge])
    for offset_px in (1.0, 8.0):
        rng = _CountingRng(4)
        prior = replace(truth, xc=truth.xc + offset_px)
        fit = ransac_ellipse(points, rng, RansacConfig(), prior=prior, gate_px=14.0)
        assert fit is not None and rng.drawn > 0
        assert np.hypot(fit.ellipse.xc - truth.xc, fit.ellipse.yc - truth.yc) < 0.3


def test_roi_membership_planes_match_the_float_lab_formulas() -> None:
    """The ROI's fruit membership and skin likeness, made from the 8-bit Lab planes (table
    look-up, one addWeighted pass per chroma), agree with the formulas on float L*, a*, b*
    (the detector's `fruit_probability`, `saturation_of` and a logistic by exp)."""
    rng = np.random.default_rng(8)
    image = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
    colour = RoiColour.of(image, 0, 0, 96, 64)
    assert np.abs(colour.fruit - fruit_probability(image)).max() < 1e-5
    skin = SkinColour(hue_deg=40.0, saturation=0.8)
    lightness, a_star, b_star = (plane.astype(np.float64) for plane in lab_planes(image))
    axis = np.radians(skin.hue_deg)
    along = a_star * np.cos(axis) + b_star * np.sin(axis)
    threshold = 0.35 * skin.saturation
    ramp = (saturation_of(along, lightness) - threshold) / (0.3 * threshold)
    expected = 1.0 / (1.0 + np.exp(-ramp))
    assert np.abs(skin.likeness(colour, 0.35) - expected).max() < 1e-5


def test_conic_through_five_points_of_an_ellipse_is_that_ellipse() -> None:
    """The 5-point conics (batched minors) against the ellipse's own conic from its centre,
    axes and angle (an independent construction), up to sign."""
    truth = Ellipse(12.5, -4.0, 9.0, 5.5, 0.7)
    rng = np.random.default_rng(5)
    outline = truth.boundary(360)
    samples = outline[np.array([rng.choice(360, 5, replace=False) for _ in range(20)])]
    conics = conic_from_points(samples)
    expected = ellipse_to_conic(truth)
    assert np.abs(conics @ expected) == pytest.approx(np.ones(20), abs=1e-9)


def test_ellipse_moments_match_pixel_moments() -> None:
    """Ellipse.moments against cv2.moments of the rasterised ellipse (an independent method)."""
    truth = Ellipse(320.0, 240.0, 120.0, 70.0, 0.6)
    mask = np.zeros((480, 640), np.uint8)
    cv2.ellipse(mask, (320, 240), (120, 70), np.degrees(0.6), 0, 360, 255, -1)
    m = cv2.moments(mask, binaryImage=True)
    n20, n11, n02 = m["mu20"] / m["m00"], m["mu11"] / m["m00"], m["mu02"] / m["m00"]
    assert truth.moments() == pytest.approx([n20, n11, n02], rel=0.02)


def test_tracks_an_apple_with_sub_pixel_centre_error() -> None:
    tracker = make_tracker()
    base = leafy_background(1)
    errors, cycles_at_selection = [], None
    for k in range(12):
        image = base.copy()
        x, y = 330.3 + 2.0 * k, 250.6 - 1.0 * k
        draw_apple(image, x, y, 42.0)
        result = tracker.process(image, k / 30.0)
        if result.tracked:
            cycles_at_selection = cycles_at_selection or result.cycles
            errors.append(np.hypot(result.ellipse_px.xc - x, result.ellipse_px.yc - y))
            n20, n11, n02 = result.features_px[2:]
            assert n20 == pytest.approx(42.0**2 / 4, rel=0.06)
            assert n02 == pytest.approx(42.0**2 / 4, rel=0.06)
            assert abs(n11) < 0.02 * n20
    assert tracker.state is TrackerState.TRACKING
    assert 2 <= cycles_at_selection <= 5
    assert np.median(errors) < 1.0


def test_roi_grows_then_the_tracker_searches_again() -> None:
    tracker = make_tracker()
    base = leafy_background(2)
    with_apple = base.copy()
    draw_apple(with_apple, 320.0, 240.0, 40.0)
    for k in range(6):
        tracker.process(with_apple, k / 30.0)
    assert tracker.state is TrackerState.TRACKING
    radii = []
    k = 6
    while tracker.state is not TrackerState.SEARCHING and k < 40:
        result = tracker.process(base, k / 30.0)
        if result.state is TrackerState.LOST:
            radii.append(result.roi.radius_px)
        k += 1
    assert tracker.state is TrackerState.SEARCHING
    assert "ROI covers the image" in tracker.reason
    assert radii[0] == pytest.approx(1.6 * 40.0, rel=0.05)
    assert np.allclose(np.diff(np.log(radii)), np.log(1.5))
    assert radii[-1] * 1.5 >= np.hypot(640, 480)


def test_after_a_loss_the_grown_target_is_taken_back_and_a_neighbour_is_not() -> None:
    """Lost at radius 40 px, the apple comes back 1.5x larger where it was (the camera kept
    approaching) beside a neighbour of the lost size: the tracker takes the apple back, not the
    neighbour."""
    tracker = make_tracker()
    base = leafy_background(5)
    with_apple = base.copy()
    draw_apple(with_apple, 300.0, 240.0, 40.0)
    k = 0
    for k in range(6):
        tracker.process(with_apple, k / 30.0)
    assert tracker.state is TrackerState.TRACKING
    while tracker.state is not TrackerState.SEARCHING:
        k += 1
        tracker.process(base, k / 30.0)
    grown = base.copy()
    draw_apple(grown, 304.0, 238.0, 60.0)
    draw_apple(grown, 450.0, 240.0, 40.0)
    for _ in range(12):
        k += 1
        result = tracker.process(grown, k / 30.0)
        if result.tracked:
            break
    assert result.tracked, result.reason
    assert np.hypot(result.ellipse_px.xc - 304.0, result.ellipse_px.yc - 238.0) < 1.0
    assert result.ellipse_px.semi_major == pytest.approx(60.0, abs=1.0)


def test_identity_kept_with_two_touching_apples() -> None:
    tracker = make_tracker()
    base = leafy_background(3)
    tracker.select_candidate(Candidate(280.0, 240.0, 40.0, 1.0))
    for k in range(20):
        image = base.copy()
        shift = 3.0 * k
        draw_apple(image, 280.0 + shift, 240.0, 40.0)
        draw_apple(image, 360.0 + shift, 240.0, 40.0)  # touches the target
        result = tracker.process(image, k / 30.0)
        assert result.tracked, result.reason
        assert abs(result.ellipse_px.xc - (280.0 + shift)) < 2.0


def test_five_dof_option_reports_a_circle() -> None:
    tracker = make_tracker(five_dof=True)
    tracker.select_candidate(Candidate(320.0, 240.0, 40.0, 1.0))
    image = leafy_background(4)
    cv2.ellipse(image, (320, 240), (48, 36), 30.0, 0, 360, RED_BGR, -1, cv2.LINE_AA)
    result = tracker.process(image, 0.0)
    n20, n11, n02 = result.features_px[2:]
    assert n11 == 0.0 and n20 == n02 == pytest.approx(48 * 36 / 4, rel=0.05)


@pytest.mark.parametrize(
    ("frame", "reason"),
    [
        (np.zeros((480, 640, 3), np.uint8), "black"),
        (np.full((480, 640, 3), 255, np.uint8), "saturated"),
        (np.zeros((240, 320, 3), np.uint8), "shape"),
        (np.zeros((480, 640, 3), np.float32), "dtype"),
        (None, "not an image"),
    ],
)
def test_bad_frames_give_lost_with_a_reason(frame, reason: str) -> None:
    tracker = make_tracker()
    tracker.select_candidate(Candidate(320.0, 240.0, 40.0, 1.0))
    result = tracker.process(frame, 0.0)
    assert result.state is TrackerState.LOST and reason in result.reason
    assert not result.tracked


def test_nan_intrinsics_are_refused() -> None:
    with pytest.raises(ValueError, match="finite"):
        CameraIntrinsics(fx_px=float("nan"))


def bark_background(seed: int) -> np.ndarray:
    """A 640 x 480 frame of warm-grey bark texture: warm enough in colour to pass the generic
    fruit membership (as real and rendered bark is), with grain noise."""
    rng = np.random.default_rng(seed)
    grain = cv2.resize(
        rng.normal(0.0, 1.0, (120, 40)).astype(np.float32), (640, 480), cv2.INTER_CUBIC
    )
    image = np.empty((480, 640, 3), np.float32)
    for channel, mean in enumerate((100.0, 113.0, 133.0)):
        image[..., channel] = mean + 12.0 * grain + rng.normal(0.0, 4.0, (480, 640))
    return np.clip(image, 0, 255).astype(np.uint8)


def test_an_apple_in_front_of_warm_bark_keeps_its_own_outline() -> None:
    """A yellow apple in front of a trunk (warm-grey bark with grain): once the apple's skin is
    learned the bark no longer merges with it and the fit stays on the drawn disc (the oracle),
    several times closer than without the skin model (fraction 0). The colour-edge stage is
    off: it also pulls a merged outline back (its own tests are below), and this test is about
    the skin model."""
    yellow_bgr = (40, 200, 225)
    x, y, r = 322.4, 236.8, 70.0

    def frame(k: int) -> np.ndarray:
        image = bark_background(4 + k)
        centre = (round(x * 16), round(y * 16))
        cv2.circle(image, centre, round(r * 16), yellow_bgr, -1, cv2.LINE_AA, 4)
        return image

    def centre_errors(fraction: float) -> list[float]:
        tracker = make_tracker(skin_saturation_fraction=fraction, colour_edges=False)
        tracker.restart(x, y, r)
        errors = []
        for k in range(10):
            result = tracker.process(frame(k), k / 30.0)
            if result.tracked:
                e = result.ellipse_px
                errors.append(float(np.hypot(e.xc - x, e.yc - y)))
        return errors

    with_skin, without_skin = centre_errors(0.35), centre_errors(0.0)
    assert len(with_skin) >= 8 and max(with_skin[-5:]) < 0.05
    assert np.median(without_skin) > 3.0 * np.median(with_skin)


def _disc_image(
    centre: tuple[float, float], radius: float, inside: tuple, outside: tuple, size: int = 200
) -> np.ndarray:
    """A float32 image (size x size x channels) of an anti-aliased disc: drawn 8x larger and
    area-averaged down, so that its outline is where the geometry says to well under 0.1 px."""
    scale = 8
    big = np.empty((size * scale, size * scale, len(outside)), np.float32)
    big[:] = outside
    cx, cy = ((c + 0.5) * scale - 0.5 for c in centre)
    cv2.circle(
        big, (round(cx * 16), round(cy * 16)), round(radius * scale * 16), inside, -1, cv2.LINE_8, 4
    )
    small = cv2.resize(big, (size, size), interpolation=cv2.INTER_AREA)
    return small.reshape(size, size, len(outside))


def _fit_on_circle(centre: tuple[float, float], radius: float) -> EllipseFit:
    angles = np.linspace(0.0, 2.0 * np.pi, 360, endpoint=False)
    points = np.column_stack(
        [centre[0] + radius * np.cos(angles), centre[1] + radius * np.sin(angles)]
    )
    return EllipseFit(Ellipse(*centre, radius, radius, 0.0), points, 1.0)


def test_colour_edges_move_the_outline_onto_the_colour_step() -> None:
    """A pale apple's membership falls 2 px inside its outline (the warm chroma fades before
    the skin ends); the colour refinement puts the fit on the drawn disc (the oracle)."""
    centre, radius = (100.3, 99.6), 50.0
    lab = cv2.GaussianBlur(_disc_image(centre, radius, (70, 2, 30), (45, -25, 30)), (5, 5), 1.0)
    membership = _disc_image(centre, radius - 2.0, (1.0,), (0.0,))[..., 0]
    membership = cv2.GaussianBlur(membership, (0, 0), 1.5)
    start = refine_to_edges(_fit_on_circle(centre, radius - 2.0), membership, (0, 0))
    assert start.ellipse.semi_major == pytest.approx(radius - 2.0, abs=0.3)
    units = np.ones(3, np.float32)
    fit = refine_to_colour_edges(start, lab, (0, 0), units, membership, (0, 0))
    e = fit.ellipse
    assert np.hypot(e.xc - centre[0], e.yc - centre[1]) < 0.1
    assert e.semi_major == pytest.approx(radius, abs=0.15)
    assert e.semi_minor == pytest.approx(radius, abs=0.15)


def test_colour_edges_skip_a_shadow_edge_on_the_skin() -> None:
    """A cast shadow's edge 3 px inside the outline is a stronger colour step than the outline
    itself, but the membership falls far less across it (fruit on both sides): the outline
    found is the drawn disc's, not the shadow's."""
    centre, radius = (99.7, 100.2), 50.0
    sunlit = _disc_image(centre, radius, (80, 20, 40), (50, -20, 25))
    shadowed = _disc_image(centre, radius - 3.0, (30, 12, 20), (0, 0, 0))
    ring = _disc_image(centre, radius - 3.0, (0.0,), (1.0,))
    lab = cv2.GaussianBlur(sunlit * ring + shadowed, (5, 5), 1.0)
    membership = cv2.GaussianBlur(_disc_image(centre, radius, (1.0,), (0.0,))[..., 0], (0, 0), 1.5)
    start = _fit_on_circle(centre, radius - 1.5)
    fit = refine_to_colour_edges(start, lab, (0, 0), np.ones(3, np.float32), membership, (0, 0))
    assert fit.ellipse.semi_major == pytest.approx(radius, abs=0.15)
    assert fit.ellipse.semi_minor == pytest.approx(radius, abs=0.15)


def draw_blush_apple(image: np.ndarray, x: float, y: float, r: float) -> None:
    """A yellow apple whose left limb carries a red blush (the outer fifth of its radius)."""
    height, width = image.shape[:2]
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    distance = np.hypot(xx - x, yy - y)
    image[distance <= r] = (30, 150, 190)
    image[(distance <= r) & (distance > 0.8 * r) & (xx < x)] = (30, 40, 170)


def test_a_blush_limb_stays_in_the_outline() -> None:
    """The skin learned from the middle of a bicolour apple is yellow; the red blush on its
    limb is still the apple's outline: the fit rests on nearly all of it and is centred on the
    drawn disc (dropping outline points whose inner side has another hue than the middle's
    left 46 % of the outline and a 1.3 px error)."""
    tracker = make_tracker()
    tracker.select_candidate(Candidate(320.0, 240.0, 60.0, 1.0))
    base = leafy_background(4)
    for k in range(15):
        image = base.copy()
        x = 320.0 + 2.0 * k
        draw_blush_apple(image, x, 240.0, 60.0)
        result = tracker.process(image, k / 30.0)
        assert result.tracked, result.reason
    assert result.visible_fraction >= 0.8
    assert np.hypot(result.ellipse_px.xc - x, result.ellipse_px.yc - 240.0) < 0.5


@pytest.mark.parametrize(
    ("target_bgr", "neighbour_bgr"),
    [((40, 200, 230), (30, 40, 200)), ((30, 40, 200), (40, 200, 230)), ((40, 120, 220), RED_BGR)],
    ids=["yellow-by-red", "red-by-yellow", "orange-by-red"],
)
def test_identity_kept_with_a_touching_apple_of_another_colour(target_bgr, neighbour_bgr) -> None:
    """A neighbour of another colour touches the target and drifts across it: the learned skin
    keeps the neighbour's outline out of the fit, which stays on the drawn target."""
    tracker = make_tracker()
    base = leafy_background(3)
    tracker.select_candidate(Candidate(280.0, 240.0, 40.0, 1.0))
    for k in range(30):
        image = base.copy()
        x = 280.0 + 3.0 * k
        for cx, cy, bgr in ((x, 240.0, target_bgr), (x + 78.0, 240.0 + 0.5 * k, neighbour_bgr)):
            centre = (round(cx * 16), round(cy * 16))
            cv2.circle(image, centre, round(40.0 * 16), bgr, -1, cv2.LINE_AA, 4)
        result = tracker.process(image, k / 30.0)
        assert result.tracked, result.reason
        assert np.hypot(result.ellipse_px.xc - x, result.ellipse_px.yc - 240.0) < 1.0
