"""The tracker on every scenario (scripted approach, ground truth from the simulator).

    .venv/bin/python benchmarks/tracker_scenarios.py [--out benchmarks/results] [--repeats 3]

Prints a table and writes ``tracker_scenarios.json`` and ``tracker_scenarios.png`` (errors over
time): for every built-in scenario and then the field scenarios of ``scenarios/field/``,
whether the right apple was selected and in how many cycles, identity switches, lost frames,
median centre and radius error, and the tracking time per frame (p50, p99) beside the
full-image acquisition time. Each scenario runs ``--repeats`` times (the runs are seeded and
score identically); timings are the median over the runs. A reference workload
(`reference_workload`) is timed on every frame next to the tracker: the tracker's p50 over the
reference's is the machine-independent figure, as this shared VM's speed drifts by tens of
percent between identical runs. OpenCV runs on one thread by default (``--threads``), so the
timings are single-core.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import cv2
import matplotlib.pyplot as plt
import numpy as np
from rich.console import Console
from rich.progress import track
from rich.table import Table

from server.bench_render import machine_info
from server.engine.kinematics import MicoKinematics
from server.hardware.mico_description import urdf_xml
from server.scenario import builtin_names, load_world
from server.track_run import run_tracking

COLUMNS = (
    ("selected_correct_target", "right apple"),
    ("cycles_to_select", "cycles"),
    ("identity_switches", "switches"),
    ("frames_on_wrong_apple", "wrong frames"),
    ("lost_frames", "lost"),
    ("centre_err_px_median", "centre px"),
    ("radius_err_pct_median", "radius %"),
    ("ms_per_frame_p50", "track p50 ms"),
    ("ms_per_frame_p99", "track p99 ms"),
    ("acquisition_ms_p50", "acquire p50 ms"),
    ("reference_ms_p50", "reference ms"),
    ("tracking_per_reference", "track / ref"),
)
TIMING_KEYS = (
    "ms_per_frame_p50",
    "ms_per_frame_p99",
    "acquisition_ms_p50",
    "reference_ms_p50",
)


FIELD_DIR = Path(__file__).resolve().parents[1] / "scenarios" / "field"
"""Field scenarios beyond the paper's experiments, benchmarked after the built-ins."""


def scenario_sources() -> list[tuple[str, str]]:
    """(row label, scenario name or path): the built-ins, then the field scenarios."""
    field = [(f"{path.stem} (field)", str(path)) for path in sorted(FIELD_DIR.glob("*.toml"))]
    return [(name, name) for name in builtin_names()] + field


def reference_workload(image_bgr: np.ndarray) -> None:
    """One full-frame colour pass: Lab conversion and a 1-pixel Gaussian blur of the 640 x 480
    frame, the per-pixel work the tracker does on its ROI only."""
    lab = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2LAB)
    cv2.GaussianBlur(lab, (0, 0), 1.0)


def plot_errors(series_by_name: dict[str, dict[str, list]], path: Path) -> None:
    """Centre error (px) and radius error (%) against time for every scenario, with the frames
    the tracker reported LOST marked: where along the approach a tracker drifts or drops out."""
    figure, (centre, radius) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    for name, series in series_by_name.items():
        t = np.asarray(series["t_s"])
        (line,) = centre.plot(t, series["centre_err_px"], label=name, linewidth=1.2)
        radius.plot(t, series["radius_err_pct"], color=line.get_color(), linewidth=1.2)
        lost = np.array([state == "LOST" for state in series["state"]])
        if lost.any():
            centre.plot(
                t[lost],
                np.zeros(lost.sum()),
                "x",
                color=line.get_color(),
                transform=centre.get_xaxis_transform(),
            )
    centre.set_ylabel("centre error (px)")
    centre.set_yscale("log")
    centre.set_title("tracker along the scripted approach (x on the axis: a LOST frame)")
    radius.set_ylabel("radius error (%)")
    radius.set_xlabel("time (s)")
    centre.legend(ncol=4, fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)


def median_timings(runs: list[dict]) -> dict:
    """The first run's summary with each timing replaced by its median over the runs, and the
    tracking p50 over the reference p50."""
    summary = dict(runs[0])
    for key in TIMING_KEYS:
        values = [run[key] for run in runs if run[key] is not None]
        summary[key] = statistics.median(values) if values else None
    tracking, reference = summary["ms_per_frame_p50"], summary["reference_ms_p50"]
    summary["tracking_per_reference"] = tracking / reference if tracking and reference else None
    summary["repeats"] = len(runs)
    return summary


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.2f}"
    return "-" if value is None else str(value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--repeats", type=int, default=3, help="runs per scenario (default 3)")
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1)")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    cv2.setNumThreads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    kinematics = MicoKinematics(urdf_xml())
    summaries = {}
    series = {}
    for name, source in track(scenario_sources(), description="tracking every scenario"):
        runs = [
            run_tracking(load_world(source, kinematics), kinematics, reference=reference_workload)
            for _ in range(args.repeats)
        ]
        summaries[name] = median_timings([run.summary for run in runs])
        series[name] = runs[0].series
    table = Table(title="tracker along the scripted approach, against ground truth")
    table.add_column("scenario")
    for _, title in COLUMNS:
        table.add_column(title, justify="right")
    for name, summary in summaries.items():
        table.add_row(name, *(_cell(summary[key]) for key, _ in COLUMNS))
    Console(width=200).print(table)
    report = {"machine": machine_info(), "opencv_threads": args.threads, "results": summaries}
    (args.out / "tracker_scenarios.json").write_text(json.dumps(report, indent=2) + "\n")
    plot_errors(series, args.out / "tracker_scenarios.png")


if __name__ == "__main__":
    main()
