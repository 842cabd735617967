"""First frames of every built-in scenario, and a contact sheet of them, for the README.

    python benchmarks/snapshots.py --out docs/img

Writes ``snapshot-<name>.jpg`` (the camera's first frame), ``snapshot-<name>-truth.jpg`` (with the
true ellipses: target green, others yellow, each with its visible fraction) and
``scenarios.jpg`` (all first frames side by side, labelled).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from rich.progress import track

from server.clock import ManualClock
from server.engine.kinematics import MicoKinematics
from server.hardware.mico_description import urdf_xml
from server.hardware.simulation import build_rig
from server.scenario import builtin_names, load_world
from server.visualise import draw_label, draw_truth

TILE_PX = (320, 240)
COLUMNS = 4


def first_frame(name: str, kinematics: MicoKinematics):
    """The scenario's first frame and its world."""
    world = load_world(name, kinematics)
    rig = build_rig(world, kinematics, ManualClock())
    return rig.camera.render_at(0.0, rig.camera_pose()), world


def contact_sheet(tiles: list[np.ndarray]) -> np.ndarray:
    """Tiles in rows of COLUMNS, padded with black."""
    blank = np.zeros_like(tiles[0])
    padded = tiles + [blank] * (-len(tiles) % COLUMNS)
    rows = [np.hstack(padded[i : i + COLUMNS]) for i in range(0, len(padded), COLUMNS)]
    return np.vstack(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img"), help="output folder")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    kinematics = MicoKinematics(urdf_xml())
    tiles = []
    for name in track(builtin_names(), description="rendering first frames"):
        frame, world = first_frame(name, kinematics)
        cv2.imwrite(str(args.out / f"snapshot-{name}.jpg"), frame.image_bgr)
        truth = draw_truth(frame.image_bgr, frame.truth, world.target_id)
        cv2.imwrite(str(args.out / f"snapshot-{name}-truth.jpg"), truth)
        tile = cv2.resize(frame.image_bgr, TILE_PX, interpolation=cv2.INTER_AREA)
        draw_label(tile, name, 8, 20, (255, 255, 255))
        tiles.append(tile)
    cv2.imwrite(str(args.out / "scenarios.jpg"), contact_sheet(tiles))
    print(f"wrote {len(tiles)} snapshots and {args.out / 'scenarios.jpg'}")


if __name__ == "__main__":
    main()
