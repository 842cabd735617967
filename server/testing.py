"""Helpers shared by the tests and the benchmarks that drive the live server: a free port, the
server in a background thread, and the flags headless Chromium needs on these machines."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from fastapi import FastAPI

from server.api.app import ServerSettings, create_app

CHROMIUM_ARGS = (
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
)
"""Headless Chromium as root on a closed network (background networking would be refused)."""


def free_port() -> int:
    """A free TCP port on loopback (for tests and benchmarks)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def serve_in_background(
    settings: ServerSettings, timeout_s: float = 60.0
) -> Iterator[tuple[str, dict[str, str], FastAPI]]:
    """Run the app with uvicorn in a thread on ``settings.port`` (tests, benchmarks): yields the
    base URL, the first-start tokens and the app; stops the server (arm stopped) on exit."""
    import uvicorn

    tokens: dict[str, str] = {}
    ready = threading.Event()

    def on_ready(app: FastAPI) -> None:
        tokens.update(app.state.new_tokens)
        ready.set()

    app = create_app(settings, on_ready=on_ready)
    server = uvicorn.Server(
        uvicorn.Config(app, host=settings.host, port=settings.port, log_level="error")
    )
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    if not ready.wait(timeout_s):
        server.should_exit = True
        raise RuntimeError(f"the server did not start within {timeout_s:.0f} s")
    while not server.started:
        time.sleep(0.02)
    try:
        yield f"http://{settings.host}:{settings.port}", tokens, app
    finally:
        server.should_exit = True
        thread.join(timeout=15)
