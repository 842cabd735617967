"""The tracker on every built-in scenario (scripted approach, ground truth from the simulator).

    .venv/bin/python benchmarks/tracker_scenarios.py [--out benchmarks/results]

Prints a table and writes ``tracker_scenarios.json``: per scenario whether the right apple was
selected and in how many cycles, identity switches, lost frames, median centre and radius error,
and the tracking time per frame (p50, p99) beside the full-image acquisition time.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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
)


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.2f}"
    return "-" if value is None else str(value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    kinematics = MicoKinematics(urdf_xml())
    summaries = {}
    for name in track(builtin_names(), description="tracking every scenario"):
        summaries[name] = run_tracking(load_world(name, kinematics), kinematics).summary
    table = Table(title="tracker along the scripted approach, against ground truth")
    table.add_column("scenario")
    for _, title in COLUMNS:
        table.add_column(title, justify="right")
    for name, summary in summaries.items():
        table.add_row(name, *(_cell(summary[key]) for key, _ in COLUMNS))
    Console(width=170).print(table)
    report = {"machine": machine_info(), "results": summaries}
    (args.out / "tracker_scenarios.json").write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
