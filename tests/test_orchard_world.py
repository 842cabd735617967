"""The simulated orchard's ground truth, wind and light, and procedural content.

Every expectation comes from an independent method: a ray-traced silhouette mask and OpenCV's
moments / ellipse fit for the image ellipse, image-space polygon tests and angular geometry for
occlusion, the closed-form step response of a damped oscillator for the sway.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from server.engine.camera import CameraIntrinsics, XTION_640x480
from server.engine.features import project_sphere
from server.engine.spatial import (
    look_at_rotation,
    make_transform,
    rotation_angle_rad,
    transform_points,
)
from server.hardware.orchard.dynamics import OrchardDynamics
from server.hardware.orchard.populate import (
    distractor_apples,
    grow_foliage,
    place_occluder,
)
from server.hardware.orchard.scene import (
    AppleSpec,
    BranchSpec,
    IlluminationSpec,
    LeafSpec,
    SceneSpec,
    WindSpec,
    leaf_outline_local,
    leaf_polygon_m,
    rest_state,
)
from server.hardware.orchard.truth import compute_truth, limb_points_cam

INTRINSICS = XTION_640x480
N_POINTS = 180
FIELD_DAY_WIND = WindSpec(mean_speed_kmh=16.0, gust_speed_kmh=25.6, seed=4)


# --- helpers ------------------------------------------------------------------------------------


def camera_looking_along_x(position_m=(0.0, 0.0, 0.4)) -> np.ndarray:
    """T_base_cam of a camera at ``position_m`` looking along base +X, image up = base +Z.

    Its camera frame maps to the base frame as: X_cam = -Y_base, Y_cam = -Z_base, Z_cam = X_base.
    """
    rotation = look_at_rotation(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    return make_transform(rotation, np.asarray(position_m, dtype=float))


def base_point(T_base_cam: np.ndarray, point_cam_m) -> np.ndarray:
    return transform_points(T_base_cam, np.asarray(point_cam_m, dtype=float))


def apple_at(T_base_cam: np.ndarray, point_cam_m, radius_m: float, apple_id: int = 0):
    return AppleSpec(apple_id, base_point(T_base_cam, point_cam_m), radius_m)


def facing_leaf(
    T_base_cam: np.ndarray,
    center_cam_m,
    length_m: float,
    width_m: float,
    midrib_cam=(1.0, 0.0, 0.0),
    leaf_id: int = 0,
) -> LeafSpec:
    """A fronto-parallel leaf given in camera coordinates."""
    rotation = T_base_cam[:3, :3]
    center = base_point(T_base_cam, center_cam_m)
    axis = rotation @ np.asarray(midrib_cam, dtype=float)
    normal = rotation @ np.array([0.0, 0.0, -1.0])
    return LeafSpec(leaf_id, center - axis * 0.06, center, normal, axis, length_m, width_m)


def truth_of(scene: SceneSpec, T_base_cam: np.ndarray, intrinsics: CameraIntrinsics = INTRINSICS):
    return compute_truth(scene, rest_state(scene), T_base_cam, intrinsics, N_POINTS)


def silhouette_mask(center_cam: np.ndarray, radius_m: float) -> np.ndarray:
    """Ray-traced sphere silhouette: pixels whose centre ray meets the sphere."""
    rays = INTRINSICS.pixel_rays()
    along = rays @ center_cam
    discriminant = along**2 - np.sum(rays * rays, axis=-1) * (center_cam @ center_cam - radius_m**2)
    return (discriminant > 0.0).astype(np.uint8)


def dense_limb_oracle(center_cam: np.ndarray, radius_m: float, count: int) -> np.ndarray:
    """Limb points found independently: the sphere points where the line of sight is tangent,
    i.e. (P - C) . P = 0 on |P - C| = R, sampled as unit normals n with n . (C + R n) = 0."""
    c = center_cam / np.linalg.norm(center_cam)
    helper = np.cross(c, [0.3, 0.9, 0.1])
    helper /= np.linalg.norm(helper)
    other = np.cross(c, helper)
    distance = np.linalg.norm(center_cam)
    cos_offset = -radius_m / distance
    sin_offset = np.sqrt(1.0 - cos_offset**2)
    angles = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    normals = (
        cos_offset * c
        + sin_offset * np.cos(angles)[:, None] * helper
        + sin_offset * np.sin(angles)[:, None] * other
    )
    return center_cam + radius_m * normals


# --- truth: ellipse and features ----------------------------------------------------------------


@pytest.mark.parametrize("center_cam", [(0.0, 0.0, 0.2), (0.07, -0.04, 0.22), (-0.09, 0.06, 0.3)])
def test_features_match_the_silhouette_moments_of_a_ray_traced_sphere(center_cam):
    T = camera_looking_along_x()
    radius = 0.04
    scene = SceneSpec(apples=(apple_at(T, center_cam, radius),))
    truth = truth_of(scene, T).apple(0)

    np.testing.assert_allclose(truth.center_cam_m, center_cam, atol=1e-12)
    np.testing.assert_allclose(truth.features, project_sphere(np.array(center_cam), radius))
    moments = cv2.moments(silhouette_mask(np.array(center_cam), radius), binaryImage=True)
    area = moments["m00"]
    centroid_px = np.array([moments["m10"], moments["m01"]]) / area
    central_px = np.array([moments["mu20"], moments["mu11"], moments["mu02"]]) / area
    np.testing.assert_allclose(INTRINSICS.to_pixels(truth.features[:2]), centroid_px, atol=0.05)
    np.testing.assert_allclose(
        INTRINSICS.moments_to_pixels(*truth.features[2:]),
        central_px,
        atol=2e-3 * central_px.max(),
    )


def test_ellipse_matches_opencv_fit_of_the_ray_traced_outline():
    T = camera_looking_along_x()
    center_cam, radius = np.array([0.08, 0.05, 0.25]), 0.04
    truth = truth_of(SceneSpec(apples=(apple_at(T, center_cam, radius),)), T).apple(0)
    contours, _ = cv2.findContours(
        silhouette_mask(center_cam, radius), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
    )
    (cx, cy), (width, height), angle_deg = cv2.fitEllipse(contours[0])
    ellipse = truth.ellipse_px
    assert ellipse.xc == pytest.approx(cx, abs=0.3)
    assert ellipse.yc == pytest.approx(cy, abs=0.3)
    assert ellipse.semi_major == pytest.approx(max(width, height) / 2, abs=0.6)
    assert ellipse.semi_minor == pytest.approx(min(width, height) / 2, abs=0.6)
    major_deg = angle_deg if width >= height else angle_deg - 90.0
    difference = (np.degrees(ellipse.angle_rad) - major_deg + 90.0) % 180.0 - 90.0
    assert abs(difference) < 0.5


def test_limb_points_are_tangent_points_that_project_onto_the_ellipse():
    center_cam, radius = np.array([0.1, -0.06, 0.3]), 0.045
    points = limb_points_cam(center_cam, radius, N_POINTS)
    np.testing.assert_allclose(np.linalg.norm(points - center_cam, axis=1), radius, rtol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", points - center_cam, points), 0, atol=1e-15)
    T = camera_looking_along_x()
    ellipse = truth_of(SceneSpec(apples=(apple_at(T, center_cam, radius),)), T).apple(0).ellipse_px
    for sample in (points, dense_limb_oracle(center_cam, radius, 500)):
        uv = INTRINSICS.project(sample)
        c, s = np.cos(ellipse.angle_rad), np.sin(ellipse.angle_rad)
        du, dv = uv[:, 0] - ellipse.xc, uv[:, 1] - ellipse.yc
        level = ((c * du + s * dv) / ellipse.semi_major) ** 2 + (
            (-s * du + c * dv) / ellipse.semi_minor
        ) ** 2
        np.testing.assert_allclose(level, 1.0, atol=1e-9)


def test_apple_behind_the_camera_is_not_projectable():
    T = camera_looking_along_x()
    scene = SceneSpec(apples=(apple_at(T, (0.0, 0.0, -0.3), 0.04),))
    truth = truth_of(scene, T).apple(0)
    assert not truth.projectable and not truth.in_view
    assert truth.ellipse_px is None and truth.features is None
    assert truth.visible_fraction == 0.0
    with pytest.raises(KeyError):
        truth_of(scene, T).apple(7)


# --- truth: visibility --------------------------------------------------------------------------


def test_a_lone_apple_in_the_middle_of_the_image_is_fully_visible():
    T = camera_looking_along_x()
    truth = truth_of(SceneSpec(apples=(apple_at(T, (0.01, 0.02, 0.3), 0.04),)), T).apple(0)
    assert truth.in_view and truth.visible_fraction == 1.0


@pytest.mark.parametrize("depth_m", [0.25, 0.5])
def test_an_apple_centred_on_the_image_edge_shows_half_its_limb(depth_m):
    """The plane through the camera and the left image edge holds the sphere centre, hence the
    limb circle's centre: it cuts the limb into two equal halves."""
    T = camera_looking_along_x()
    x_edge = (-0.5 - INTRINSICS.cx_px) / INTRINSICS.fx_px
    center_cam = np.array([x_edge * depth_m, 0.03, depth_m])
    truth = truth_of(SceneSpec(apples=(apple_at(T, center_cam, 0.04),)), T).apple(0)
    assert truth.visible_fraction == pytest.approx(0.5, abs=1.0 / N_POINTS + 1e-12)
    assert truth.ellipse_px.xc < -0.5 and not truth.in_view


def image_space_leaf_cover(scene: SceneSpec, T_base_cam: np.ndarray, apple_index: int):
    """Oracle: share of limb points whose pixel lies inside a nearer leaf's projected outline
    (OpenCV polygon test on the projected polygon, depth by the leaf's plane)."""
    apple = scene.apples[apple_index]
    T_cam_base = np.linalg.inv(T_base_cam)
    center_cam = transform_points(T_cam_base, apple.center_m)
    points = limb_points_cam(center_cam, apple.radius_m, N_POINTS)
    uv = INTRINSICS.project(points)
    covered = np.zeros(len(points), dtype=bool)
    for leaf in scene.leaves:
        outline = transform_points(T_cam_base, leaf_polygon_m(leaf, leaf.center_m, np.eye(3)))
        polygon = INTRINSICS.project(outline).astype(np.float32)
        inside = np.array(
            [cv2.pointPolygonTest(polygon, tuple(map(float, p)), False) > 0 for p in uv]
        )
        nearer = outline[:, 2].max() < points[:, 2].min()
        covered |= inside & nearer
    return 1.0 - covered.mean()


@pytest.mark.parametrize(
    ("leaf_center_cam", "midrib"),
    [((0.03, 0.0, 0.2), (1.0, 0.0, 0.0)), ((-0.01, 0.035, 0.22), (0.6, 0.8, 0.0))],
)
def test_a_leaf_hides_the_part_of_the_limb_inside_its_projected_outline(leaf_center_cam, midrib):
    T = camera_looking_along_x()
    scene = SceneSpec(
        apples=(apple_at(T, (0.0, 0.0, 0.35), 0.04),),
        leaves=(facing_leaf(T, leaf_center_cam, 0.09, 0.045, midrib),),
    )
    expected = image_space_leaf_cover(scene, T, 0)
    assert 0.05 < expected < 0.95
    assert truth_of(scene, T).apple(0).visible_fraction == pytest.approx(
        expected, abs=1.5 / N_POINTS
    )


def test_an_apple_fully_behind_a_bigger_leaf_is_invisible_and_one_in_front_is_not():
    T = camera_looking_along_x()
    big_leaf = facing_leaf(T, (0.0, 0.0, 0.2), 0.5, 0.3)
    behind = SceneSpec(apples=(apple_at(T, (0.0, 0.0, 0.4), 0.04),), leaves=(big_leaf,))
    in_front = SceneSpec(apples=(apple_at(T, (0.0, 0.0, 0.12), 0.03),), leaves=(big_leaf,))
    assert truth_of(behind, T).apple(0).visible_fraction == 0.0
    assert truth_of(in_front, T).apple(0).visible_fraction == 1.0


def test_a_nearer_apple_hides_the_limb_points_within_its_angular_radius():
    T = camera_looking_along_x()
    far_center, near_center = np.array([0.0, 0.0, 0.5]), np.array([0.035, 0.01, 0.25])
    scene = SceneSpec(apples=(apple_at(T, far_center, 0.045, 0), apple_at(T, near_center, 0.03, 1)))
    points = limb_points_cam(far_center, 0.045, N_POINTS)
    cos_between = (
        points @ near_center / np.linalg.norm(points, axis=1) / np.linalg.norm(near_center)
    )
    hidden = cos_between > np.cos(np.arcsin(0.03 / np.linalg.norm(near_center)))
    truth = truth_of(scene, T)
    assert 0.1 < hidden.mean() < 0.9
    assert truth.apple(0).visible_fraction == pytest.approx(1.0 - hidden.mean(), abs=1e-12)
    assert truth.apple(1).visible_fraction == 1.0


def test_a_branch_across_the_view_hides_the_limb_points_its_cylinder_shadows():
    T = camera_looking_along_x()
    center_cam = np.array([0.0, 0.0, 0.4])
    start, end = np.array([-0.3, 0.02, 0.3]), np.array([0.3, 0.05, 0.3])
    branch = BranchSpec(base_point(T, start), base_point(T, end), radius_m=0.012)
    scene = SceneSpec(apples=(apple_at(T, center_cam, 0.045),), branches=(branch,))
    points = limb_points_cam(center_cam, 0.045, N_POINTS)
    along_ray = np.linspace(0.0, 1.0, 4000)[None, :, None] * points[:, None, :]
    axis = (end - start) / np.linalg.norm(end - start)
    relative = along_ray - start
    radial = relative - (relative @ axis)[..., None] * axis
    hidden = (np.linalg.norm(radial, axis=-1) < 0.012).any(axis=1)
    assert 0.05 < hidden.mean() < 0.95
    visible = truth_of(scene, T).apple(0).visible_fraction
    assert visible == pytest.approx(1.0 - hidden.mean(), abs=2.0 / N_POINTS)
    short_branch = dataclasses.replace(branch, end_m=base_point(T, (-0.2, 0.03, 0.3)))
    assert (
        truth_of(dataclasses.replace(scene, branches=(short_branch,)), T).apple(0).visible_fraction
        == 1.0
    )


# --- dynamics -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def orchard_scene() -> SceneSpec:
    target = AppleSpec(0, np.array([0.5, 0.0, 0.4]), 0.04)
    apples = (target, *distractor_apples(target, 5, seed=2, first_id=1))
    leaves, branches = grow_foliage(apples, n_leaves=40, n_branches=2, seed=3)
    return SceneSpec(apples=apples, leaves=leaves, branches=branches)


def assert_states_equal(first, second) -> None:
    for name in ("apple_centers_m", "apple_rotations", "leaf_centers_m", "leaf_rotations"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    assert (first.sun_factor, first.wind_speed_kmh) == (second.sun_factor, second.wind_speed_kmh)


def test_without_wind_the_scene_stays_exactly_at_rest(orchard_scene):
    dynamics = OrchardDynamics(orchard_scene)
    for t_s in (0.0, 0.37, 5.0, 12.345):
        state = dynamics.state_at(t_s)
        rest = rest_state(orchard_scene, t_s)
        assert_states_equal(state, rest)


def test_states_are_bit_identical_across_instances_and_query_orders(orchard_scene):
    windy = dataclasses.replace(
        orchard_scene,
        wind=FIELD_DAY_WIND,
        illumination=IlluminationSpec(cloud_interval_s=3.0, cloud_duration_s=2.0, seed=1),
    )
    times = [k / 30.0 for k in range(0, 700, 7)] + [11.0, 10.0001, 0.5]
    forward = OrchardDynamics(windy)
    reference = {t: forward.state_at(t) for t in times}
    shuffled = OrchardDynamics(windy)
    order = np.random.default_rng(0).permutation(len(times))
    for index in order:
        assert_states_equal(shuffled.state_at(times[index]), reference[times[index]])
    assert not np.array_equal(
        reference[times[10]].apple_centers_m, rest_state(windy).apple_centers_m
    )


def sway_over(scene: SceneSpec, duration_s: float, fps: float = 30.0):
    dynamics = OrchardDynamics(scene)
    rest = rest_state(scene)
    apple_shift, leaf_shift, wind = [], [], []
    for k in range(int(duration_s * fps)):
        state = dynamics.state_at(k / fps)
        apple_shift.append(np.linalg.norm(state.apple_centers_m - rest.apple_centers_m, axis=1))
        leaf_shift.append(np.linalg.norm(state.leaf_centers_m - rest.leaf_centers_m, axis=1))
        wind.append(state.wind_speed_kmh)
    return np.array(apple_shift), np.array(leaf_shift), np.array(wind)


def test_field_day_wind_sways_apples_by_millimetres_and_leaves_by_more(orchard_scene):
    windy = dataclasses.replace(orchard_scene, wind=FIELD_DAY_WIND)
    apple_shift, leaf_shift, wind = sway_over(windy, 40.0)
    assert 0.8 * 16.0 < wind.mean() < 1.2 * 16.0
    assert 0.85 * 25.6 < wind.max() <= 25.6
    peak_apple_shift = apple_shift.max(axis=0)
    assert np.all(peak_apple_shift > 0.003) and np.all(peak_apple_shift < 0.025)
    assert 0.001 < np.median(apple_shift) < 0.012
    assert np.median(leaf_shift) > 1.3 * np.median(apple_shift)
    assert np.median(leaf_shift.max(axis=0)) > 1.5 * np.median(peak_apple_shift)
    apple_speed = np.median(np.abs(np.diff(apple_shift, axis=0)))
    leaf_speed = np.median(np.abs(np.diff(leaf_shift, axis=0)))
    assert leaf_speed > 3.0 * apple_speed


def test_apple_in_a_steady_wind_follows_the_damped_oscillator_step_response():
    """With gust = mean the wind is steady, switched on at t = 0: the angle must follow
    theta_s (1 - exp(-s t) (cos(wd t) + s / wd sin(wd t))) with s = zeta w, wd = w sqrt(1-zeta^2),
    i.e. oscillate with the damped period 2 pi / wd about its final deflection."""
    apple = AppleSpec(0, np.array([0.5, 0.0, 0.4]), 0.04)
    wind = WindSpec(mean_speed_kmh=20.0, gust_speed_kmh=20.0, damping_ratio=0.05, seed=9)
    scene = SceneSpec(apples=(apple,), wind=wind)
    dynamics = OrchardDynamics(scene)
    natural = 2.0 * np.pi * dynamics.apple_natural_frequency_hz[0]
    decay, damped = 0.05 * natural, natural * np.sqrt(1.0 - 0.05**2)

    def swing_angle(t_s: float) -> float:
        """Angle of the stem from the vertical, from the posed centre (the arm hangs along -Z)."""
        hanging = dynamics.state_at(t_s).apple_centers_m[0] - apple.pivot_m
        return float(np.arctan2(np.hypot(hanging[0], hanging[1]), -hanging[2]))

    times = np.arange(0.0, 6.0, 0.001)
    angles = np.array([swing_angle(t) for t in times])
    final = swing_angle(40.0 / decay)
    expected = final * (
        1.0
        - np.exp(-decay * times)
        * (np.cos(damped * times) + decay / damped * np.sin(damped * times))
    )
    np.testing.assert_allclose(angles, expected, rtol=1e-9, atol=1e-12)
    deviation = angles - final
    rising = np.flatnonzero((deviation[:-1] < 0.0) & (deviation[1:] >= 0.0))
    crossings = times[rising] - deviation[rising] * 0.001 / (
        deviation[rising + 1] - deviation[rising]
    )
    assert len(crossings) >= 6
    assert np.mean(np.diff(crossings)) == pytest.approx(2.0 * np.pi / damped, rel=1e-4)
    rotation = dynamics.state_at(2.0).apple_rotations[0]
    assert rotation_angle_rad(rotation) == pytest.approx(swing_angle(2.0), abs=1e-7)
    moved = dynamics.state_at(3.0).apple_centers_m[0] - apple.center_m
    assert moved[0] > 0.0 and abs(moved[1]) < 1e-12, "the apple swings downwind (+X)"


def test_sun_factor_dims_smoothly_between_the_cloud_floor_and_full_sun(orchard_scene):
    cloudy = dataclasses.replace(
        orchard_scene,
        illumination=IlluminationSpec(
            cloud_interval_s=8.0, cloud_duration_s=4.0, cloud_min_factor=0.4
        ),
    )
    dynamics = OrchardDynamics(cloudy)
    factors = np.array([dynamics.sun_factor(k / 30.0) for k in range(30 * 120)])
    assert factors.min() >= 0.4 and factors.max() <= 1.0
    assert factors.min() == pytest.approx(0.4) and np.mean(factors == 1.0) > 0.2
    assert np.max(np.abs(np.diff(factors))) < 0.1
    clear = OrchardDynamics(orchard_scene)
    assert all(clear.state_at(t).sun_factor == 1.0 for t in (0.0, 7.3, 60.0))


# --- procedural content -------------------------------------------------------------------------


def test_grown_foliage_is_deterministic_and_hangs_every_apple_on_a_branch(orchard_scene):
    apples = orchard_scene.apples
    leaves, branches = grow_foliage(apples, n_leaves=40, n_branches=2, seed=3)
    again_leaves, again_branches = grow_foliage(apples, n_leaves=40, n_branches=2, seed=3)
    for first, second in zip(leaves + branches, again_leaves + again_branches, strict=True):
        for field in dataclasses.fields(first):
            np.testing.assert_array_equal(getattr(first, field.name), getattr(second, field.name))
    assert len(leaves) == 40 and len(branches) == 2 + len(apples)
    for apple, spur in zip(apples, branches[2:], strict=True):
        np.testing.assert_allclose(spur.end_m, apple.pivot_m, atol=1e-12)
    for leaf in leaves:
        assert 0.06 <= leaf.length_m <= 0.10 and 0.03 <= leaf.width_m <= 0.05
        assert abs(leaf.normal @ leaf.axis) < 1e-9
        assert leaf.colour_bgr[1] > max(leaf.colour_bgr[0], leaf.colour_bgr[2])
        outline = leaf_polygon_m(leaf, leaf.center_m, np.eye(3))
        for apple in apples:
            assert np.min(np.linalg.norm(outline - apple.center_m, axis=1)) > apple.radius_m


@pytest.mark.parametrize("camera_position", [(0.2, 0.0, 0.4), (0.45, 0.05, 0.75)])
def test_clear_view_keeps_leaves_and_branches_off_the_target(camera_position):
    """From the side and from above, through the spur's leaf rosette, which would hide it. From
    above the target's own spur (index 3, after the limbs) must cross its outline: it is exempt."""
    target = AppleSpec(0, np.array([0.5, 0.0, 0.4]), 0.04)
    camera_position = np.array(camera_position)
    apples = (
        target,
        *distractor_apples(target, 4, seed=5, first_id=1, clear_view_from=camera_position),
    )
    T = make_transform(
        look_at_rotation(target.center_m - camera_position, np.array([1.0, 0.0, 1.0])),
        camera_position,
    )
    leaves, branches = grow_foliage(
        apples, 80, 3, seed=6, clear_view_from=camera_position, clear_target_id=0
    )
    without_target_spur = branches[:3] + branches[4:]
    scene = SceneSpec(apples=apples, leaves=leaves, branches=without_target_spur)
    assert truth_of(scene, T).apple(0).visible_fraction == 1.0
    if camera_position[2] > 0.7:
        cluttered, _ = grow_foliage(apples, 80, 3, seed=6)
        hidden = dataclasses.replace(scene, leaves=cluttered)
        assert truth_of(hidden, T).apple(0).visible_fraction < 0.9


@pytest.mark.parametrize("fraction", [0.15, 0.5, 0.85])
def test_place_occluder_hides_the_requested_share_of_the_outline(fraction):
    target = AppleSpec(0, np.array([0.5, 0.0, 0.4]), 0.04)
    camera_position = np.array([0.2, 0.05, 0.45])
    T = make_transform(
        look_at_rotation(target.center_m - camera_position, np.array([0.0, 0.0, 1.0])),
        camera_position,
    )
    scene = SceneSpec(apples=(target,))
    leaf = place_occluder(scene, 0, T, INTRINSICS, fraction, seed=8, leaf_id=50)
    occluded = dataclasses.replace(scene, leaves=(leaf,))
    assert 1.0 - truth_of(occluded, T).apple(0).visible_fraction == pytest.approx(
        fraction, abs=0.03
    )
    assert image_space_leaf_cover(occluded, T, 0) == pytest.approx(1.0 - fraction, abs=0.03)
    blade = leaf_polygon_m(leaf, leaf.center_m, np.eye(3))
    plane_gap = abs((target.center_m - leaf.center_m) @ leaf.normal) - target.radius_m
    assert plane_gap >= 0.01 - 1e-9
    assert np.min(np.linalg.norm(blade - target.center_m, axis=1)) - target.radius_m >= 0.01 - 1e-9
    assert leaf.leaf_id == 50


def test_distractor_apples_are_varied_and_never_touch():
    target = AppleSpec(0, np.array([0.5, 0.0, 0.4]), 0.04)
    others = distractor_apples(target, 8, seed=11, first_id=3)
    assert [a.apple_id for a in others] == list(range(3, 11))
    assert len({a.variety for a in others}) >= 2
    radii = np.array([a.radius_m for a in others])
    assert np.all((radii >= 0.030) & (radii <= 0.045)) and np.ptp(radii) > 0.005
    everyone = (target, *others)
    for i, first in enumerate(everyone):
        for second in everyone[i + 1 :]:
            gap = (
                np.linalg.norm(first.center_m - second.center_m) - first.radius_m - second.radius_m
            )
            assert gap >= 0.01 - 1e-12
    assert distractor_apples(target, 8, seed=11, first_id=3)[4].center_m.tolist() == (
        others[4].center_m.tolist()
    )


def test_unit_leaf_outline_scales_linearly():
    """compute_truth tests hits against one unit outline scaled per leaf: that must be exact."""
    np.testing.assert_allclose(
        leaf_outline_local(0.08, 0.04), leaf_outline_local(1.0, 1.0) * [0.08, 0.04], rtol=1e-15
    )
