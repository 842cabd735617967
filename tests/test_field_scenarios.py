"""Field scenarios beyond the paper's experiments (``scenarios/field/``): the simulated Fuji apple
against colour statistics measured on the real photographs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server.clock import ManualClock
from server.engine.detector import lab_planes
from server.engine.kinematics import MicoKinematics
from server.hardware.mico_description import urdf_xml
from server.hardware.sim_camera import SimulatedXtion
from server.scenario import builtin_names, load_world

FIELD = Path(__file__).resolve().parents[1] / "scenarios" / "field"


@pytest.fixture(scope="module")
def fuji_frame():
    kinematics = MicoKinematics(urdf_xml())
    world = load_world(str(FIELD / "fuji.toml"), kinematics)
    camera_kinematics = kinematics.clone()
    camera_kinematics.T_ee_cam = world.T_ee_cam
    pose = camera_kinematics.camera_pose(world.start_joints_rad)
    camera = SimulatedXtion(
        world.scene, ManualClock(), lambda _t: pose, intrinsics=world.intrinsics, seed=1
    )
    return world, camera.read()


def test_field_scenarios_are_not_builtins() -> None:
    assert "fuji" not in builtin_names()


def test_fuji_ground_has_the_real_photographs_colour(fuji_frame) -> None:
    """On the target as the simulated camera sees it, the unblushed skin (Lab hue above 75 deg)
    has the hue and chroma of the real Fuji apples' ground (hue 80-110 deg, median chroma 22
    in benchmarks/detector_real.py's photographs), and the blush (hue below 45 deg) covers a
    sizeable part of the apple but not all of it."""
    world, frame = fuji_frame
    ellipse = frame.truth.apple(world.target_id).ellipse_px
    _, a_star, b_star = lab_planes(frame.image_bgr)
    rows, cols = np.mgrid[0 : frame.image_bgr.shape[0], 0 : frame.image_bgr.shape[1]]
    inside = np.hypot(cols - ellipse.xc, rows - ellipse.yc) < 0.8 * ellipse.semi_minor
    hue = np.degrees(np.arctan2(b_star, a_star))[inside]
    chroma = np.hypot(a_star, b_star)[inside]
    coloured = chroma > 8.0
    ground = coloured & (hue > 75.0)
    blush = coloured & (hue < 45.0)
    assert 80.0 <= np.median(hue[ground]) <= 100.0
    assert 15.0 <= np.median(chroma[ground]) <= 35.0
    assert 0.2 <= blush.mean() <= 0.8 and ground.mean() >= 0.2
