"""Load: stream and video viewers and a polling planner while a job runs on the live server.

    .venv/bin/python benchmarks/load.py [--viewers 20] [--seconds 15] [--out benchmarks/results]

Starts the server (simulated arm and orchard, real time) on a free loopback port, then
``--viewers`` state-stream WebSockets, ``--viewers`` MJPEG video viewers and a planner polling
``/status`` at 20 Hz, and an operator who takes the lease (heartbeat at 5 Hz) and starts a job.
Prints and writes ``load.json``: the control stage's period and jitter (p50, p99) under load
beside the same figures measured just before the load starts (the baseline), whether the job
converged, the API latency (p50, p99) and the per-viewer message and frame rates.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import websockets
from rich.console import Console

from server.api.app import ServerSettings
from server.bench_render import machine_info
from server.runtime.host import HostSettings
from server.runtime.loop import CONTROL_PERIOD_S
from server.testing import free_port, serve_in_background


def _periods_stats(periods_s: list[float]) -> dict:
    periods_ms = np.asarray(periods_s) * 1e3
    jitter = np.abs(periods_ms - CONTROL_PERIOD_S * 1e3)
    return {
        "ticks": len(periods_ms),
        "period_ms_p50": float(np.percentile(periods_ms, 50)),
        "period_ms_p99": float(np.percentile(periods_ms, 99)),
        "jitter_ms_p50": float(np.percentile(jitter, 50)),
        "jitter_ms_p99": float(np.percentile(jitter, 99)),
        "rate_hz": float(1e3 / np.mean(periods_ms)),
    }


async def _stream_viewer(base_ws: str, token: str, stop: asyncio.Event, counts: list) -> None:
    async with websockets.connect(f"{base_ws}/api/v1/stream?token={token}") as ws:
        n = 0
        while not stop.is_set():
            message = json.loads(await ws.recv())
            n += message["type"] == "snapshot"
        counts.append(n)


async def _video_viewer(base: str, token: str, stop: asyncio.Event, counts: list) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    frames = 0
    async with (
        httpx.AsyncClient(timeout=None) as client,
        client.stream("GET", f"{base}/api/v1/video.mjpeg", headers=headers) as response,
    ):
        async for chunk in response.aiter_bytes():
            frames += chunk.count(b"X-Frame-Seq:")
            if stop.is_set():
                break
    counts.append(frames)


async def _planner(base: str, token: str, stop: asyncio.Event, latencies_ms: list) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(timeout=5) as client:
        while not stop.is_set():
            started = time.perf_counter()
            response = await client.get(f"{base}/api/v1/status", headers=headers)
            latencies_ms.append((time.perf_counter() - started) * 1e3)
            response.raise_for_status()
            await asyncio.sleep(max(0.0, 0.05 - (time.perf_counter() - started)))


async def _operator(base: str, token: str, stop: asyncio.Event, outcome: dict) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(timeout=5) as client:
        (await client.post(f"{base}/api/v1/lease", headers=headers)).raise_for_status()
        job = await client.post(
            f"{base}/api/v1/jobs", json={"inspection_distance_m": 0.2}, headers=headers
        )
        job.raise_for_status()
        job_id = job.json()["id"]
        started = time.monotonic()
        while not stop.is_set():
            await client.post(f"{base}/api/v1/lease/heartbeat", headers=headers)
            state = (await client.get(f"{base}/api/v1/jobs/{job_id}", headers=headers)).json()
            outcome.update(job_state=state["state"], reason=state["reason"])
            if state["state"] == "succeeded" and "converged_after_s" not in outcome:
                outcome["converged_after_s"] = time.monotonic() - started
            await asyncio.sleep(0.2)


async def _load(base: str, tokens: dict, viewers: int, seconds: float) -> dict:
    base_ws = base.replace("http://", "ws://")
    stop = asyncio.Event()
    stream_counts, video_counts, latencies, outcome = [], [], [], {}
    tasks = [
        asyncio.create_task(_stream_viewer(base_ws, tokens["observer"], stop, stream_counts))
        for _ in range(viewers)
    ]
    tasks += [
        asyncio.create_task(_video_viewer(base, tokens["observer"], stop, video_counts))
        for _ in range(viewers)
    ]
    tasks.append(asyncio.create_task(_planner(base, tokens["planner"], stop, latencies)))
    tasks.append(asyncio.create_task(_operator(base, tokens["operator"], stop, outcome)))
    await asyncio.sleep(seconds)
    stop.set()
    await asyncio.wait(tasks, timeout=10)
    return {
        "viewers": viewers,
        "seconds": seconds,
        "stream_snapshots_per_s": [n / seconds for n in stream_counts],
        "video_frames_per_s": [n / seconds for n in video_counts],
        "status_latency_ms_p50": float(np.percentile(latencies, 50)),
        "status_latency_ms_p99": float(np.percentile(latencies, 99)),
        "status_requests": len(latencies),
        **outcome,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--viewers", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--baseline-seconds", type=float, default=5.0)
    parser.add_argument("--scenario", default="indoor")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    console = Console()
    data_dir = Path(tempfile.mkdtemp(prefix="orchard-load-"))
    settings = ServerSettings(
        port=free_port(), data_dir=data_dir, engine=HostSettings(scenario=args.scenario)
    )
    with serve_in_background(settings) as (base, tokens, app):
        report = _measure(app, base, tokens, args, console)
    summary = {k: v for k, v in report.items() if not isinstance(v, list)}
    console.print(summary)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "load.json").write_text(json.dumps(report, indent=2))


def _measure(app, base: str, tokens: dict, args, console: Console) -> dict:
    admin = {"Authorization": f"Bearer {tokens['admin']}"}
    for role in ("observer", "planner"):
        created = httpx.post(f"{base}/api/v1/tokens", json={"role": role}, headers=admin)
        tokens[role] = created.json()["token"]
    runner = app.state.host.runner
    console.print(f"baseline: {args.baseline_seconds:.0f} s of the idle engine")
    time.sleep(args.baseline_seconds)
    baseline = _periods_stats(list(runner.periods_s))
    mark = len(runner.periods_s)
    console.print(f"load: {args.viewers} stream + {args.viewers} video viewers, a planner, a job")
    result = asyncio.run(_load(base, tokens, args.viewers, args.seconds))
    loaded = _periods_stats(list(runner.periods_s)[mark:])
    return {
        "machine": machine_info(),
        "baseline_control": baseline,
        "loaded_control": loaded,
        "jitter_p99_ratio": loaded["jitter_ms_p99"] / max(baseline["jitter_ms_p99"], 1e-9),
        **result,
        "stream_snapshots_per_s_min": min(result["stream_snapshots_per_s"], default=0.0),
        "video_frames_per_s_min": min(result["video_frames_per_s"], default=0.0),
    }


if __name__ == "__main__":
    main()
