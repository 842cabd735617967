"""The FastAPI application: the engine host starts and stops with the app's lifespan.

``create_app`` builds the app for given settings; ``orchard-servo serve`` runs it with uvicorn.
Shutdown (Ctrl-C, SIGTERM) leaves the arm stopped and every record flushed.
"""

from __future__ import annotations

import ipaddress
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from server.api import problems, routes, streams, viser_relay
from server.runtime.host import EngineHost, HostSettings
from server.store import Store

API_PREFIX = "/api/v1"
WEB_DIR = Path(__file__).resolve().parents[2] / "web"


@dataclass(frozen=True)
class ServerSettings:
    """How the server runs."""

    host: str = "127.0.0.1"
    port: int = 8000
    data_dir: Path = Path("data")
    auth: bool = True
    engine: HostSettings = field(default_factory=HostSettings)


def is_loopback(host: str) -> bool:
    """Whether a bind address only serves this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(settings: ServerSettings) -> None:
    """Refuse to serve other machines without authentication."""
    if not settings.auth and not is_loopback(settings.host):
        raise ValueError(
            f"refusing to bind {settings.host} without auth: other machines could move the arm"
        )


def first_start_tokens(store: Store) -> list[tuple[str, str]]:
    """On the very first start, an admin and an operator token (shown once)."""
    if store.has_tokens():
        return []
    return [(role, store.create_token(role, f"first {role}")[0]) for role in ("admin", "operator")]


def create_app(
    settings: ServerSettings, on_ready: Callable[[FastAPI], None] | None = None
) -> FastAPI:
    """The app; the engine host is built and started by its lifespan, then ``on_ready(app)``
    runs (the CLI prints the first-start tokens there)."""
    check_bind(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = Store(settings.data_dir)
        engine = EngineHost(settings.engine, store)
        app.state.store = store
        app.state.host = engine
        app.state.auth_enabled = settings.auth
        app.state.new_tokens = first_start_tokens(store) if settings.auth else []
        engine.start()
        if on_ready is not None:
            on_ready(app)
        try:
            yield
        finally:
            engine.close()
            store.close()

    app = FastAPI(
        title="orchard-servo",
        version="1",
        summary="Visual servoing of an eye-in-hand camera onto apples (Häni & Isler 2016)",
        lifespan=lifespan,
    )
    problems.install(app)
    for router in routes.ROUTERS:
        app.include_router(router, prefix=API_PREFIX)
    app.include_router(streams.router, prefix=API_PREFIX)
    app.include_router(viser_relay.router)

    @app.get("/", include_in_schema=False)
    def index() -> RedirectResponse:
        target = "/ui/" if (WEB_DIR / "index.html").is_file() else "/docs"
        return RedirectResponse(target)

    @app.get("/vendor/plotly.min.js", include_in_schema=False)
    def plotly_js() -> FileResponse:
        """plotly.js from the plotly wheel the server depends on: no CDN, nothing copied."""
        import plotly

        return FileResponse(
            Path(plotly.__file__).parent / "package_data" / "plotly.min.js",
            media_type="text/javascript",
        )

    if (WEB_DIR / "index.html").is_file():
        app.mount("/ui", StaticFiles(directory=WEB_DIR, html=True), name="ui")
    return app
