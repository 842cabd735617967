"""The servo loop closed on the simulated Mico, stepped on a ManualClock.

Most tests use a synthetic camera that draws the exact image of one spherical apple from the
arm's true pose (an independent oracle for where the camera must end); one test runs a whole
scenario of the rendered orchard through the headless runner.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.clock import ManualClock
from server.engine.camera import XTION_640x480
from server.engine.controller import ControllerConfig
from server.engine.detector import DetectorConfig
from server.engine.features import sphere_image_ellipse_px
from server.engine.kinematics import MicoKinematics
from server.engine.planning import AppleModel
from server.engine.spatial import invert_transform, transform_points
from server.hardware.mico_description import urdf_xml
from server.hardware.protocols import Frame
from server.hardware.sim_arm import SimulatedMico
from server.runtime.loop import (
    CancelJob,
    JobSpec,
    LoopConfig,
    PickPoint,
    ServoLoop,
    StartJob,
)
from server.runtime.snapshot import EngineState
from server.scenario import load_world
from server.servo_run import RunOptions, run_servo

START_JOINTS_RAD = np.radians([22.5, 75.49, 67.89, -79.04, -105.42, 26.26])
RADIUS_M = 0.038


@pytest.fixture(scope="module")
def kinematics() -> MicoKinematics:
    return MicoKinematics(urdf_xml())


class SyntheticAppleCamera:
    """Draws a red sphere of known base position on grey, from the arm's pose, at 30 frames/s."""

    def __init__(self, kinematics, arm, clock, apple_base_m, fps=30.0):
        self.kinematics, self.arm, self.clock = kinematics, arm, clock
        self.apple_base_m = apple_base_m
        self.period_s = 1.0 / fps
        self.next_s = 0.0
        self.seq = 0
        self.black = False

    def read(self):
        if self.clock.now() + 1e-9 < self.next_s:
            return None
        self.next_s += self.period_s
        self.seq += 1
        image = np.full((480, 640, 3), (90, 110, 100), np.uint8)
        if not self.black:
            T_cam_base = invert_transform(self.camera_pose())
            center = transform_points(T_cam_base, self.apple_base_m)
            if center[2] > RADIUS_M:
                e = sphere_image_ellipse_px(center, RADIUS_M, XTION_640x480)
                cv2.ellipse(
                    image,
                    (round(e.xc), round(e.yc)),
                    (round(e.semi_major), round(e.semi_minor)),
                    float(np.degrees(e.angle_rad)),
                    0,
                    360,
                    (30, 30, 190),
                    -1,
                    cv2.LINE_AA,
                )
        else:
            image[:] = 0
        return Frame(self.clock.now(), self.seq, image)

    def camera_pose(self):
        return self.kinematics.camera_pose(self.arm.read_state().joints_rad)


def _rig(kinematics, apple_offset_cam=(0.02, 0.015, 0.45), loop_config=None, wrap_arm=None):
    clock = ManualClock()
    arm = SimulatedMico(kinematics, clock, start_joints_rad=START_JOINTS_RAD)
    T_base_cam = kinematics.camera_pose(START_JOINTS_RAD)
    apple = transform_points(T_base_cam, np.array(apple_offset_cam))
    camera = SyntheticAppleCamera(kinematics, arm, clock, apple)
    detector = DetectorConfig.for_camera(XTION_640x480.fx_px, 0.1, 1.0, apple_radius_m=RADIUS_M)
    commanded = arm if wrap_arm is None else wrap_arm(arm)
    loop = ServoLoop(
        kinematics, commanded, camera, clock, XTION_640x480, detector, loop_config or LoopConfig()
    )
    normal = -T_base_cam[:3, 2]
    return loop, arm, camera, apple, normal


def _job(normal, **kw):
    return JobSpec(
        job_id="j1",
        apple_diameter_m=2 * RADIUS_M,
        inspection_distance_m=0.2,
        view_distance_m=0.45,
        inspection_normal_base=normal,
        **kw,
    )


def _run(loop, seconds, until=None):
    snapshot = None
    for _ in range(round(seconds / 0.01)):
        snapshot = loop.step()
        if until is not None and snapshot.state in until:
            break
    return snapshot


def test_job_converges_onto_the_inspection_pose(kinematics):
    loop, arm, camera, apple, normal = _rig(kinematics)
    loop.submit(StartJob(_job(normal)))
    states = []
    for _ in range(800):
        snapshot = loop.step()
        states.append(snapshot.state)
        if snapshot.state is EngineState.CONVERGED and snapshot.t_s > 5.0:
            break
    assert EngineState.SERVOING in states and states[-1] is EngineState.CONVERGED
    goal = apple + 0.2 * normal
    position_error = np.linalg.norm(camera.camera_pose()[:3, 3] - goal)
    assert position_error < 0.005
    assert arm.counters.expired == 0, "the command stream paused during the job"
    assert snapshot.seq == len(states)


def test_stop_halts_the_arm_at_the_next_tick(kinematics):
    loop, arm, _, _, normal = _rig(kinematics)
    loop.submit(StartJob(_job(normal)))
    _run(loop, 1.0)
    assert loop.state is EngineState.SERVOING
    moving = arm.read_state().joint_velocities_rad_s
    assert np.linalg.norm(moving) > 0.05
    loop.stop("test STOP")
    snapshot = loop.step()
    assert snapshot.state is EngineState.ABORTED and "test STOP" in snapshot.reason
    _run(loop, 0.4)
    assert np.linalg.norm(arm.read_state().joint_velocities_rad_s) < 1e-3


def test_black_frames_stop_the_arm_and_fail_the_job(kinematics):
    loop, arm, camera, _, normal = _rig(kinematics)
    loop.submit(StartJob(_job(normal)))
    _run(loop, 1.0)
    moving = np.linalg.norm(arm.read_state().joint_velocities_rad_s)
    camera.black = True
    _run(loop, 0.4)
    assert loop.state is EngineState.SERVOING
    # zero command within a frame: after 0.4 s the first-order response (50 ms) has died out
    assert np.linalg.norm(arm.read_state().joint_velocities_rad_s) < 0.01 * moving
    snapshot = _run(loop, 3.0, until={EngineState.FAILED})
    assert snapshot.state is EngineState.FAILED and "lost" in snapshot.reason


def test_second_start_is_refused_and_cancel_aborts(kinematics):
    loop, _, _, _, normal = _rig(kinematics)
    loop.submit(StartJob(_job(normal)))
    loop.step()
    loop.submit(StartJob(_job(normal)))
    loop.step()
    warnings = [e.message for e in loop.publisher.log_entries() if e.level == "WARNING"]
    assert any("refused" in message and "running" in message for message in warnings)
    loop.submit(CancelJob("operator cancelled"))
    assert loop.step().state is EngineState.ABORTED


def test_pick_outside_the_image_is_refused(kinematics):
    loop, _, _, _, _ = _rig(kinematics)
    loop.submit(PickPoint(900.0, 10.0))
    loop.step()
    assert any("outside the image" in e.message for e in loop.publisher.log_entries())


def test_unreachable_model_fails_with_a_reason(kinematics):
    loop, _, _, _, _ = _rig(kinematics)
    far = AppleModel(np.array([2.0, 0.0, 0.4]), RADIUS_M, np.array([1.96, 0.0, 0.4]))
    loop.submit(StartJob(_job(None, apple_model=far)))
    snapshot = loop.step()
    assert snapshot.state is EngineState.FAILED and "unreachable" in snapshot.reason


def test_model_job_moves_to_the_view_pose_first(kinematics):
    loop, arm, camera, apple, normal = _rig(kinematics)
    model = AppleModel(apple, RADIUS_M, apple + RADIUS_M * normal)
    loop.submit(StartJob(_job(None, apple_model=model)))
    snapshot = loop.step()
    assert snapshot.state is EngineState.MOVING_TO_VIEW
    snapshot = _run(loop, 10.0, until={EngineState.ACQUIRING, EngineState.FAILED})
    assert snapshot.state is EngineState.ACQUIRING
    view = camera.camera_pose()
    assert np.linalg.norm(view[:3, 3] - (apple + 0.45 * normal)) < 0.01
    speeds = np.degrees(np.abs(arm.read_state().joint_velocities_rad_s))
    assert np.all(speeds <= 20.0 + 1e-6)


def test_non_finite_features_fail_the_job(kinematics, monkeypatch):
    loop, arm, _, _, normal = _rig(kinematics)
    loop.submit(StartJob(_job(normal)))
    _run(loop, 1.0)
    assert loop.state is EngineState.SERVOING
    import server.runtime.loop as loop_module

    def broken(*_args, **_kwargs):
        raise ValueError("features must be 5 finite numbers")

    monkeypatch.setattr(loop_module, "compute_control", broken)
    snapshot = loop.step()
    assert snapshot.state is EngineState.FAILED and "non-finite" in snapshot.reason
    _run(loop, 0.4)
    assert np.linalg.norm(arm.read_state().joint_velocities_rad_s) < 1e-3


def test_headless_run_on_the_rendered_orchard(kinematics):
    world = load_world("indoor", kinematics)
    run = run_servo(
        world, kinematics, RunOptions(controller=ControllerConfig(), hold_s=0.3, duration_s=5.0)
    )
    summary = run.summary
    assert summary["converged"], summary["reason"]
    assert summary["selected_correct_target"] and summary["identity_switches"] == 0
    assert summary["final_position_error_mm"] < 5.0
    assert summary["final_view_angle_deg"] < 2.0
    assert summary["max_linear_speed_m_s"] <= 0.2
    assert summary["max_deadband_stall_s"] <= 0.5
    assert summary["time_to_converge_s"] <= 2 * summary["straight_line_s"]


def test_joint_command_space_converges_too(kinematics):
    loop, _, camera, apple, normal = _rig(kinematics, loop_config=LoopConfig(command_space="joint"))
    loop.submit(StartJob(_job(normal)))
    snapshot = _run(loop, 8.0, until={EngineState.CONVERGED, EngineState.FAILED})
    assert snapshot.state is EngineState.CONVERGED, snapshot.reason
    assert np.linalg.norm(camera.camera_pose()[:3, 3] - (apple + 0.2 * normal)) < 0.01


class _FrozenArm:
    """Wraps an arm whose reported state stops updating (a lost connection)."""

    def __init__(self, arm):
        self.arm = arm
        self.frozen_state = None

    def __getattr__(self, name):
        return getattr(self.arm, name)

    def read_state(self):
        return self.frozen_state or self.arm.read_state()


def test_stale_arm_state_stops_the_arm_and_fails_the_job(kinematics):
    loop, arm, _, _, normal = _rig(kinematics, wrap_arm=_FrozenArm)
    wrapped = loop.arm
    loop.submit(StartJob(_job(normal)))
    _run(loop, 1.0)
    assert loop.state is EngineState.SERVOING
    wrapped.frozen_state = arm.read_state()
    snapshot = _run(loop, 0.5, until={EngineState.FAILED})
    assert snapshot.state is EngineState.FAILED and "stale" in snapshot.reason
    assert not snapshot.arm_connected
    _run(loop, 0.4)
    assert np.linalg.norm(arm.read_state().joint_velocities_rad_s) < 1e-3


def test_run_cli_records_and_report_draws_the_figure(tmp_path, capsys):
    import json

    from server.cli import main

    record = tmp_path / "run"
    code = main(
        ["run", "--scenario", "indoor", "--json", "--record", str(record), "--hold-s", "0.3"]
    )
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["converged"]
    for key in (
        "converged",
        "state",
        "time_to_converge_s",
        "final_error",
        "final_position_error_mm",
        "final_view_angle_deg",
        "selected_correct_target",
        "identity_switches",
        "track_losses",
        "frames",
        "max_linear_speed_m_s",
        "max_angular_speed_rad_s",
        "wall_time_s",
    ):
        assert key in summary
    assert (record / "figure.png").stat().st_size > 10_000
    assert main(["report", str(record), "--out", str(tmp_path / "again.png")]) == 0
    assert (tmp_path / "again.png").is_file()
    assert main(["report", str(tmp_path)]) == 2
    assert "not a run record" in capsys.readouterr().err
