"""Apple candidate detector on synthetic orchard images drawn with known circles (the oracle)."""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np
import pytest

from server.engine.camera import CameraIntrinsics
from server.engine.detector import (
    Candidate,
    DetectorConfig,
    _band_images,
    _cluster_passes,
    _hough_band,
    _HoughCircle,
    _outline_support,
    detect_candidates,
    detection_stages,
    lab_planes_of_u8,
    plain_hough_baseline,
    projected_radius_range_px,
    radius_bands,
)
from server.engine.features import sphere_image_ellipse_px

RED_BGR = (40.0, 35.0, 190.0)
YELLOW_BGR = (40.0, 200.0, 230.0)
LEAF_BGR = (45.0, 150.0, 75.0)
CONFIG = DetectorConfig(min_radius_px=20.0, max_radius_px=90.0)


def leafy_background(height: int, width: int, seed: int) -> np.ndarray:
    """Dark foliage covered with overlapping leaves of many greens, a few sky gaps, two thin
    brown twigs and sensor noise."""
    rng = np.random.default_rng(seed)
    image = np.empty((height, width, 3), np.float32)
    image[:] = (25.0, 70.0, 35.0)
    for _ in range(4):
        centre = (int(rng.uniform(0, width)), int(rng.uniform(0, height)))
        axes = (int(rng.uniform(15, 40)), int(rng.uniform(10, 25)))
        cv2.ellipse(image, centre, axes, rng.uniform(0, 180), 0, 360, (235, 215, 195), -1)
    for _ in range(height * width // 900):
        centre = (int(rng.uniform(0, width)), int(rng.uniform(0, height)))
        axes = (int(rng.uniform(10, 45)), int(rng.uniform(4, 16)))
        green = rng.uniform(60.0, 210.0)
        colour = (green * rng.uniform(0.15, 0.5), green, green * rng.uniform(0.3, 0.75))
        cv2.ellipse(image, centre, axes, rng.uniform(0, 180), 0, 360, colour, -1, cv2.LINE_AA)
    for _ in range(2):
        start = (int(rng.uniform(0, width)), 0)
        end = (int(rng.uniform(0, width)), height)
        cv2.line(image, start, end, (55, 75, 95), 4, cv2.LINE_AA)
    image += rng.normal(0.0, 5.0, image.shape).astype(np.float32)
    return np.clip(image, 0, 255).astype(np.uint8)


def draw_apple(
    image: np.ndarray,
    x_px: float,
    y_px: float,
    r_px: float,
    skin_bgr: tuple[float, float, float] | np.ndarray,
) -> None:
    """Paint a shaded sphere in place: an anti-aliased disc of exactly r_px, Lambertian shading
    lit from the upper left (dark limb), and a specular highlight."""
    height, width = image.shape[:2]
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    nx, ny = (xx - x_px) / r_px, (yy - y_px) / r_px
    distance = np.hypot(nx, ny)
    coverage = np.clip(r_px + 0.5 - distance * r_px, 0.0, 1.0)[..., None]
    nz = np.sqrt(np.clip(1.0 - distance**2, 0.0, 1.0))
    light = np.array([-0.45, -0.55, 0.7]) / np.linalg.norm([-0.45, -0.55, 0.7])
    lambert = np.clip(nx * light[0] + ny * light[1] + nz * light[2], 0.0, 1.0)
    skin = np.broadcast_to(np.asarray(skin_bgr, np.float32), image.shape)
    colour = skin * (0.3 + 0.7 * lambert)[..., None]
    spot = np.exp(-((nx + 0.35) ** 2 + (ny + 0.4) ** 2) / (2 * 0.1**2))[..., None]
    colour = colour * (1.0 - 0.85 * spot) + 250.0 * 0.85 * spot
    image[:] = np.clip(image * (1.0 - coverage) + colour * coverage, 0, 255).astype(np.uint8)


def bicolour_skin(height: int, width: int, x_px: float, y_px: float) -> np.ndarray:
    """Red blush on the upper half of the apple fading into yellow ground colour below."""
    yy = np.mgrid[0:height, 0:width][0].astype(np.float32)
    blend = np.clip((yy - y_px) / 40.0 + 0.5, 0.0, 1.0)[..., None]
    return np.asarray(RED_BGR, np.float32) * (1 - blend) + np.asarray(YELLOW_BGR) * blend


def occlude(image: np.ndarray, polygon_px: list[tuple[int, int]]) -> None:
    """Paint a leaf (green polygon) in front of whatever is there."""
    cv2.fillPoly(image, [np.array(polygon_px, np.int32)], LEAF_BGR, cv2.LINE_AA)


def nearest(candidates: list[Candidate], x_px: float, y_px: float) -> Candidate:
    assert candidates, "no candidate at all"
    return min(candidates, key=lambda c: math.hypot(c.x_px - x_px, c.y_px - y_px))


def assert_found(candidates: list[Candidate], x_px: float, y_px: float, r_px: float) -> Candidate:
    """The candidate nearest the drawn circle lies within 2 px and 10 % of its radius."""
    found = nearest(candidates, x_px, y_px)
    assert math.hypot(found.x_px - x_px, found.y_px - y_px) < 2.0, (found, (x_px, y_px, r_px))
    assert abs(found.r_px - r_px) < 0.1 * r_px, (found, r_px)
    return found


def is_near_any(candidate: Candidate, circles: list[tuple[float, float, float]]) -> bool:
    return any(math.hypot(candidate.x_px - x, candidate.y_px - y) < r for x, y, r in circles)


@pytest.fixture(scope="module")
def orchard_scene() -> tuple[np.ndarray, list[tuple[float, float, float]]]:
    """640 x 480 frame with a red, a yellow and a bicolour apple, one partly behind a leaf."""
    image = leafy_background(480, 640, seed=1)
    apples = [(170.4, 150.7, 52.0), (455.2, 300.3, 38.5), (250.0, 360.0, 45.0)]
    draw_apple(image, *apples[0], RED_BGR)
    draw_apple(image, *apples[1], YELLOW_BGR)
    draw_apple(image, *apples[2], bicolour_skin(480, 640, 250.0, 360.0))
    occlude(image, [(425, 285), (470, 262), (482, 280), (440, 302)])
    return image, apples


def test_finds_red_yellow_and_bicolour_apples_without_false_positives(orchard_scene) -> None:
    image, apples = orchard_scene
    candidates = detect_candidates(image, CONFIG)
    for apple in apples:
        assert_found(candidates, *apple)
    assert all(is_near_any(c, apples) for c in candidates), candidates


def test_pure_leafy_background_gives_no_candidate() -> None:
    for seed in (2, 3, 4):
        assert detect_candidates(leafy_background(480, 640, seed), CONFIG) == []


def test_full_apple_outscores_a_heavily_occluded_one() -> None:
    """A leaf edge 10 px right of the centre hides 44 % of the second apple's outline: it is
    still located, but ranked below the fully visible apple."""
    image = leafy_background(480, 640, seed=5)
    full, hidden = (180.0, 240.0, 50.0), (460.0, 240.0, 50.0)
    draw_apple(image, *full, RED_BGR)
    draw_apple(image, *hidden, RED_BGR)
    occlude(image, [(470, 170), (560, 170), (560, 320), (472, 320)])
    candidates = detect_candidates(image, CONFIG)
    full_found = assert_found(candidates, *full)
    hidden_found = assert_found(candidates, *hidden)
    assert full_found.score > hidden_found.score
    assert candidates[0] == full_found


def test_candidates_are_sorted_scored_in_unit_interval_and_deterministic(orchard_scene) -> None:
    image, _ = orchard_scene
    first = detect_candidates(image, CONFIG)
    assert first == detect_candidates(image.copy(), CONFIG)
    assert [c.score for c in first] == sorted((c.score for c in first), reverse=True)
    assert all(0.0 <= c.score <= 1.0 for c in first)


def test_non_contiguous_view_gives_the_same_result(orchard_scene) -> None:
    image, _ = orchard_scene
    padded = np.zeros((480, 640, 4), np.uint8)
    padded[..., :3] = image
    assert detect_candidates(padded[..., :3], CONFIG) == detect_candidates(image, CONFIG)


@pytest.mark.parametrize("shape", [(97, 131), (1200, 1600)])
def test_any_image_size_with_the_default_radius_range(shape: tuple[int, int]) -> None:
    height, width = shape
    r_px = min(shape) / 10.0
    x_px, y_px = width * 0.43, height * 0.57
    image = leafy_background(height, width, seed=6)
    draw_apple(image, x_px, y_px, r_px, RED_BGR)
    candidates = detect_candidates(image, DetectorConfig.for_image(width, height))
    assert_found(candidates, x_px, y_px, r_px)


def test_apple_near_the_image_border_is_found() -> None:
    image = leafy_background(480, 640, seed=7)
    draw_apple(image, 60.0, 420.0, 45.0, RED_BGR)
    assert_found(detect_candidates(image, CONFIG), 60.0, 420.0, 45.0)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((48, 64, 3), np.float32),
        np.zeros((48, 64), np.uint8),
        np.zeros((48, 64, 4), np.uint8),
        np.zeros((0, 64, 3), np.uint8),
        np.zeros((48, 0, 3), np.uint8),
        [[[0, 0, 0]]],
    ],
    ids=["float32", "grey", "bgra", "no-rows", "no-columns", "list"],
)
def test_malformed_input_raises_value_error(bad) -> None:
    with pytest.raises(ValueError, match="image"):
        detect_candidates(bad, CONFIG)
    with pytest.raises(ValueError, match="image"):
        plain_hough_baseline(bad, 20.0, 90.0)


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((480, 640, 3), np.uint8),
        np.full((480, 640, 3), 255, np.uint8),
        np.full((480, 640, 3), (40, 35, 190), np.uint8),
        np.zeros((8, 8, 3), np.uint8),
    ],
    ids=["black", "saturated", "uniform-red", "smaller-than-an-apple"],
)
def test_image_without_usable_content_gives_no_candidate(image: np.ndarray) -> None:
    assert detect_candidates(image, CONFIG) == []


def test_config_rejects_inconsistent_parameters() -> None:
    with pytest.raises(ValueError, match="max_radius_px"):
        DetectorConfig(min_radius_px=50.0, max_radius_px=40.0)
    with pytest.raises(ValueError, match="min_radius_px"):
        DetectorConfig(min_radius_px=1.0, max_radius_px=40.0)
    with pytest.raises(ValueError, match="boundary_fractions"):
        DetectorConfig(min_radius_px=10.0, max_radius_px=40.0, boundary_fractions=())
    with pytest.raises(ValueError, match="min_distance_m"):
        projected_radius_range_px(570.0, 0.03, 1.0, apple_radius_m=0.04)


def test_radius_range_matches_the_projected_sphere() -> None:
    camera = CameraIntrinsics()
    near_m, far_m, apple_m, tolerance = 0.2, 1.0, 0.038, 0.2
    config = DetectorConfig.for_camera(camera.fx_px, near_m, far_m, apple_m, tolerance)
    largest = sphere_image_ellipse_px(np.array([0, 0, near_m]), apple_m * 1.2, camera)
    smallest = sphere_image_ellipse_px(np.array([0, 0, far_m]), apple_m * 0.8, camera)
    assert config.max_radius_px == pytest.approx(largest.semi_major, rel=1e-9)
    assert config.min_radius_px == pytest.approx(smallest.semi_major, rel=1e-9)


def test_default_range_scales_with_the_image() -> None:
    config = DetectorConfig.for_image(1024, 768)
    assert config.min_radius_px == pytest.approx(768 / 50)
    assert config.max_radius_px == pytest.approx(768 / 6)


def test_plain_hough_baseline_finds_a_clean_disc_with_unit_scores() -> None:
    image = np.full((240, 320, 3), 40, np.uint8)
    cv2.circle(image, (160, 120), 50, (200, 200, 200), -1, cv2.LINE_AA)
    circles = plain_hough_baseline(image, 20.0, 80.0)
    assert circles and all(c.score == 1.0 for c in circles)
    best = nearest(circles, 160.0, 120.0)
    assert math.hypot(best.x_px - 160.0, best.y_px - 120.0) < 3.0
    assert abs(best.r_px - 50.0) < 5.0


def hidden_outline_fraction(
    x_px: float, y_px: float, r_px: float, polygon_px: list[tuple[int, int]]
) -> float:
    """Fraction of the circle's outline (sampled every degree) that lies inside the polygon."""
    contour = np.array(polygon_px, np.float32)
    angles = np.radians(np.arange(360))
    points = zip(x_px + r_px * np.cos(angles), y_px + r_px * np.sin(angles), strict=True)
    return float(np.mean([cv2.pointPolygonTest(contour, p, False) >= 0 for p in points]))


@pytest.mark.parametrize(
    "leaf_px",
    [
        [(255, 205), (330, 150), (395, 200), (350, 262), (300, 268)],
        [(285, 200), (345, 195), (390, 240), (362, 292), (305, 280)],
    ],
    ids=["leaf-over-the-top", "leaf-over-the-middle-and-right"],
)
def test_apple_behind_a_leaf_is_found_with_its_whole_circle(leaf_px) -> None:
    """A leaf hides the middle of the apple and 30-50 % of its outline; the circle of the
    whole apple, not of its visible part, is found."""
    apple = (320.0, 240.0, 50.0)
    hidden = hidden_outline_fraction(*apple, leaf_px)
    assert 0.3 <= hidden <= 0.5, hidden
    image = leafy_background(480, 640, seed=8)
    draw_apple(image, *apple, RED_BGR)
    occlude(image, leaf_px)
    assert_found(detect_candidates(image, CONFIG), *apple)


def _has_circle_near(circles_px: np.ndarray, x_px: float, y_px: float, r_px: float) -> bool:
    distance = np.hypot(circles_px[:, 0] - x_px, circles_px[:, 1] - y_px)
    return bool(((distance < 0.25 * r_px) & (np.abs(circles_px[:, 2] - r_px) < 0.2 * r_px)).any())


def test_stages_show_where_a_mostly_hidden_apple_was_dropped() -> None:
    """An apple with 60 % of its outline behind a leaf still gets a Hough circle and a refined
    one, but is rejected on evidence (the outline support is below the half the detector
    demands); an unhidden apple of the same image passes every stage."""
    image = leafy_background(480, 640, seed=4)
    visible, hidden = (200.0, 240.0, 50.0), (450.0, 240.0, 50.0)
    draw_apple(image, *visible, RED_BGR)
    draw_apple(image, *hidden, RED_BGR)
    x, y, r = hidden
    hidden_angles = np.radians(np.linspace(-108.0, 108.0, 25))  # 60 % of the outline
    occlude(
        image,
        [(int(x), int(y))]
        + [(int(x + 1.5 * r * math.cos(a)), int(y + 1.5 * r * math.sin(a))) for a in hidden_angles],
    )
    stages = detection_stages(image, CONFIG)
    assert _has_circle_near(stages.hough_px, *hidden)
    assert _has_circle_near(stages.refined_px, *hidden)
    assert not _has_circle_near(stages.refined_px[stages.accepted], *hidden)
    assert _has_circle_near(stages.refined_px[stages.accepted], *visible)
    assert_found(stages.candidates, *visible)
    assert all(not is_near_any(c, [hidden]) for c in stages.candidates)


def test_outline_test_rejects_a_fruit_coloured_circle_without_a_radial_edge() -> None:
    """The apple's own circle has a radial colour edge all round; a smaller circle inside the
    fruit-coloured skin (as on the blush half of a bicolour apple) meets only shading, and a
    circle laid over foliage meets edges pointing every way: both fall below the threshold."""
    image = leafy_background(480, 640, seed=3)
    draw_apple(image, 200.0, 240.0, 50.0, RED_BGR)
    circles = np.array([[200.0, 240.0, 50.0], [200.0, 240.0, 25.0], [450.0, 240.0, 50.0]])
    support = _outline_support(cv2.cvtColor(image, cv2.COLOR_BGR2LAB), circles, levels=4)
    assert support[0] >= 0.9, support
    assert support[1] < 0.1, support
    assert support[2] < CONFIG.min_outline_support, support


def _disc_membership_with_wedge(hidden_deg: float) -> np.ndarray:
    """Membership map of a disc (centre 100, 100, radius 30 px) with a wedge from its centre
    cleared over `hidden_deg` of its outline (a leaf, as the membership sees it)."""
    membership = np.zeros((200, 200), np.float32)
    cv2.circle(membership, (100, 100), 30, 1.0, -1, cv2.LINE_AA)
    if hidden_deg:
        angles = np.radians(np.linspace(0.0, hidden_deg, 40))
        wedge = [(100, 100)] + [
            (round(100 + 80 * math.cos(a)), round(100 + 80 * math.sin(a))) for a in angles
        ]
        cv2.fillPoly(membership, [np.array(wedge, np.int32)], 0.0)
    return membership


def test_hough_passes_met_fall_with_the_hidden_share_of_the_outline() -> None:
    """One transform gives each circle the stricter passes its votes meet: a whole disc meets
    all three (0.6, 0.4 and 0.25 of its outline), and hiding more of the outline never raises
    the count; with five sixths hidden it meets fewer than all."""
    config = DetectorConfig(min_radius_px=20.0, max_radius_px=40.0)
    bands = radius_bands(config.min_radius_px, config.max_radius_px, config.band_ratio)
    met = []
    for hidden_deg in (0, 90, 180, 240, 270, 300):
        image = next(_band_images(_disc_membership_with_wedge(hidden_deg), bands, 12.0))
        circles = _hough_band(image, 0, *bands[0], config, (200, 200))
        disc = min(circles, key=lambda c: math.hypot(c.x_px - 100.0, c.y_px - 100.0))
        assert math.hypot(disc.x_px - 100.0, disc.y_px - 100.0) < 0.2 * 30.0, disc
        met.append(disc.passes_met)
    assert met[0] == len(config.boundary_fractions), met
    assert all(a >= b for a, b in itertools.pairwise(met)), met
    assert met[-1] < met[0], met


def test_band_images_match_downscaling_the_full_frame() -> None:
    """Each band's copy is averaged from the previous band's, not from the full frame: on a
    smooth map (a blurred disc) the two have the same sizes and agree to 5 % of the
    membership's range (the difference is largest on the outline)."""
    membership = cv2.GaussianBlur(_disc_membership_with_wedge(0), (0, 0), 2.0)
    bands = radius_bands(8.0, 90.0, 2.0)
    for (r_lo, _), chained in zip(bands, _band_images(membership, bands, 6.0), strict=True):
        scale = min(1.0, 6.0 / r_lo)
        size = (max(1, round(200 * scale)), max(1, round(200 * scale)))
        direct = cv2.resize(membership, size, interpolation=cv2.INTER_AREA)
        assert chained.shape == direct.shape
        assert np.abs(chained - direct).max() < 0.05


def test_lab_planes_match_opencv_float_conversion() -> None:
    """L*, a* and b* from the 8-bit Lab encoding agree with OpenCV's floating-point conversion
    (L* 0-100, a* and b* signed) to within the 8-bit encoding's rounding (0.4 L* units and one
    unit of a* and b*, plus the rounding of the conversion itself)."""
    rng = np.random.default_rng(7)
    image = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    lightness, a_star, b_star = lab_planes_of_u8(cv2.cvtColor(image, cv2.COLOR_BGR2LAB))
    exact = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_BGR2LAB)
    assert np.abs(lightness - exact[..., 0]).max() <= 0.5
    assert np.abs(a_star - exact[..., 1]).max() <= 1.5
    assert np.abs(b_star - exact[..., 2]).max() <= 1.5


def test_a_whole_apples_circle_represents_the_cluster_it_shares_with_a_fragment() -> None:
    """Circles of the fuji field scene (seed 3): a fragment's circle from the finer band,
    meeting all passes with 70 % of a full outline's votes, and the whole apple's from the
    coarser band with 106 %, close enough to merge. The whole one represents the cluster (the
    fragment did, and the tracker lost the 24 px circle refined from it seven times)."""
    fragment = _HoughCircle(326.0, 227.0, 30.0, band=0, outline_votes=0.70, passes_met=3)
    whole = _HoughCircle(335.0, 231.0, 39.0, band=1, outline_votes=1.06, passes_met=3)
    for circles in ([fragment, whole], [whole, fragment]):
        (cluster,) = _cluster_passes(circles)
        assert (cluster.x_px, cluster.y_px, cluster.r_px) == (335.0, 231.0, 39.0)
        assert cluster.passes == {(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)}
