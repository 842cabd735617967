"""End to end on the simulator: the tracker follows the target of a scenario along a scripted
approach, judged by the renderer's ground truth; and the CLI's JSON outputs."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from server.cli import main
from server.engine.kinematics import MicoKinematics
from server.hardware.mico_description import urdf_xml
from server.scenario import load_world
from server.track_run import ApproachScript, identify, run_tracking


@pytest.fixture(scope="module")
def kinematics() -> MicoKinematics:
    return MicoKinematics(urdf_xml())


def test_tracker_follows_the_target_along_an_approach(kinematics) -> None:
    world = load_world("indoor", kinematics)
    run = run_tracking(world, kinematics, ApproachScript(approach_s=1.5, hold_s=0.2))
    summary = run.summary
    assert summary["selected_correct_target"]
    assert summary["identity_switches"] == 0
    assert summary["frames_on_wrong_apple"] == 0
    assert 2 <= summary["cycles_to_select"] <= 5
    assert summary["frames_tracked"] >= summary["frames"] - 5
    assert summary["centre_err_px_median"] < 1.0
    assert summary["radius_err_pct_median"] < 2.0


def test_a_diseased_apple_in_shade_is_fitted_to_its_outline(kinematics) -> None:
    """`disease`: dark patches on the rim and a shaded side whose chroma is too low for the
    generic fruit colour; the fit must still follow the true outline (the renderer's ground
    truth) to within a pixel (it was 1.6 px off, towards the lit side, before the target's
    membership used warm saturation)."""
    world = load_world("disease", kinematics)
    run = run_tracking(world, kinematics, ApproachScript(approach_s=1.5, hold_s=0.2))
    summary = run.summary
    assert summary["selected_correct_target"] and summary["identity_switches"] == 0
    assert summary["centre_err_px_median"] < 1.0
    assert summary["radius_err_pct_median"] < 1.0


def test_identify_matches_the_nearest_true_apple(kinematics) -> None:
    from server.clock import ManualClock
    from server.hardware.simulation import build_rig

    world = load_world("outdoor-wind", kinematics)
    rig = build_rig(world, kinematics, ManualClock())
    truth = rig.camera.render_at(0.0, rig.camera_pose()).truth
    for apple in truth.apples:
        if apple.ellipse_px is not None and apple.in_view:
            assert identify(apple.ellipse_px, truth) == apple.apple_id


def test_detect_cli_prints_candidates_per_file(tmp_path, capsys) -> None:
    image = np.full((300, 400, 3), (40, 120, 50), np.uint8)
    cv2.circle(image, (150, 140), 40, (30, 40, 200), -1, cv2.LINE_AA)
    path = tmp_path / "one-apple.png"
    cv2.imwrite(str(path), image)
    assert main(["detect", str(path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    (cx, cy, r, score), *_ = result["one-apple.png"]
    assert abs(cx - 150) < 2 and abs(cy - 140) < 2 and abs(r - 40) < 3 and 0 < score <= 1


def test_detect_cli_reports_unreadable_files(tmp_path, capsys) -> None:
    path = tmp_path / "not-an-image.png"
    path.write_text("hello")
    assert main(["detect", str(path), "--json"]) == 1
    assert "cannot read" in capsys.readouterr().err
