"""Frames displayed per second and capture-to-display latency in the browser (the dashboard in
headless Chromium on loopback, simulated arm and orchard, the plots updating at 10 Hz).

    .venv/bin/python benchmarks/dashboard.py [--seconds 10] [--repeats 3] [--out benchmarks/results]

Latency: the frame's capture stamp (engine clock) against the time it is drawn, with the
browser-to-engine clock offset estimated as the smallest (receive time - tick time) over the
state stream's snapshots (so it slightly underestimates). Prints the median over the repeats
and writes ``dashboard.json``. Targets: >= 15 frames/s, p95 <= 150 ms.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from playwright.sync_api import sync_playwright
from rich.console import Console

from server.api.app import ServerSettings
from server.bench_render import machine_info
from server.runtime.host import HostSettings
from server.testing import CHROMIUM_ARGS, free_port, serve_in_background


def measure_once(browser, base: str, token: str, seconds: float) -> dict:
    page = browser.new_page(viewport={"width": 1024, "height": 768})
    page.goto(f"{base}/")
    page.fill("#token", token)
    page.click("#signin-form button[type=submit]")
    page.wait_for_function("window.orchardMetrics.framesShown > 5", timeout=30_000)
    shown_before = page.evaluate("window.orchardMetrics.framesShown")
    started = time.monotonic()
    time.sleep(seconds)
    shown = page.evaluate("window.orchardMetrics.framesShown") - shown_before
    elapsed = time.monotonic() - started
    latencies = page.evaluate(f"window.orchardMetrics.latenciesMs.slice(-{max(shown, 1)})")
    page.close()
    return {
        "frames_per_s": shown / elapsed,
        "latency_ms_p50": float(np.percentile(latencies, 50)),
        "latency_ms_p95": float(np.percentile(latencies, 95)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("needs Debian's chromium (apt-get install chromium)")
    settings = ServerSettings(
        port=free_port(),
        data_dir=Path(tempfile.mkdtemp(prefix="orchard-dash-")),
        engine=HostSettings(scenario="indoor", view3d=False),
    )
    with (
        serve_in_background(settings) as (base, tokens, _),
        sync_playwright() as playwright,
    ):
        browser = playwright.chromium.launch(executable_path=chromium, args=list(CHROMIUM_ARGS))
        runs = [
            measure_once(browser, base, tokens["operator"], args.seconds)
            for _ in range(args.repeats)
        ]
        browser.close()
    result = {
        "machine": machine_info(),
        "runs": runs,
        **{key: statistics.median(r[key] for r in runs) for key in runs[0]},
    }
    Console().print(result)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "dashboard.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
