"""Scenario files: validation that names the file and the key, overrides, and the built-ins."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server.engine.features import project_sphere
from server.engine.kinematics import MicoKinematics
from server.engine.spatial import invert_transform, transform_points
from server.hardware.mico_description import urdf_xml
from server.scenario import (
    ScenarioError,
    apply_override,
    build_world,
    builtin_names,
    load_scenario,
    parse_override,
)

EXPECTED_BUILTINS = {
    "indoor",
    "indoor-lower-left",
    "indoor-upper-right",
    "disease",
    "outdoor-wind",
    "bottom-up",
    "occlusion",
}


@pytest.fixture(scope="module")
def kinematics() -> MicoKinematics:
    return MicoKinematics(urdf_xml())


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "case.toml"
    path.write_text(text)
    return path


def test_builtins_are_the_papers_experiments() -> None:
    assert set(builtin_names()) >= EXPECTED_BUILTINS


@pytest.mark.parametrize("name", sorted(EXPECTED_BUILTINS))
def test_builtin_target_appears_where_the_file_says(name: str, kinematics) -> None:
    scenario, source = load_scenario(name)
    world = build_world(scenario, kinematics, source)
    kin = kinematics.clone()
    kin.T_ee_cam = world.T_ee_cam
    T_cam_base = invert_transform(kin.camera_pose(world.start_joints_rad))
    center_cam = transform_points(T_cam_base, world.target.center_m)
    assert np.linalg.norm(center_cam) == pytest.approx(scenario.target.start_distance_m)
    intr = world.intrinsics
    uv_expected = scenario.target.start_image_uv_px or [intr.cx_px, intr.cy_px]
    uv = world.intrinsics.project(center_cam)
    assert np.allclose(uv, uv_expected, atol=1e-6)
    features = project_sphere(center_cam, world.target.radius_m)
    assert np.all(np.isfinite(features))


def test_unknown_key_is_named_with_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, 'name = "x"\n[wind]\nmean_speed = 3.0\n')
    with pytest.raises(ScenarioError) as caught:
        load_scenario(str(path))
    assert str(path) in str(caught.value)
    assert "wind.mean_speed: unknown key" in str(caught.value)


def test_wrong_type_is_named(tmp_path: Path) -> None:
    path = write(tmp_path, 'name = "x"\n[target]\nradius_m = "big"\n')
    with pytest.raises(ScenarioError, match=r"target\.radius_m"):
        load_scenario(str(path))


def test_negative_radius_is_rejected(tmp_path: Path) -> None:
    path = write(tmp_path, 'name = "x"\n[[apples]]\noffset_m = [0.1, 0, 0]\nradius_m = -0.02\n')
    with pytest.raises(ScenarioError, match=r"apples\.0\.radius_m"):
        load_scenario(str(path))


def test_apple_inside_the_camera_is_rejected(tmp_path: Path, kinematics) -> None:
    path = write(tmp_path, 'name = "x"\n[target]\nstart_distance_m = 0.03\n')
    scenario, source = load_scenario(str(path))
    with pytest.raises(ScenarioError, match="target: the apple reaches the camera"):
        build_world(scenario, kinematics, source)


def test_inspection_inside_the_apple_is_rejected(tmp_path: Path, kinematics) -> None:
    scenario, source = load_scenario("indoor", ["inspection.distance_m=0.03"])
    with pytest.raises(ScenarioError, match=r"inspection\.distance_m"):
        build_world(scenario, kinematics, source)


def test_start_joints_outside_limits_are_rejected(kinematics) -> None:
    scenario, source = load_scenario("indoor", ["arm.start_joints_deg.1=20.0"])
    with pytest.raises(ScenarioError, match=r"arm\.start_joints_deg: joint 2"):
        build_world(scenario, kinematics, source)


def test_a_seed_whose_foliage_cannot_be_grown_is_a_scenario_error(kinematics) -> None:
    """outdoor-wind seed 32 puts a neighbour's stem between two apples where no limb's spur
    can reach it (about one seed in twenty of outdoor-wind and occlusion): the command line
    must name the scenario and the seed instead of raising from deep in the generator."""
    scenario, source = load_scenario("outdoor-wind", ["seed=32"])
    with pytest.raises(ScenarioError, match=r"outdoor-wind\.toml: seed 32: no foliage fits"):
        build_world(scenario, kinematics, source)


def test_gusts_below_mean_are_rejected() -> None:
    with pytest.raises(ScenarioError, match="gust_speed_kmh"):
        load_scenario("outdoor-wind", ["wind.gust_speed_kmh=5"])


def test_overrides_reach_nested_values_and_lists() -> None:
    scenario, _ = load_scenario(
        "indoor", ["wind.mean_speed_kmh=12", "wind.gust_speed_kmh=20", "apples.1.radius_m=0.041"]
    )
    assert scenario.wind.mean_speed_kmh == 12.0
    assert scenario.apples[1].radius_m == 0.041


def test_override_parsing() -> None:
    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override("a=[1, 2]") == (["a"], [1, 2])
    assert parse_override("name=hello") == (["name"], "hello")
    with pytest.raises(ScenarioError):
        parse_override("novalue")
    data = {"a": [{"b": 1}]}
    with pytest.raises(ScenarioError, match="no item '3'"):
        apply_override(data, ["a", "3", "b"], 2, "f.toml")


def test_missing_scenario_lists_builtins() -> None:
    with pytest.raises(ScenarioError, match=r"built-ins: .*indoor"):
        load_scenario("no-such-scenario")


def test_same_scenario_builds_the_same_world(kinematics) -> None:
    scenario, source = load_scenario("outdoor-wind")
    first = build_world(scenario, kinematics, source)
    second = build_world(scenario, kinematics, source)
    assert len(first.scene.apples) == 10 and len(first.scene.leaves) == 50
    for a, b in zip(first.scene.leaves, second.scene.leaves, strict=True):
        assert np.array_equal(a.center_m, b.center_m) and np.array_equal(a.normal, b.normal)


def test_same_scenario_and_seed_give_the_same_frames_bit_for_bit(kinematics) -> None:
    from server.clock import ManualClock
    from server.hardware.simulation import build_rig

    def frames(seed: int) -> list[np.ndarray]:
        scenario, source = load_scenario("outdoor-wind", [f"seed={seed}"])
        clock = ManualClock()
        rig = build_rig(build_world(scenario, kinematics, source), kinematics, clock)
        images = []
        for k in range(3):
            clock.set(k / 30.0)
            rig.arm.send_cartesian_velocity(np.array([0.0, 0.05, 0.0]), np.zeros(3))
            images.append(rig.camera.read().image_bgr)
        return images

    first, again, other = frames(7), frames(7), frames(8)
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not np.array_equal(first[0], other[0])
