"""The dashboard in headless Chromium (Playwright driving Debian's chromium) against the live
server on the simulated arm and orchard: sign in, frames arrive, tap an apple, Start leads to
SERVOING and CONVERGED, STOP halts, plots and logs update, an observer sees no Start button.
Screenshots of each step go to artifacts/screenshots/; the frame rate and the capture-to-display
latency seen in the browser go to artifacts/dashboard_metrics.json (measured, not asserted:
speed targets live in benchmarks)."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import httpx
import pytest

from server.api.app import ServerSettings
from server.runtime.host import HostSettings
from server.testing import CHROMIUM_ARGS, free_port, serve_in_background

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
DASHBOARD_DEADMAN_S = 2.0
"""The deadman for the browser's lease (the server's default is 0.5 s). With the machine's cores
busy (a shared CI runner; reproduced with three busy loops beside the test), headless Chromium's
200 ms heartbeat arrived more than 0.5 s apart and the deadman failed the job mid-servo, as it
must for a tablet that vanished; these tests are about the operator's flow, and the deadman's own
behaviour is tested with the API in test_server.py."""
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

if CHROMIUM is None:
    if os.environ.get("CI") == "true":
        pytest.fail("CI=true but no chromium: `make test` installs Debian's chromium as root")
    pytest.skip(
        "no chromium on this machine (install Debian's chromium, e.g. `make test` as root)",
        allow_module_level=True,
    )

sync_api = pytest.importorskip("playwright.sync_api")


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    settings = ServerSettings(
        port=free_port(),
        data_dir=tmp_path_factory.mktemp("dash"),
        engine=HostSettings(scenario="indoor", deadman_s=DASHBOARD_DEADMAN_S),
    )
    with serve_in_background(settings) as (base, tokens, _):
        created = httpx.post(
            f"{base}/api/v1/tokens",
            json={"role": "observer"},
            headers={"Authorization": f"Bearer {tokens['admin']}"},
        )
        tokens["observer"] = created.json()["token"]
        yield base, tokens


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
        yield launched
        launched.close()


def _shot(page, name: str) -> None:
    (ARTIFACTS / "screenshots").mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "screenshots" / f"{name}.png"))


def _sign_in(browser, base: str, token: str):
    page = browser.new_page(viewport={"width": 1024, "height": 768})
    page.goto(f"{base}/")
    page.fill("#token", token)
    page.click("#signin-form button[type=submit]")
    page.wait_for_selector("#main:not([hidden])", timeout=10_000)
    return page


def _engine_state(page) -> str:
    return page.inner_text("#engine-state")


def test_operator_flow_end_to_end(live, browser):
    base, tokens = live
    page = _sign_in(browser, base, tokens["operator"])
    _shot(page, "1-signed-in")
    page.wait_for_function("window.orchardMetrics.framesShown > 10", timeout=20_000)
    _shot(page, "2-frames")

    page.wait_for_function(
        "(window.orchardMetrics.lastStatus?.candidates || []).length > 0", timeout=20_000
    )
    candidate = page.evaluate("window.orchardMetrics.lastStatus.candidates[0]")
    page.click("#lease-take")
    page.wait_for_function("window.orchardMetrics.lastStatus?.lease.holder !== null", timeout=5_000)
    box = page.locator("#camera").bounding_box()
    scale = min(box["width"] / 640, box["height"] / 480)
    page.mouse.click(
        box["x"] + (box["width"] - 640 * scale) / 2 + candidate["x"] * scale,
        box["y"] + (box["height"] - 480 * scale) / 2 + candidate["y"] * scale,
    )
    headers = {"Authorization": f"Bearer {tokens['operator']}"}
    deadline = time.monotonic() + 5
    selected = []
    while not selected and time.monotonic() < deadline:
        logs = httpx.get(f"{base}/api/v1/logs?q=operator%20selected", headers=headers).json()
        selected = logs["logs"]
        time.sleep(0.2)
    assert selected, "the tap did not reach the server as a selection"
    _shot(page, "3-selected")

    page.click("#start")
    page.wait_for_function(
        "['SERVOING', 'CONVERGED'].includes(document.querySelector('#engine-state').textContent)",
        timeout=15_000,
    )
    _shot(page, "4-servoing")
    try:
        page.wait_for_function(
            "document.querySelector('#engine-state').textContent === 'CONVERGED'", timeout=40_000
        )
    except sync_api.TimeoutError:
        status = httpx.get(f"{base}/api/v1/status", headers=headers).json()
        logs = httpx.get(f"{base}/api/v1/logs?limit=15", headers=headers).json()["logs"]
        _shot(page, "5-not-converged")
        pytest.fail(
            f"no CONVERGED within 40 s: engine {status['engine_state']} ({status['engine_reason']})"
            f"; last logs: {[entry['message'] for entry in logs]}"
        )
    _shot(page, "5-converged")
    traces = page.locator("#plot-error .scatterlayer .trace").count()
    assert traces >= 5, "the error plot has no traces"
    assert page.locator("#log-lines li").count() > 0

    page.keyboard.press("Escape")
    page.wait_for_function(
        "document.querySelector('#engine-state').textContent === 'ABORTED'", timeout=5_000
    )
    _shot(page, "6-stopped")
    status = httpx.get(f"{base}/api/v1/status", headers=headers).json()
    assert "STOP" in status["engine_reason"]

    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:  # the run's record and figure are written as it ends
        runs = httpx.get(f"{base}/api/v1/runs", headers=headers).json()["runs"]
        if runs and runs[0]["state"] != "running":
            break
        time.sleep(0.3)
    page.evaluate("loadRuns()")
    page.wait_for_selector("#run-list button", timeout=15_000)
    page.click("#run-list button")
    page.wait_for_selector("#run-detail img", timeout=15_000)
    page.wait_for_selector("#replay-plot .main-svg", timeout=15_000)
    slider = page.locator("#run-detail input[type=range]")
    last = int(slider.get_attribute("max"))
    slider.evaluate(f"(s) => {{ s.value = {last}; s.dispatchEvent(new Event('input')); }}")
    page.wait_for_function(
        "document.getElementById('replay-plot').layout.shapes[0].x0 > 1.0", timeout=5_000
    )
    _shot(page, "6b-replay")

    metrics = page.evaluate(
        "(() => { const m = window.orchardMetrics; return {frames: m.framesShown,"
        " latencies: m.latenciesMs.slice()}; })()"
    )
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "dashboard_metrics.json").write_text(json.dumps(metrics))
    page.close()


@pytest.mark.parametrize("size", [(1024, 768), (1280, 800)])
def test_main_view_fits_a_landscape_tablet_without_scrolling(live, browser, size):
    base, tokens = live
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.goto(f"{base}/")
    page.fill("#token", tokens["observer"])
    page.click("#signin-form button[type=submit]")
    page.wait_for_selector("#main:not([hidden])")
    page.wait_for_function("window.orchardMetrics.framesShown > 2", timeout=20_000)
    overflow = page.evaluate("document.scrollingElement.scrollHeight - window.innerHeight")
    assert overflow <= 0, f"the main view scrolls by {overflow} px at {size}"
    small = page.evaluate(
        "[...document.querySelectorAll('button')].filter(b => b.offsetParent !== null"
        " && (b.offsetHeight < 48 || b.offsetWidth < 48)).map(b => b.textContent)"
    )
    assert not small, f"touch targets under 48 px: {small}"
    _shot(page, f"9-main-{size[0]}x{size[1]}")
    page.close()


def test_observer_sees_no_start_button_but_stop(live, browser):
    base, tokens = live
    page = _sign_in(browser, base, tokens["observer"])
    assert not page.locator("#start").is_visible()
    assert page.locator("#stop").is_visible()
    _shot(page, "7-observer")
    page.close()


def test_3d_view_draws_the_arm(live, browser):
    base, tokens = live
    page = _sign_in(browser, base, tokens["observer"])
    page.click("#tab-3d")
    frame = page.frame_locator("#view3d")
    canvas = frame.locator("canvas").first
    canvas.wait_for(timeout=20_000)
    time.sleep(4)  # WebGL needs a few seconds of real time before it draws
    _shot(page, "8-3d-view")
    png = canvas.screenshot()
    import cv2
    import numpy as np

    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert image is not None and float(image.std()) > 5.0, "the 3-D canvas is blank"
    page.close()


def test_wrong_token_is_refused(live, browser):
    base, _ = live
    page = browser.new_page()
    page.goto(f"{base}/")
    page.fill("#token", "not-a-token")
    page.click("#signin-form button[type=submit]")
    page.wait_for_function("document.querySelector('#signin-error').textContent.length > 0")
    assert "unknown" in page.inner_text("#signin-error")
    page.close()


def test_decision_overlay_blends_d_over_the_camera_image(live, browser):
    """Ticking D paints the decision matrix over the video: where D exceeds T (the tracked
    apple's reinforced evidence) the pixel becomes the overlay's red at alpha 200/255 over
    the camera's pixel, worked out by hand from the pixel read before the overlay."""
    base, tokens = live
    headers = {"Authorization": f"Bearer {tokens['observer']}"}
    page = _sign_in(browser, base, tokens["observer"])
    page.wait_for_function("window.orchardMetrics.framesShown > 5", timeout=20_000)
    decision = httpx.get(f"{base}/api/v1/decision", headers=headers).json()
    values = decision["values"]
    peak = max(v for row in values for v in row)
    assert peak > 1.0, "no apple is tracked: nothing above the threshold to paint"
    row, col = next(
        (r, c) for r, cells in enumerate(values) for c, v in enumerate(cells) if v == peak
    )
    x, y = (col + 0.5) * decision["cell_px"], (row + 0.5) * decision["cell_px"]
    read = (
        f"Array.from(document.getElementById('camera').getContext('2d')"
        f".getImageData({x}, {y}, 1, 1).data)"
    )
    before = page.evaluate(read)
    page.check("#show-decision")
    page.wait_for_function("state.decision !== null && state.decision.rows === 60", timeout=5_000)
    shown = page.evaluate("window.orchardMetrics.framesShown")
    page.wait_for_function(f"window.orchardMetrics.framesShown > {shown + 3}", timeout=5_000)
    after = page.evaluate(read)
    alpha = 200 / 255
    expected = [(1 - alpha) * b + alpha * o for b, o in zip(before[:3], (255, 40, 0), strict=True)]
    assert all(abs(a - e) <= 12 for a, e in zip(after[:3], expected, strict=True)), (
        before,
        after,
        expected,
    )
    _shot(page, "7-decision-matrix")
    page.uncheck("#show-decision")
    page.close()
