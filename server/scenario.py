"""Scenario files: a typed, validated description of a simulated experiment, and the world built
from it.

A scenario is a TOML file (built-ins in ``scenarios/``, or any path). Every scalar can be
overridden with ``--set dotted.key=value``. Unknown keys, wrong types and impossible values are
rejected with a :class:`ScenarioError` that names the file and the key. ``docs/scenarios.md``
documents every field.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from server.engine.camera import CameraIntrinsics
from server.engine.kinematics import HOME_JOINTS_RAD, MicoKinematics
from server.engine.spatial import make_transform, rotation_from_rpy, transform_points
from server.hardware.orchard import populate
from server.hardware.orchard.scene import (
    AppleSpec,
    AppleVariety,
    BackgroundSpec,
    CameraNoiseSpec,
    DiseaseSpec,
    IlluminationSpec,
    SceneSpec,
    SunSpec,
    WindSpec,
)
from server.hardware.sim_arm import SimArmConfig

BUILTIN_DIR = Path(__file__).resolve().parent.parent / "scenarios"
NEAR_CLEARANCE_M = 0.02

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
PositiveFloat = Annotated[float, Field(gt=0.0)]
NonNegativeFloat = Annotated[float, Field(ge=0.0)]
Fraction = Annotated[float, Field(ge=0.0, le=1.0)]


class ScenarioError(ValueError):
    """A scenario that cannot be loaded; the message names the file and the key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite_vector(values: list[float]) -> list[float]:
    if not all(np.isfinite(values)):
        raise ValueError("must be finite numbers")
    return values


class MountConfig(_Section):
    """The camera's mount on the hand: T_ee_cam as a translation (m) and roll/pitch/yaw (deg)."""

    xyz_m: Vec3 = [-0.07, 0.0, -0.02]
    rpy_deg: Vec3 = [0.0, 0.0, 0.0]

    _finite = field_validator("xyz_m", "rpy_deg")(_finite_vector)

    def transform(self) -> np.ndarray:
        """T_ee_cam (4x4)."""
        roll, pitch, yaw = np.radians(self.rpy_deg)
        return make_transform(rotation_from_rpy(roll, pitch, yaw), np.array(self.xyz_m))


class NoiseConfig(_Section):
    """Sensor noise and auto-gain (see :class:`CameraNoiseSpec`)."""

    read_noise_dn: NonNegativeFloat = 2.0
    auto_gain: bool = True
    target_mean_dn: Annotated[float, Field(gt=0.0, lt=255.0)] = 110.0
    gain_time_constant_s: PositiveFloat = 0.5


class CameraConfig(_Section):
    """The simulated Asus Xtion colour camera."""

    width_px: Annotated[int, Field(gt=0, le=4096)] = 640
    height_px: Annotated[int, Field(gt=0, le=4096)] = 480
    fx_px: PositiveFloat = 570.34
    fy_px: PositiveFloat = 570.34
    cx_px: float = 319.5
    cy_px: float = 239.5
    fps: Annotated[float, Field(gt=0.0, le=120.0)] = 30.0
    mount: MountConfig = MountConfig()
    noise: NoiseConfig = NoiseConfig()

    def intrinsics(self) -> CameraIntrinsics:
        """The camera's pinhole intrinsics."""
        return CameraIntrinsics(
            self.width_px, self.height_px, self.fx_px, self.fy_px, self.cx_px, self.cy_px
        )


class ArmConfig(_Section):
    """The arm's start configuration (six joint angles, deg; default the MoveIt home pose) and the
    low-level behaviour of the simulated Mico (see :class:`SimArmConfig`)."""

    start_joints_deg: Annotated[list[float], Field(min_length=6, max_length=6)] = [
        float(v) for v in np.round(np.degrees(HOME_JOINTS_RAD), 4)
    ]
    linear_deadband_m_s: NonNegativeFloat = 0.025
    angular_deadband_rad_s: NonNegativeFloat = 0.15
    max_linear_m_s: PositiveFloat = 0.2
    max_angular_rad_s: PositiveFloat = 1.0
    response_time_constant_s: NonNegativeFloat = 0.05
    expiry_ticks: Annotated[int, Field(ge=1, le=100)] = 3

    def sim_config(self) -> SimArmConfig:
        """The simulated arm's configuration."""
        return SimArmConfig(**self.model_dump(exclude={"start_joints_deg"}))

    _finite = field_validator("start_joints_deg")(_finite_vector)


class DiseaseConfig(_Section):
    """Dark patches and holes on the target's skin."""

    patches: Annotated[int, Field(ge=0, le=20)] = 4
    holes: Annotated[int, Field(ge=0, le=10)] = 2
    patch_radius_deg: Annotated[float, Field(gt=0.0, le=60.0)] = 14.0
    hole_radius_deg: Annotated[float, Field(gt=0.0, le=30.0)] = 4.5


class TargetConfig(_Section):
    """The apple to inspect, placed relative to the camera's start pose.

    Its centre lies ``start_distance_m`` from the start camera along the ray through pixel
    ``start_image_uv_px``, so that a scenario says what the first frame shows.
    """

    radius_m: Annotated[float, Field(ge=0.03, le=0.045)] = 0.038
    variety: AppleVariety = "red"
    start_distance_m: PositiveFloat = 0.5
    start_image_uv_px: Annotated[list[float], Field(min_length=2, max_length=2)] | None = None
    stem_dir: Vec3 = [0.0, 0.0, 1.0]
    occlusion: Fraction = 0.0
    disease: DiseaseConfig | None = None
    texture_seed: int = 0

    _finite = field_validator("stem_dir")(_finite_vector)

    @field_validator("stem_dir")
    @classmethod
    def _unit_stem(cls, value: list[float]) -> list[float]:
        if np.linalg.norm(value) < 1e-6:
            raise ValueError("must be a non-zero direction")
        return value


class InspectionConfig(_Section):
    """The desired view: the camera ``distance_m`` from the apple's centre, looking at it, on the
    inspection normal ``direction`` (base frame, from the apple's centre towards the camera;
    default: towards the camera's start position, i.e. the side seen first)."""

    distance_m: PositiveFloat = 0.2
    direction: Vec3 | None = None


class AppleConfig(_Section):
    """A further apple, positioned relative to the target's centre (m, base frame)."""

    offset_m: Vec3
    radius_m: Annotated[float, Field(gt=0.0, le=0.08)] = 0.038
    variety: AppleVariety = "red"
    stem_dir: Vec3 = [0.0, 0.0, 1.0]
    texture_seed: int = 0

    _finite = field_validator("offset_m", "stem_dir")(_finite_vector)


class DistractorConfig(_Section):
    """Neighbouring apples generated around the target."""

    count: Annotated[int, Field(ge=0, le=40)] = 0
    seed: int = 0


class FoliageConfig(_Section):
    """Procedural leaves and branches grown around the apples."""

    leaves: Annotated[int, Field(ge=0, le=500)] = 40
    branches: Annotated[int, Field(ge=0, le=30)] = 3
    clear_view: bool = True
    seed: int = 0


class SunConfig(_Section):
    """Sunlight: direction towards the sun (base frame) and intensities."""

    direction: Vec3 = [-0.3, -0.5, 0.8]
    intensity: NonNegativeFloat = 1.0
    ambient: NonNegativeFloat = 0.35
    specular: NonNegativeFloat = 0.6
    shininess: PositiveFloat = 40.0
    shadows: bool = True

    _finite = field_validator("direction")(_finite_vector)


class IlluminationConfig(_Section):
    """Clouds passing over the sun (0 interval: constant light)."""

    cloud_interval_s: NonNegativeFloat = 0.0
    cloud_duration_s: PositiveFloat = 6.0
    cloud_min_factor: Fraction = 0.4
    seed: int = 0


class WindConfig(_Section):
    """Wind: mean and gust speed (km/h) and a horizontal direction (base frame)."""

    mean_speed_kmh: Annotated[float, Field(ge=0.0, le=80.0)] = 0.0
    gust_speed_kmh: Annotated[float, Field(ge=0.0, le=120.0)] = 0.0
    direction: Vec3 = [1.0, 0.0, 0.0]
    gust_period_s: PositiveFloat = 4.0
    seed: int = 0

    _finite = field_validator("direction")(_finite_vector)

    @model_validator(mode="after")
    def _gusts_above_mean(self) -> WindConfig:
        if self.gust_speed_kmh < self.mean_speed_kmh:
            raise ValueError("gust_speed_kmh must be at least mean_speed_kmh")
        return self


class BackgroundConfig(_Section):
    """Far foliage and sky (outdoor) or a lab wall (indoor)."""

    indoor: bool = False
    distance_m: PositiveFloat = 6.0
    sky_fraction: Fraction = 0.35
    seed: int = 0


class Scenario(_Section):
    """A whole simulated experiment."""

    name: str
    description: str = ""
    seed: int = 0
    duration_s: PositiveFloat = 20.0
    arm: ArmConfig = ArmConfig()
    camera: CameraConfig = CameraConfig()
    target: TargetConfig = TargetConfig()
    inspection: InspectionConfig = InspectionConfig()
    apples: list[AppleConfig] = []
    distractors: DistractorConfig = DistractorConfig()
    foliage: FoliageConfig = FoliageConfig()
    sun: SunConfig = SunConfig()
    illumination: IlluminationConfig = IlluminationConfig()
    wind: WindConfig = WindConfig()
    background: BackgroundConfig = BackgroundConfig()


@dataclass(frozen=True)
class SimWorld:
    """Everything a simulated run needs, built from a scenario."""

    scenario: Scenario
    scene: SceneSpec
    intrinsics: CameraIntrinsics
    T_ee_cam: np.ndarray
    start_joints_rad: np.ndarray
    target_id: int
    inspection_distance_m: float
    inspection_direction: np.ndarray
    source: str

    @property
    def target(self) -> AppleSpec:
        """The target apple."""
        return self.scene.apple(self.target_id)


def builtin_names() -> list[str]:
    """Names of the built-in scenarios."""
    return sorted(path.stem for path in BUILTIN_DIR.glob("*.toml"))


def resolve_path(name_or_path: str) -> Path:
    """A built-in scenario's file, or the given path."""
    candidate = BUILTIN_DIR / f"{name_or_path}.toml"
    if candidate.is_file():
        return candidate
    path = Path(name_or_path)
    if path.is_file():
        return path
    known = ", ".join(builtin_names())
    raise ScenarioError(f"{name_or_path}: no such scenario file or built-in (built-ins: {known})")


def parse_override(text: str) -> tuple[list[str], Any]:
    """``dotted.key=value`` to (path, value); the value is read as TOML, else as a string."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ScenarioError(f"--set {text!r}: expected dotted.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.strip().split("."), value


def apply_override(data: dict[str, Any], path: list[str], value: Any, source: str) -> None:
    """Set ``value`` at ``path`` in the raw scenario (list items by index), creating tables."""
    node: Any = data
    for depth, part in enumerate(path[:-1]):
        where = ".".join(path[: depth + 1])
        if isinstance(node, list):
            node = _list_item(node, part, where, source)
        elif isinstance(node, dict):
            node = node.setdefault(part, {})
        else:
            raise ScenarioError(f"{source}: {where}: is a value, not a table")
    last = path[-1]
    if isinstance(node, list):
        index = _list_index(node, last, ".".join(path), source)
        node[index] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ScenarioError(f"{source}: {'.'.join(path)}: parent is a value, not a table")


def _list_index(items: list[Any], part: str, where: str, source: str) -> int:
    if not part.isdigit() or int(part) >= len(items):
        raise ScenarioError(f"{source}: {where}: no item {part!r} (list of {len(items)})")
    return int(part)


def _list_item(items: list[Any], part: str, where: str, source: str) -> Any:
    return items[_list_index(items, part, where, source)]


def _format_validation_error(error: ValidationError, source: str) -> str:
    lines = []
    for item in error.errors():
        key = ".".join(str(part) for part in item["loc"]) or "(top level)"
        message = "unknown key" if item["type"] == "extra_forbidden" else item["msg"]
        lines.append(f"{source}: {key}: {message}")
    return "\n".join(lines)


def load_scenario(name_or_path: str, overrides: list[str] | None = None) -> tuple[Scenario, str]:
    """Read, override and validate a scenario; returns it with the file it came from."""
    path = resolve_path(name_or_path)
    source = str(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"{source}: not valid TOML: {error}") from error
    for text in overrides or []:
        key_path, value = parse_override(text)
        apply_override(data, key_path, value, f"{source} (--set {text})")
    try:
        return Scenario.model_validate(data), source
    except ValidationError as error:
        raise ScenarioError(_format_validation_error(error, source)) from error


def _start_camera_pose(scenario: Scenario, kinematics: MicoKinematics) -> np.ndarray:
    joints = np.radians(scenario.arm.start_joints_deg)
    return kinematics.ee_pose(joints) @ scenario.camera.mount.transform()


def _target_center(scenario: Scenario, T_base_cam: np.ndarray, intr: CameraIntrinsics):
    uv = scenario.target.start_image_uv_px or [intr.cx_px, intr.cy_px]
    ray = np.append(intr.to_normalised(np.array(uv)), 1.0)
    point_cam = ray / np.linalg.norm(ray) * scenario.target.start_distance_m
    return transform_points(T_base_cam, point_cam)


def _disease(config: DiseaseConfig | None) -> DiseaseSpec | None:
    if config is None:
        return None
    return DiseaseSpec(
        n_patches=config.patches,
        patch_radius_rad=float(np.radians(config.patch_radius_deg)),
        n_holes=config.holes,
        hole_radius_rad=float(np.radians(config.hole_radius_deg)),
    )


def _unit(values: list[float]) -> np.ndarray:
    vector = np.array(values, dtype=float)
    return vector / np.linalg.norm(vector)


def _apples(
    scenario: Scenario, target_center: np.ndarray, camera_position: np.ndarray
) -> list[AppleSpec]:
    target = scenario.target
    apples = [
        AppleSpec(
            apple_id=0,
            center_m=target_center,
            radius_m=target.radius_m,
            variety=target.variety,
            stem_dir=_unit(target.stem_dir),
            texture_seed=target.texture_seed,
            disease=_disease(target.disease),
        )
    ]
    for config in scenario.apples:
        apples.append(
            AppleSpec(
                apple_id=len(apples),
                center_m=target_center + np.array(config.offset_m),
                radius_m=config.radius_m,
                variety=config.variety,
                stem_dir=_unit(config.stem_dir),
                texture_seed=config.texture_seed,
            )
        )
    if scenario.distractors.count:
        apples.extend(
            populate.distractor_apples(
                apples[0],
                scenario.distractors.count,
                seed=scenario.seed * 7919 + scenario.distractors.seed,
                first_id=len(apples),
                clear_view_from=camera_position if scenario.foliage.clear_view else None,
            )
        )
    return apples


def _apple_key(scenario: Scenario, index: int) -> str:
    """The scenario key that produced apple ``index`` (for error messages)."""
    if index == 0:
        return "target"
    if index <= len(scenario.apples):
        return f"apples.{index - 1}"
    return "distractors"


def _check_geometry(
    scenario: Scenario, apples: list[AppleSpec], camera_position: np.ndarray, source: str
) -> None:
    for index, apple in enumerate(apples):
        key = _apple_key(scenario, index)
        gap = np.linalg.norm(apple.center_m - camera_position) - apple.radius_m
        if gap < NEAR_CLEARANCE_M:
            raise ScenarioError(
                f"{source}: {key}: the apple reaches the camera at the start pose "
                f"({gap * 100:.1f} cm from the lens, needs at least {NEAR_CLEARANCE_M * 100:.0f})"
            )
    if scenario.inspection.distance_m <= apples[0].radius_m + NEAR_CLEARANCE_M:
        raise ScenarioError(
            f"{source}: inspection.distance_m: {scenario.inspection.distance_m} m would put the "
            f"camera inside the target (radius {apples[0].radius_m} m)"
        )
    for i, a in enumerate(apples):
        for j in range(i + 1, len(apples)):
            b = apples[j]
            if np.linalg.norm(a.center_m - b.center_m) < a.radius_m + b.radius_m:
                raise ScenarioError(
                    f"{source}: {_apple_key(scenario, j)}: apple {j} intersects apple {i}"
                )


def build_world(scenario: Scenario, kinematics: MicoKinematics, source: str = "") -> SimWorld:
    """Turn a validated scenario into a scene, a start configuration and a target."""
    source = source or scenario.name
    intrinsics = scenario.camera.intrinsics()
    kin = kinematics.clone()
    kin.T_ee_cam = scenario.camera.mount.transform()
    start_joints = np.radians(scenario.arm.start_joints_deg)
    limits = kin.limits
    outside = (start_joints < limits.lower_rad) | (start_joints > limits.upper_rad)
    if np.any(outside):
        joint = int(np.flatnonzero(outside)[0]) + 1
        raise ScenarioError(f"{source}: arm.start_joints_deg: joint {joint} is outside its limits")
    T_base_cam = _start_camera_pose(scenario, kin)
    target_center = _target_center(scenario, T_base_cam, intrinsics)
    apples = _apples(scenario, target_center, T_base_cam[:3, 3])
    _check_geometry(scenario, apples, T_base_cam[:3, 3], source)
    try:
        leaves, branches = populate.grow_foliage(
            apples,
            n_leaves=scenario.foliage.leaves,
            n_branches=scenario.foliage.branches,
            seed=scenario.seed * 104729 + scenario.foliage.seed,
            clear_view_from=T_base_cam[:3, 3] if scenario.foliage.clear_view else None,
            clear_target_id=0 if scenario.foliage.clear_view else None,
        )
    except ValueError as error:
        raise ScenarioError(
            f"{source}: seed {scenario.seed}: no foliage fits around these apples ({error}); "
            "choose another seed"
        ) from error
    scene = SceneSpec(
        apples=tuple(apples),
        leaves=leaves,
        branches=branches,
        sun=_sun(scenario.sun),
        illumination=IlluminationSpec(**scenario.illumination.model_dump()),
        wind=_wind(scenario.wind),
        noise=CameraNoiseSpec(**scenario.camera.noise.model_dump()),
        background=BackgroundSpec(**scenario.background.model_dump()),
        seed=scenario.seed,
    )
    if scenario.target.occlusion > 0.0:
        occluder = populate.place_occluder(
            scene,
            target_id=0,
            T_base_cam=T_base_cam,
            intrinsics=intrinsics,
            fraction=scenario.target.occlusion,
            seed=scenario.seed,
            leaf_id=len(leaves),
        )
        scene = replace(scene, leaves=(*leaves, occluder))
    direction = (
        _unit(scenario.inspection.direction)
        if scenario.inspection.direction is not None
        else _unit(list(T_base_cam[:3, 3] - apples[0].center_m))
    )
    return SimWorld(
        scenario=scenario,
        scene=scene,
        intrinsics=intrinsics,
        T_ee_cam=kin.T_ee_cam,
        start_joints_rad=start_joints,
        target_id=0,
        inspection_distance_m=scenario.inspection.distance_m,
        inspection_direction=direction,
        source=source,
    )


def _sun(config: SunConfig) -> SunSpec:
    values = config.model_dump()
    values["direction"] = _unit(config.direction)
    return SunSpec(**values)


def _wind(config: WindConfig) -> WindSpec:
    values = config.model_dump()
    values["direction"] = _unit(config.direction)
    return WindSpec(**values)


def load_world(
    name_or_path: str, kinematics: MicoKinematics, overrides: list[str] | None = None
) -> SimWorld:
    """Load, validate and build a scenario in one go."""
    scenario, source = load_scenario(name_or_path, overrides)
    return build_world(scenario, kinematics, source)
