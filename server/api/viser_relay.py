"""viser's page at /viser/ and its WebSocket relayed, so the 3-D view needs no second port.

viser cannot be mounted under a path prefix, but its client connects its WebSocket to the page
URL; this router fetches the page from viser's loopback port and relays the WebSocket,
forwarding the ``viser-v<version>`` subprotocol the client asks for.
"""

from __future__ import annotations

import asyncio
import contextlib

import httpx
import websockets
from fastapi import APIRouter, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import RedirectResponse, Response

router = APIRouter(include_in_schema=False)


def _view_port(app) -> int:
    view = getattr(app.state.host, "view", None)
    if view is None:
        raise HTTPException(404, "the 3-D view is not running (--no-view)")
    return view.port


@router.get("/viser")
def viser_redirect() -> RedirectResponse:
    return RedirectResponse("/viser/")


@router.get("/viser/{path:path}")
async def viser_page(path: str, request: Request) -> Response:
    """viser's (self-contained) page and any file it asks for."""
    port = _view_port(request.app)
    async with httpx.AsyncClient(timeout=10) as client:
        upstream = await client.get(f"http://127.0.0.1:{port}/{path}")
    media_type = upstream.headers.get("content-type", "application/octet-stream")
    return Response(upstream.content, status_code=upstream.status_code, media_type=media_type)


@router.websocket("/viser/")
async def viser_socket(websocket: WebSocket) -> None:
    """Relay one viewer's WebSocket to viser, both ways."""
    try:
        port = _view_port(websocket.app)
    except HTTPException:
        await websocket.close(code=4404)
        return
    protocols = list(websocket.scope.get("subprotocols") or [])
    async with websockets.connect(
        f"ws://127.0.0.1:{port}", subprotocols=protocols or None, max_size=None
    ) as upstream:
        await websocket.accept(subprotocol=upstream.subprotocol)

        async def down() -> None:
            async for message in upstream:
                if isinstance(message, bytes):
                    await websocket.send_bytes(message)
                else:
                    await websocket.send_text(message)

        async def up() -> None:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                if message.get("bytes") is not None:
                    await upstream.send(message["bytes"])
                elif message.get("text") is not None:
                    await upstream.send(message["text"])

        tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
        with contextlib.suppress(WebSocketDisconnect, websockets.ConnectionClosed):
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in tasks:
            task.cancel()
