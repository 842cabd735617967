"""The paper's experiments reproduced in simulation: every built-in scenario over N seeds.

    .venv/bin/python benchmarks/paper_experiments.py [--seeds 20] [--jobs 2] [--out DIR]

For each scenario and seed, one servo job with the adaptive law (and the secondary task), and
beside it the same run with the paper's fixed-gain law, and with the adaptive law but no
secondary task. Prints a table and writes ``paper_experiments.json`` (every run's summary and
the aggregates) and one figure per scenario (the first seed's run) under ``figures/``.
Also runs the occlusion scenario at 0.5 and 0.6 of the outline hidden.
"""

from __future__ import annotations

import argparse
import json
import statistics
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from server.bench_render import machine_info
from server.scenario import ScenarioError

LAWS = {
    "adaptive": {},
    "fixed": {"fixed_gain": 0.5},
    "adaptive-no-secondary": {"secondary_task": False},
}
EXTRA_CASES = (
    ("occlusion@0.5", "occlusion", ["target.occlusion=0.5"]),
    ("occlusion@0.6", "occlusion", ["target.occlusion=0.6"]),
)


def _one(case: str, scenario: str, overrides: list[str], seed: int, law: str, figure_dir):
    """Run one job in a worker process; returns its summary (and draws a figure if asked)."""
    from server.engine.controller import ControllerConfig
    from server.engine.kinematics import MicoKinematics
    from server.hardware.mico_description import urdf_xml
    from server.report import draw_report
    from server.scenario import load_world
    from server.servo_run import RunOptions, run_servo, save_record

    kinematics = MicoKinematics(urdf_xml())
    world = load_world(scenario, kinematics, [*overrides, f"seed={seed}"])
    options = RunOptions(controller=ControllerConfig(**LAWS[law]), duration_s=12.0)
    run = run_servo(world, kinematics, options)
    summary = dict(run.summary, case=case)
    if figure_dir is not None:
        record = Path(figure_dir) / f"{case}-{law}"
        save_record(run, record)
        draw_report(record, Path(figure_dir) / f"{case}-{law}.png")
    return summary


def _aggregate(runs: list[dict]) -> dict:
    """Success is convergence on the right apple (converging onto a neighbour is a failure)."""
    converged = [r for r in runs if r["converged"] and r["selected_correct_target"]]

    def median(key, rows):
        values = [r[key] for r in rows if r[key] is not None]
        return statistics.median(values) if values else None

    return {
        "runs": len(runs),
        "success_rate": len(converged) / len(runs) if runs else 0.0,
        "time_to_converge_s_median": median("time_to_converge_s", converged),
        "straight_line_s": median("straight_line_s", runs),
        "final_error_median": median("final_error", converged),
        "final_position_error_mm_median": median("final_position_error_mm", converged),
        "final_position_error_mm_max": max(
            (r["final_position_error_mm"] for r in converged), default=None
        ),
        "final_view_angle_deg_median": median("final_view_angle_deg", converged),
        "hold_position_rms_mm_median": median("hold_position_rms_mm", converged),
        "hold_oscillation_mm_median": median("hold_oscillation_mm", converged),
        "max_linear_speed_m_s": max((r["max_linear_speed_m_s"] for r in runs), default=None),
        "max_angular_speed_rad_s": max((r["max_angular_speed_rad_s"] for r in runs), default=None),
        "max_deadband_stall_s": max((r["max_deadband_stall_s"] for r in runs), default=None),
        "identity_switches": sum(r["identity_switches"] for r in runs),
        "wrong_target_runs": sum(1 for r in runs if not r["selected_correct_target"]),
        "failure_reasons": sorted({r["reason"] for r in runs if not r["converged"]}),
        "converged_on_wrong_apple": sum(
            1 for r in runs if r["converged"] and not r["selected_correct_target"]
        ),
    }


def _fmt(value, digits=2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


MARKDOWN_COLUMNS = (
    ("success_rate", "success", lambda v: f"{v:.0%}"),
    ("time_to_converge_s_median", "t converge s (median)", lambda v: _fmt(v)),
    ("straight_line_s", "straight line s", lambda v: _fmt(v)),
    ("final_position_error_mm_median", "position err mm (median)", lambda v: _fmt(v, 1)),
    ("final_position_error_mm_max", "position err mm (max)", lambda v: _fmt(v, 1)),
    ("final_view_angle_deg_median", "view angle deg", lambda v: _fmt(v, 1)),
    ("hold_position_rms_mm_median", "hold RMS mm", lambda v: _fmt(v, 1)),
    ("max_linear_speed_m_s", "max v m/s", lambda v: _fmt(v, 3)),
    ("max_angular_speed_rad_s", "max w rad/s", lambda v: _fmt(v, 2)),
    ("max_deadband_stall_s", "deadband stall s", lambda v: _fmt(v)),
    ("wrong_target_runs", "wrong apple", str),
)


def markdown_table(aggregates: dict) -> str:
    """The aggregates as a Markdown table (one row per case and law)."""
    header = "| case / law | runs | " + " | ".join(c[1] for c in MARKDOWN_COLUMNS) + " |"
    rule = "|" + "---|" * (len(MARKDOWN_COLUMNS) + 2)
    rows = [
        f"| {key} | {a['runs']} | " + " | ".join(f(a[k]) for k, _, f in MARKDOWN_COLUMNS) + " |"
        for key, a in aggregates.items()
        if a["runs"]
    ]
    return "\n".join([header, rule, *rows]) + "\n"


def _run_all(cases, laws, seeds: int, baseline_seeds: int, jobs: int, out: Path) -> list[dict]:
    """Every job's summary; a seed whose world cannot be built (about one in twenty of the
    cluttered scenarios beyond seed 27) is skipped with a warning, its case one run short."""
    figure_dir = out / "figures"
    figure_dir.mkdir(parents=True, exist_ok=True)
    tasks = [
        (case, scenario, overrides, seed, law, str(figure_dir) if seed == 0 else None)
        for case, scenario, overrides in cases
        for law in laws
        for seed in range(seeds if law == "adaptive" else baseline_seeds)
    ]
    results: list[dict] = []
    with Progress(console=Console(stderr=True)) as progress, ProcessPoolExecutor(jobs) as pool:
        bar = progress.add_task("servo runs", total=len(tasks))
        futures = [pool.submit(_one, *task) for task in tasks]
        for future in as_completed(futures):
            try:
                results.append(future.result())
            except ScenarioError as error:
                progress.console.print(f"[yellow]skipped, the world cannot be built:[/] {error}")
            progress.advance(bar)
    return results


def _law_key(row: dict) -> str:
    if row["law"] == "fixed":
        return "fixed"
    return "adaptive" if row["secondary_task"] else "adaptive-no-secondary"


def _print_table(aggregates: dict, seeds: int) -> None:
    table = Table(title=f"servo runs over {seeds} seeds (simulated time)")
    for column in ("case / law", "runs", *(c[1] for c in MARKDOWN_COLUMNS)):
        table.add_column(column)
    for key, a in aggregates.items():
        if a["runs"]:
            table.add_row(key, str(a["runs"]), *(f(a[k]) for k, _, f in MARKDOWN_COLUMNS))
    Console().print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument(
        "--baseline-seeds", type=int, help="seeds for the comparison laws (default: --seeds)"
    )
    parser.add_argument("--jobs", type=int, default=2, help="worker processes")
    parser.add_argument("--laws", default=",".join(LAWS), help="comma-separated subset")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument(
        "--from-json", type=Path, help="re-aggregate the runs of an earlier result, run nothing"
    )
    args = parser.parse_args()
    from server.scenario import builtin_names

    cases = [(name, name, []) for name in builtin_names()] + list(EXTRA_CASES)
    laws = args.laws.split(",")
    baseline_seeds = args.seeds if args.baseline_seeds is None else args.baseline_seeds
    if args.from_json is not None:
        earlier = json.loads(args.from_json.read_text())
        results, seeds, machine = earlier["runs"], earlier["seeds"], earlier["machine"]
    else:
        results = _run_all(cases, laws, args.seeds, baseline_seeds, args.jobs, args.out)
        seeds, machine = args.seeds, machine_info()
    for row in results:
        row["law_key"] = _law_key(row)
    aggregates = {
        f"{case}/{law}": _aggregate(
            [r for r in results if r["case"] == case and r["law_key"] == law]
        )
        for case, _, _ in cases
        for law in laws
    }
    _print_table(aggregates, seeds)
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / "paper_experiments.json"
    out.write_text(
        json.dumps(
            {
                "machine": machine,
                "seeds": seeds,
                "baseline_seeds": baseline_seeds,
                "aggregates": aggregates,
                "runs": sorted(results, key=lambda r: (r["case"], r["law_key"], r["seed"])),
            },
            indent=1,
        )
    )
    (args.out / "paper_experiments.md").write_text(markdown_table(aggregates))
    print(f"wrote {out} and paper_experiments.md")


if __name__ == "__main__":
    main()
