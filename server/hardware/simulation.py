"""Assemble the embedded default world: the simulated Mico carrying the simulated Xtion in a
scenario's orchard, both on one clock. The real drivers will be assembled beside this."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.clock import Clock
from server.engine.kinematics import MicoKinematics
from server.hardware.sim_arm import SimulatedMico
from server.hardware.sim_camera import SimulatedXtion
from server.scenario import SimWorld


@dataclass
class SimulatedRig:
    """The simulated arm and camera of one scenario, sharing a clock."""

    world: SimWorld
    kinematics: MicoKinematics
    arm: SimulatedMico
    camera: SimulatedXtion
    clock: Clock

    def camera_pose(self) -> np.ndarray:
        """T_base_cam from the arm's current joints (m)."""
        return self.kinematics.camera_pose(self.arm.read_state().joints_rad)


def build_rig(world: SimWorld, kinematics: MicoKinematics, clock: Clock) -> SimulatedRig:
    """The simulated Mico at the scenario's start configuration and the Xtion on its hand.

    The camera asks the arm for its pose at each capture; the arm integrates up to the clock's
    time on every call, so both see the same instant.
    """
    kin = kinematics.clone()
    kin.T_ee_cam = world.T_ee_cam
    arm = SimulatedMico(
        kinematics,
        clock,
        config=world.scenario.arm.sim_config(),
        start_joints_rad=world.start_joints_rad,
    )
    camera_kin = kin.clone()

    def pose_provider(_t_s: float) -> np.ndarray:
        return camera_kin.camera_pose(arm.read_state().joints_rad)

    camera = SimulatedXtion(
        world.scene,
        clock,
        pose_provider,
        intrinsics=world.intrinsics,
        fps=world.scenario.camera.fps,
        seed=world.scenario.seed,
    )
    return SimulatedRig(world, kin, arm, camera, clock)
