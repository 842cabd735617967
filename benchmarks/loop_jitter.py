"""Live mode: the control stage's period and its jitter while a servo job runs in real time.

    .venv/bin/python benchmarks/loop_jitter.py [--scenario indoor] [--seconds 10] [--out DIR]

The simulated Mico and Xtion run on the wall clock, the loop in its two real-time threads
(vision rendering and tracking at camera rate, control at 100 Hz). Prints the period's median
and p99, the jitter |period - 10 ms| (p50, p99, max) and writes ``loop_jitter.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import track

from server.bench_render import machine_info
from server.clock import WallClock
from server.engine.kinematics import MicoKinematics
from server.hardware.mico_description import urdf_xml
from server.hardware.simulation import build_rig
from server.runtime.loop import (
    CONTROL_PERIOD_S,
    RealtimeRunner,
    StartJob,
)
from server.scenario import load_world
from server.servo_run import RunOptions, job_for, loop_on_rig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="indoor")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    kinematics = MicoKinematics(urdf_xml())
    world = load_world(args.scenario, kinematics)
    clock = WallClock()
    rig = build_rig(world, kinematics, clock)
    loop = loop_on_rig(rig, vision_latency_s=0.0)
    runner = RealtimeRunner(loop)
    runner.start()
    loop.submit(StartJob(job_for(world, RunOptions())))
    for _ in track(range(round(args.seconds * 10)), description="live loop", transient=True):
        time.sleep(0.1)
    state = loop.state.value
    runner.close()
    periods_ms = np.asarray(runner.periods_s) * 1e3
    jitter_ms = np.abs(periods_ms - CONTROL_PERIOD_S * 1e3)
    result = {
        "machine": machine_info(),
        "scenario": args.scenario,
        "seconds": args.seconds,
        "ticks": len(periods_ms),
        "final_state": state,
        "period_ms_p50": float(np.percentile(periods_ms, 50)),
        "period_ms_p99": float(np.percentile(periods_ms, 99)),
        "jitter_ms_p50": float(np.percentile(jitter_ms, 50)),
        "jitter_ms_p99": float(np.percentile(jitter_ms, 99)),
        "jitter_ms_max": float(np.max(jitter_ms)),
        "control_thread_realtime_priority": runner.realtime_priority,
        "gil_switch_interval_s": sys.getswitchinterval(),
        "frames_rendered": rig.camera.frames_produced,
        "frames_dropped": rig.camera.frames_dropped,
    }
    Console().print(result)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "loop_jitter.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
