"""The 3-D view places the apples it sees where the simulator has them (depth from the
apple's size), and keeps to its own thread's data (snapshots only)."""

from __future__ import annotations

import numpy as np
import pytest

from server.clock import ManualClock
from server.engine.kinematics import MicoKinematics
from server.hardware.mico_description import urdf_xml
from server.hardware.simulation import build_rig
from server.runtime.loop import ServoLoop
from server.runtime.view3d import ArmView
from server.scenario import load_world
from server.track_run import detector_config_for


@pytest.fixture(scope="module")
def kinematics() -> MicoKinematics:
    return MicoKinematics(urdf_xml())


def test_candidate_apples_are_placed_near_the_true_apples(kinematics):
    world = load_world("indoor", kinematics)
    clock = ManualClock()
    rig = build_rig(world, kinematics, clock)
    loop = ServoLoop(
        rig.kinematics, rig.arm, rig.camera, clock, world.intrinsics, detector_config_for(world)
    )
    snapshot = None
    for _ in range(20):
        snapshot = loop.step()
    assert snapshot is not None and snapshot.candidates
    view = ArmView(loop.publisher, world.intrinsics, world.target.radius_m)
    try:
        view._update(snapshot)
        shown = [np.asarray(h.position) for h in view._others if h.visible]
        truth = [apple.center_m for apple in world.scene.apples]
        assert len(shown) == len(snapshot.candidates)
        for position in shown:
            nearest = min(np.linalg.norm(position - t) for t in truth)
            assert nearest < 0.05, f"apple placed {nearest * 1e3:.0f} mm from any true apple"
        np.testing.assert_allclose(view._camera.position, rig.camera_pose()[:3, 3], atol=1e-9)
    finally:
        view.server.stop()
