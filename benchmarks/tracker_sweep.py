"""Tracker robustness sweep: occlusion, wind and specular glare, next to a plain baseline.

    .venv/bin/python benchmarks/tracker_sweep.py [--scenario occlusion] [--out benchmarks/results]

Each point runs the scripted approach of ``orchard-servo track`` twice on the same frames: once
with the paper's tracker (detector + decision matrix + ROI, chain code, RANSAC ellipse) and once
with the baseline (per-frame cv2.HoughCircles, keeping the circle nearest to the last position,
started on the true target). Prints a table, writes ``tracker_sweep.json`` and a figure
``tracker_sweep.png`` (centre error and frames on target against each swept variable).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib.pyplot as plt
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from server.bench_render import machine_info
from server.engine.kinematics import MicoKinematics
from server.hardware.mico_description import urdf_xml
from server.scenario import load_world
from server.track_run import run_baseline, run_tracking

SWEEPS: dict[str, list[tuple[str, list[str]]]] = {
    "occlusion": [
        (f"{fraction:.1f}", [f"target.occlusion={fraction}"])
        for fraction in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
    ],
    "wind_kmh": [
        (f"{mean:g}/{gust:g}", [f"wind.mean_speed_kmh={mean}", f"wind.gust_speed_kmh={gust}"])
        for mean, gust in ((0.0, 0.0), (8.0, 14.0), (16.0, 25.6), (30.0, 45.0))
    ],
    "glare": [
        (f"{specular:g}/{shininess:g}", [f"sun.specular={specular}", f"sun.shininess={shininess}"])
        for specular, shininess in ((0.0, 40.0), (0.8, 28.0), (1.4, 10.0), (2.5, 5.0))
    ],
}
BASE_OVERRIDES = {
    "occlusion": [],
    "wind_kmh": ["target.occlusion=0.0"],
    "glare": ["target.occlusion=0.0"],
}


def run_point(scenario: str, overrides: list[str], kinematics: MicoKinematics) -> dict:
    """Tracker and baseline on one scenario variant."""
    world = load_world(scenario, kinematics, overrides)
    tracker = run_tracking(world, kinematics).summary
    baseline = run_baseline(world, kinematics)
    return {"overrides": overrides, "tracker": tracker, "baseline": baseline}


def print_table(results: dict, console: Console) -> None:
    table = Table(title="tracker vs per-frame HoughCircles baseline")
    for column in (
        "sweep",
        "value",
        "on target",
        "switches",
        "lost",
        "centre px",
        "p50 ms",
        "p99 ms",
        "base on target",
        "base switches",
        "base centre px",
    ):
        table.add_column(column, justify="right")
    for sweep, points in results.items():
        for value, point in points.items():
            t, b = point["tracker"], point["baseline"]
            table.add_row(
                sweep,
                value,
                f"{t['frames_on_target']}/{t['frames']}",
                str(t["identity_switches"]),
                str(t["lost_frames"]),
                _fmt(t["centre_err_px_median"]),
                _fmt(t["ms_per_frame_p50"]),
                _fmt(t["ms_per_frame_p99"]),
                f"{b['frames_on_target']}/{b['frames']}",
                str(b["identity_switches"]),
                _fmt(b["centre_err_px_median"]),
            )
    console.print(table)


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def plot(results: dict, path: Path) -> None:
    """Centre error and share of frames on the target against each swept variable."""
    figure, axes = plt.subplots(2, len(results), figsize=(4.2 * len(results), 6.5), squeeze=False)
    for column, (sweep, points) in enumerate(results.items()):
        labels = list(points)
        for who, style in (("tracker", "o-"), ("baseline", "s--")):
            errors = [points[v][who]["centre_err_px_median"] or float("nan") for v in labels]
            share = [points[v][who]["frames_on_target"] / points[v][who]["frames"] for v in labels]
            axes[0][column].plot(labels, errors, style, label=who)
            axes[1][column].plot(labels, share, style, label=who)
        axes[0][column].set_title(sweep)
        axes[0][column].set_ylabel("median centre error (px)")
        axes[0][column].set_yscale("log")
        axes[1][column].set_ylabel("frames on the target")
        axes[1][column].set_ylim(0, 1.05)
        axes[1][column].set_xlabel(sweep)
        axes[0][column].legend()
    figure.tight_layout()
    figure.savefig(path, dpi=90)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="occlusion", help="base scenario")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    kinematics = MicoKinematics(urdf_xml())
    console = Console(width=170)
    results: dict[str, dict] = {}
    total = sum(len(points) for points in SWEEPS.values())
    with Progress(console=console) as progress:
        task = progress.add_task("sweeping", total=total)
        for sweep, points in SWEEPS.items():
            results[sweep] = {}
            for value, overrides in points:
                progress.update(task, description=f"{sweep} = {value}")
                all_overrides = [*BASE_OVERRIDES[sweep], *overrides]
                results[sweep][value] = run_point(args.scenario, all_overrides, kinematics)
                progress.advance(task)
    print_table(results, console)
    report = {"scenario": args.scenario, "machine": machine_info(), "results": results}
    (args.out / "tracker_sweep.json").write_text(json.dumps(report, indent=2) + "\n")
    plot(results, args.out / "tracker_sweep.png")
    console.print(f"wrote {args.out / 'tracker_sweep.json'} and {args.out / 'tracker_sweep.png'}")


if __name__ == "__main__":
    main()
