"""The orchard renderer and the camera's sensor model, checked against independent oracles.

Silhouettes against the analytic image ellipse of a sphere, leaf labels against a per-pixel
ray-plane intersection with the leaf's outline, the specular highlight against the mirror point
found by fixed-point iteration, leaf shadows against rays cast towards the sun, and the sensor
against closed-form exposure, noise and first-order-lag expectations.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from server.bench_render import bench_camera_pose, build_benchmark_scene, run_render_benchmark
from server.engine.camera import CameraIntrinsics, XTION_640x480
from server.engine.features import sphere_image_ellipse_px
from server.engine.spatial import (
    look_at_rotation,
    make_transform,
    rotation_from_axis_angle,
    transform_points,
)
from server.hardware.orchard.render import (
    BACKGROUND_LABEL,
    BRANCH_LABEL,
    LEAF_LABEL_OFFSET,
    OrchardRenderer,
)
from server.hardware.orchard.scene import (
    AppleSpec,
    BackgroundSpec,
    BranchSpec,
    CameraNoiseSpec,
    DiseaseSpec,
    LeafSpec,
    SceneSpec,
    SunSpec,
    WorldState,
    leaf_outline_local,
    rest_state,
)
from server.hardware.orchard.sensor import SensorModel

UP = np.array([0.0, 0.0, 1.0])
ANISOTROPIC = CameraIntrinsics(640, 480, 610.0, 540.0, 328.0, 231.0)


def camera_pose(position_m, target_m) -> np.ndarray:
    """T_base_cam of a camera at position_m looking at target_m, image up towards +Z."""
    position_m = np.asarray(position_m, dtype=float)
    rotation = look_at_rotation(np.asarray(target_m, dtype=float) - position_m, UP)
    return make_transform(rotation, position_m)


# A camera 0.4 m up, looking along +X and slightly down and to the left: no axis is trivial.
CAMERA = camera_pose([0.1, 0.05, 0.4], [0.8, -0.1, 0.3])


def in_base(T_base_cam: np.ndarray, point_cam) -> np.ndarray:
    """A camera-frame point (m) in the base frame."""
    return transform_points(T_base_cam, np.asarray(point_cam, dtype=float))


def pixel_grid(intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Column and row index of every pixel centre."""
    return np.meshgrid(np.arange(intrinsics.width_px), np.arange(intrinsics.height_px))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def single_apple_scene(centre_base, radius_m=0.04, **apple_fields) -> SceneSpec:
    """One apple whose stem points up in the base frame (sideways for CAMERA)."""
    apple = AppleSpec(0, np.asarray(centre_base, dtype=float), radius_m, **apple_fields)
    return SceneSpec(apples=(apple,))


def facing_leaf(
    centre_base, towards_base, axis_hint=UP, length_m=0.07, width_m=None, leaf_id=0
) -> LeafSpec:
    """A leaf whose blade faces ``towards_base`` (its normal), midrib as close to axis_hint as
    the blade allows, petiole 1 cm behind the blade's base; half as wide as long by default."""
    normal = np.asarray(towards_base, dtype=float)
    normal = normal / np.linalg.norm(normal)
    axis = axis_hint - (axis_hint @ normal) * normal
    axis = axis / np.linalg.norm(axis)
    centre = np.asarray(centre_base, dtype=float)
    return LeafSpec(
        leaf_id=leaf_id,
        pivot_m=centre - axis * (0.5 * length_m + 0.01),
        center_m=centre,
        normal=normal,
        axis=axis,
        length_m=length_m,
        width_m=0.5 * length_m if width_m is None else width_m,
    )


# --- silhouettes -------------------------------------------------------------------------------

SILHOUETTE_CASES = [
    ("centre", XTION_640x480, [0.0, 0.0, 0.5]),
    ("off-axis", XTION_640x480, [0.12, -0.07, 0.35]),
    ("top-left corner", XTION_640x480, [-0.2, -0.15, 0.36]),
    ("bottom-right corner, cut off", XTION_640x480, [0.19, 0.14, 0.3]),
    ("close up", XTION_640x480, [0.01, 0.02, 0.13]),
    ("anisotropic centre", ANISOTROPIC, [0.0, 0.0, 0.45]),
    ("anisotropic corner", ANISOTROPIC, [-0.18, 0.13, 0.33]),
    ("anisotropic close up", ANISOTROPIC, [-0.02, 0.01, 0.15]),
]


@pytest.mark.parametrize(("name", "intrinsics", "centre_cam"), SILHOUETTE_CASES)
def test_unoccluded_silhouette_is_the_analytic_ellipse(name, intrinsics, centre_cam):
    radius = 0.04
    scene = single_apple_scene(in_base(CAMERA, centre_cam), radius)
    labels = OrchardRenderer(scene, intrinsics).render(rest_state(scene), CAMERA).labels
    u, v = pixel_grid(intrinsics)
    ellipse = sphere_image_ellipse_px(np.array(centre_cam), radius, intrinsics)
    expected = ellipse.contains(u, v)
    assert expected.sum() > 500, name
    assert iou(labels == 0, expected) >= 0.97, name


# --- occlusion order ---------------------------------------------------------------------------


def test_leaf_in_front_covers_the_apple_and_one_behind_does_not():
    apple_cam = np.array([0.0, 0.0, 0.5])
    apple_base = in_base(CAMERA, apple_cam)
    towards_camera = CAMERA[:3, 3] - apple_base
    centre_px = np.round(XTION_640x480.project(apple_cam)).astype(int)
    for depth_m, expected_label in ((0.38, LEAF_LABEL_OFFSET), (0.62, 0)):
        leaf_centre = in_base(CAMERA, [0.0, 0.0, depth_m])
        leaf = facing_leaf(leaf_centre, towards_camera, length_m=0.16, width_m=0.045)
        scene = dataclasses.replace(single_apple_scene(apple_base), leaves=(leaf,))
        labels = OrchardRenderer(scene, XTION_640x480).render(rest_state(scene), CAMERA).labels
        assert labels[centre_px[1], centre_px[0]] == expected_label
        assert (labels == 0).sum() > 300
        assert (labels == LEAF_LABEL_OFFSET).sum() > 300


def test_branch_in_front_of_an_apple_is_labelled_branch():
    apple_cam = np.array([0.0, 0.0, 0.5])
    branch = BranchSpec(in_base(CAMERA, [-0.2, 0.0, 0.4]), in_base(CAMERA, [0.2, 0.0, 0.4]))
    scene = dataclasses.replace(single_apple_scene(in_base(CAMERA, apple_cam)), branches=(branch,))
    labels = OrchardRenderer(scene, XTION_640x480).render(rest_state(scene), CAMERA).labels
    centre_px = np.round(XTION_640x480.project(apple_cam)).astype(int)
    assert labels[centre_px[1], centre_px[0]] == BRANCH_LABEL
    beside_apple = centre_px[0] + 150
    width_px = (labels[:, beside_apple] == BRANCH_LABEL).sum()
    assert abs(width_px - 2 * 0.012 * XTION_640x480.fy_px / 0.4) <= 2.0


# --- leaf geometry -----------------------------------------------------------------------------


def analytic_leaf_mask(leaf: LeafSpec, state: WorldState, T_base_cam, intrinsics) -> np.ndarray:
    """Pixels whose ray meets the posed blade inside its outline: ray-plane intersection, then
    the outline's piecewise-linear half-width at that point along the midrib."""
    rotation = state.leaf_rotations[0]
    axis, normal = rotation @ leaf.axis, rotation @ leaf.normal
    across = rotation @ np.cross(leaf.normal, leaf.axis)
    centre = state.leaf_centers_m[0]
    R, origin = T_base_cam[:3, :3], T_base_cam[:3, 3]
    rays = intrinsics.pixel_rays() @ R.T
    distance = ((centre - origin) @ normal) / (rays @ normal)
    offsets = origin + rays * distance[..., None] - centre
    along, sideways = offsets @ axis, offsets @ across
    outline = leaf_outline_local(leaf.length_m, leaf.width_m)
    tip = len(outline) // 2
    half_width = np.interp(along, outline[: tip + 1, 0], outline[: tip + 1, 1], 0.0, 0.0)
    return (distance > 0) & (np.abs(sideways) < half_width)


def test_posed_leaf_labels_match_the_analytic_blade():
    leaf = facing_leaf(in_base(CAMERA, [0.02, -0.01, 0.3]), CAMERA[:3, 3] - [0.6, 0.0, 0.3])
    turn = rotation_from_axis_angle(np.array([0.3, 1.0, 0.2]), 0.5)
    centre = leaf.pivot_m + turn @ (leaf.center_m - leaf.pivot_m)
    scene = SceneSpec(apples=(), leaves=(leaf,))
    state = dataclasses.replace(
        rest_state(scene), leaf_centers_m=centre[None, :], leaf_rotations=turn[None, :, :]
    )
    labels = OrchardRenderer(scene, XTION_640x480).render(state, CAMERA).labels
    expected = analytic_leaf_mask(leaf, state, CAMERA, XTION_640x480)
    assert expected.sum() > 2000
    assert iou(labels == LEAF_LABEL_OFFSET, expected) >= 0.95


def test_leaf_crossing_the_near_plane_is_clipped_and_drawn():
    leaf = facing_leaf(in_base(CAMERA, [0.0, 0.0, 0.03]), CAMERA[:3, :3] @ [1.0, 0.0, 0.2])
    scene = SceneSpec(apples=(), leaves=(leaf,))
    labels = OrchardRenderer(scene, XTION_640x480).render(rest_state(scene), CAMERA).labels
    assert (labels == LEAF_LABEL_OFFSET).sum() > 1000


# --- lighting ----------------------------------------------------------------------------------


def mirror_point_px(centre_cam, radius_m, sun_cam, intrinsics, iterations=50) -> np.ndarray:
    """Pixel of the surface point whose normal bisects the sun and view directions (the
    Blinn-Phong peak), by fixed-point iteration on the sphere."""
    normal = sun_cam - centre_cam / np.linalg.norm(centre_cam)
    for _ in range(iterations):
        normal = normal / np.linalg.norm(normal)
        point = centre_cam + radius_m * normal
        normal = sun_cam - point / np.linalg.norm(point)
    point = centre_cam + radius_m * normal / np.linalg.norm(normal)
    return intrinsics.project(point)


@pytest.mark.parametrize(
    ("centre_cam", "sun_cam"),
    [
        ([0.0, 0.0, 0.35], [-0.4, -0.5, -0.77]),
        ([0.08, 0.05, 0.3], [0.5, -0.3, -0.81]),
        ([-0.1, 0.04, 0.4], [0.0, 0.6, -0.8]),
    ],
)
def test_specular_highlight_is_at_the_analytic_mirror_point(centre_cam, sun_cam):
    centre_cam, sun_cam = np.array(centre_cam), np.array(sun_cam) / np.linalg.norm(sun_cam)
    radius = 0.04
    sun_base = CAMERA[:3, :3] @ sun_cam
    stem_sideways = CAMERA[:3, 0]
    renders = []
    for specular in (1.0, 0.0):
        sun = SunSpec(direction=sun_base, specular=specular, shininess=200.0, shadows=False)
        scene = dataclasses.replace(
            single_apple_scene(in_base(CAMERA, centre_cam), radius, stem_dir=stem_sideways), sun=sun
        )
        renders.append(OrchardRenderer(scene, XTION_640x480).render(rest_state(scene), CAMERA))
    glare = (renders[0].radiance - renders[1].radiance).sum(axis=2)
    peak = glare >= 0.5 * glare.max()
    rows, columns = np.nonzero(peak)
    measured = np.array([columns.mean(), rows.mean()])
    expected = mirror_point_px(centre_cam, radius, sun_cam, XTION_640x480)
    assert np.linalg.norm(measured - expected) <= 2.0
    assert glare.max() > 0.5


def sun_rays_hit_leaf(points_base: np.ndarray, sun: np.ndarray, leaf: LeafSpec, scale: float):
    """Whether the ray from each point towards the sun crosses the leaf's outline scaled by
    ``scale`` about its centre (leaf at rest)."""
    across = np.cross(leaf.normal, leaf.axis)
    distance = ((leaf.center_m - points_base) @ leaf.normal) / (sun @ leaf.normal)
    offsets = points_base + distance[..., None] * sun - leaf.center_m
    along, sideways = offsets @ leaf.axis / scale, offsets @ across / scale
    outline = leaf_outline_local(leaf.length_m, leaf.width_m)
    tip = len(outline) // 2
    half_width = np.interp(along, outline[: tip + 1, 0], outline[: tip + 1, 1], 0.0, 0.0)
    return (distance > 0) & (np.abs(sideways) < half_width)


def test_leaf_between_sun_and_apple_darkens_exactly_its_shadow():
    sun = np.array([-0.2, 0.6, 0.77])
    sun /= np.linalg.norm(sun)
    centre_cam, radius = np.array([0.0, 0.0, 0.3]), 0.04
    centre = in_base(CAMERA, centre_cam)
    leaf = facing_leaf(centre + 0.07 * sun, sun, axis_hint=np.array([1.0, 0.0, 0.0]))
    apple_scene = dataclasses.replace(
        single_apple_scene(centre, radius, stem_dir=-sun), sun=SunSpec(direction=sun, specular=0.0)
    )
    shaded_scene = dataclasses.replace(apple_scene, leaves=(leaf,))
    lit = OrchardRenderer(apple_scene, XTION_640x480).render(rest_state(apple_scene), CAMERA)
    shaded = OrchardRenderer(shaded_scene, XTION_640x480).render(rest_state(shaded_scene), CAMERA)
    both_apple = (lit.labels == 0) & (shaded.labels == 0)
    assert both_apple.sum() > 0.9 * (lit.labels == 0).sum()

    rays = XTION_640x480.pixel_rays()
    b = rays @ centre_cam
    a = np.sum(rays * rays, axis=-1)
    disc = np.maximum(b * b - a * (centre_cam @ centre_cam - radius**2), 0.0)
    surface_cam = rays * ((b - np.sqrt(disc)) / a)[..., None]
    surface = transform_points(CAMERA, surface_cam)
    facing_sun = ((surface - centre) / radius) @ sun
    inner_shadow = sun_rays_hit_leaf(surface, sun, leaf, 0.8) & (facing_sun > 0.25)
    clear = ~sun_rays_hit_leaf(surface, sun, leaf, 1.25) & (facing_sun > 0.25)
    ratio = shaded.radiance.sum(axis=2) / np.maximum(lit.radiance.sum(axis=2), 1e-6)
    assert (inner_shadow & both_apple).sum() > 400
    assert (clear & both_apple).sum() > 400
    assert np.median(ratio[inner_shadow & both_apple]) < 0.55
    assert abs(np.median(ratio[clear & both_apple]) - 1.0) < 0.03


def test_disease_puts_very_dark_spots_inside_the_silhouette():
    centre_cam = np.array([0.0, 0.0, 0.2])
    stem_away = CAMERA[:3, :3] @ np.array([0.0, 0.0, 1.0])
    disease = DiseaseSpec(n_patches=6, patch_radius_rad=0.3, n_holes=8, hole_radius_rad=0.12)
    darkest = []
    for spots in (None, disease):
        scene = single_apple_scene(
            in_base(CAMERA, centre_cam), stem_dir=stem_away, texture_seed=5, disease=spots
        )
        frame = OrchardRenderer(scene, XTION_640x480).render(rest_state(scene), CAMERA)
        inside = frame.labels == 0
        darkest.append(int((frame.radiance.sum(axis=2)[inside] < 0.05).sum()))
    healthy, diseased = darkest
    assert diseased > healthy + 200


# --- background --------------------------------------------------------------------------------


def sky_share(radiance: np.ndarray) -> float:
    """Share of pixels that look like sky or cloud: bright, blue at least as strong as green
    and green at least as strong as red."""
    b, g, r = radiance[..., 0], radiance[..., 1], radiance[..., 2]
    return float(((b > 0.8) & (b >= g) & (g >= r)).mean())


def test_camera_looking_up_sees_more_sky_and_looking_down_less():
    scene = single_apple_scene([0.7, 0.0, 0.4])
    renderer = OrchardRenderer(scene, XTION_640x480)
    origin = np.array([0.2, 0.0, 0.4])
    shares = []
    for pitch in (0.5, 0.0, -0.5):
        pose = camera_pose(origin, origin + np.array([1.0, 0.0, math.tan(pitch)]))
        shares.append(sky_share(renderer.render(rest_state(scene), pose).radiance))
    up, level, down = shares
    assert up > level + 0.1
    assert level > down
    assert 0.05 < level < 0.7


def test_every_view_direction_sees_a_finite_background():
    scene = single_apple_scene([0.7, 0.0, 0.4])
    renderer = OrchardRenderer(scene, XTION_640x480)
    origin = np.array([0.2, 0.0, 0.4])
    for target in ([-1.0, 0.0, 0.0], [0.0, 1.0, 0.1], [0.2, -1.0, -0.3], [0.3, 0.0, 1.0]):
        frame = renderer.render(rest_state(scene), camera_pose(origin, origin + np.array(target)))
        assert np.isfinite(frame.radiance).all()
        assert frame.radiance.min() > 0.0
        assert (frame.labels == BACKGROUND_LABEL).mean() > 0.9


def test_indoor_background_is_a_plain_neutral_wall():
    scene = dataclasses.replace(
        single_apple_scene([0.7, 0.0, 0.4]), background=BackgroundSpec(indoor=True)
    )
    frame = OrchardRenderer(scene, XTION_640x480).render(
        rest_state(scene), camera_pose([0.2, 0.0, 0.4], [1.0, 0.0, 0.5])
    )
    wall = frame.radiance[frame.labels == BACKGROUND_LABEL]
    spread = wall.max(axis=1) - wall.min(axis=1)
    assert np.median(spread) < 0.1
    assert sky_share(frame.radiance) < 0.01
    assert np.median(wall[:, 0]) >= np.median(wall[:, 2])


# --- whole frames ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def orchard() -> SceneSpec:
    return build_benchmark_scene(seed=3)


def test_rendering_is_deterministic_and_well_formed(orchard):
    pose = bench_camera_pose()
    first = OrchardRenderer(orchard, XTION_640x480).render(rest_state(orchard), pose)
    second = OrchardRenderer(orchard, XTION_640x480).render(rest_state(orchard), pose)
    assert first.radiance.dtype == np.float32 and first.radiance.shape == (480, 640, 3)
    assert first.labels.dtype == np.int32 and first.labels.shape == (480, 640)
    np.testing.assert_array_equal(first.radiance, second.radiance)
    np.testing.assert_array_equal(first.labels, second.labels)
    assert first.radiance.min() >= 0.0 and first.radiance.max() < 2.0
    shown = set(np.unique(first.labels).tolist())
    assert {BACKGROUND_LABEL, BRANCH_LABEL} <= shown
    assert len(shown & set(range(len(orchard.apples)))) >= 5
    assert len({label for label in shown if label >= LEAF_LABEL_OFFSET}) >= 15


def test_apple_textures_follow_their_seeds():
    centre = in_base(CAMERA, [0.0, 0.0, 0.3])
    frames = [
        OrchardRenderer(scene, XTION_640x480).render(rest_state(scene), CAMERA).radiance
        for scene in (
            single_apple_scene(centre, variety="bicolour", texture_seed=1),
            single_apple_scene(centre, variety="bicolour", texture_seed=2),
        )
    ]
    assert np.abs(frames[0] - frames[1]).max() > 0.1


def test_benchmark_reports_rates_and_machine(orchard):
    result = run_render_benchmark(
        orchard, bench_camera_pose(), XTION_640x480, n_frames=3, warmup=1, progress=False
    )
    assert result["n_frames"] == 3 and result["n_apples"] == 10 and result["n_leaves"] == 50
    assert (result["width"], result["height"]) == (640, 480)
    assert result["fps"] > 0.0 and result["ms_per_frame_p99"] >= result["ms_per_frame_p50"]
    assert {"platform", "cpu_model", "python_version"} <= result["machine"].keys()


# --- sensor ------------------------------------------------------------------------------------

SHAPE = (480, 640)
FRAME_S = 1.0 / 30.0


def textured_radiance(level: float, seed: int) -> np.ndarray:
    """A scene of mean radiance ``level`` with +-50 % texture."""
    rng = np.random.default_rng(seed)
    return (level * rng.uniform(0.5, 1.5, (*SHAPE, 3))).astype(np.float32)


@pytest.mark.parametrize("level", [0.15, 0.9])
def test_auto_gain_settles_on_the_target_mean_level(level):
    noise = CameraNoiseSpec()
    sensor = SensorModel(noise, SHAPE, seed=1)
    radiance = textured_radiance(level, seed=2)
    for k in range(150):
        image = sensor.apply(radiance, k * FRAME_S)
    assert abs(image.mean() - noise.target_mean_dn) < 2.0
    assert noise.min_gain <= sensor.gain <= noise.max_gain


def test_auto_gain_follows_a_first_order_lag_and_respects_its_limits():
    noise = CameraNoiseSpec(read_noise_dn=0.0, gain_time_constant_s=0.5)
    radiance = np.full((*SHAPE, 3), 0.2, dtype=np.float32)
    sensor = SensorModel(noise, SHAPE, seed=1)
    wanted_gain = noise.target_mean_dn / (255.0 * 0.2)
    frames = round(noise.gain_time_constant_s / FRAME_S)
    for k in range(frames + 1):
        sensor.apply(radiance, k * FRAME_S)
    remaining = math.log(wanted_gain / sensor.gain) / math.log(wanted_gain)
    assert remaining == pytest.approx(math.exp(-1.0), abs=0.02)

    dark = SensorModel(noise, SHAPE, seed=1)
    for k in range(200):
        dark.apply(np.full((*SHAPE, 3), 0.005, dtype=np.float32), k * FRAME_S)
    assert dark.gain == pytest.approx(noise.max_gain)


def test_fixed_exposure_maps_radiance_linearly_and_saturates():
    sensor = SensorModel(CameraNoiseSpec(read_noise_dn=0.0, auto_gain=False), SHAPE, seed=1)
    radiance = textured_radiance(0.6, seed=3)
    radiance[:10] = 2.0
    image = sensor.apply(radiance, 0.0)
    expected = np.clip(np.rint(255.0 * radiance), 0, 255)
    assert image.dtype == np.uint8 and image.shape == (*SHAPE, 3)
    assert np.abs(image.astype(float) - expected).max() <= 1.0
    assert (image[:10] == 255).all()
    assert sensor.gain == 1.0


@pytest.mark.parametrize("read_noise_dn", [2.0, 5.0])
def test_read_noise_on_flat_grey_has_the_specified_spread(read_noise_dn):
    noise = CameraNoiseSpec(read_noise_dn=read_noise_dn, auto_gain=False)
    sensor = SensorModel(noise, SHAPE, seed=4)
    grey = np.full((*SHAPE, 3), 100.0 / 255.0, dtype=np.float32)
    first, second = (sensor.apply(grey, k * FRAME_S).astype(float) - 100.0 for k in range(2))
    quantised_std = math.sqrt(read_noise_dn**2 + 1.0 / 12.0)
    assert first.std() == pytest.approx(quantised_std, rel=0.03)
    assert abs(first.mean()) < 0.05
    assert abs(np.corrcoef(first.ravel(), second.ravel())[0, 1]) < 0.02


def test_sensor_output_is_a_function_of_seed_and_inputs():
    radiance = [textured_radiance(level, seed=5) for level in (0.3, 0.5, 0.4)]
    outputs = []
    for seed in (7, 7, 8):
        sensor = SensorModel(CameraNoiseSpec(), SHAPE, seed=seed)
        outputs.append([sensor.apply(r, k * FRAME_S) for k, r in enumerate(radiance)])
    for same, again in zip(outputs[0], outputs[1], strict=True):
        np.testing.assert_array_equal(same, again)
    assert any((a != b).any() for a, b in zip(outputs[0], outputs[2], strict=True))
