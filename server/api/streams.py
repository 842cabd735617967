"""Live streams: the state WebSocket and the camera video (MJPEG and binary WebSocket).

Every stream is latest-wins: a sender takes the newest snapshot or frame only after the
previous one went out, so a slow client gets fewer messages and never a growing backlog, and
no viewer can delay the engine (which never waits for the API).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import struct

from fastapi import APIRouter, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import StreamingResponse

from server.api.auth import Principal, current_principal, websocket_principal
from server.api.routes import status_of
from server.runtime.host import EncodedFrame, EngineHost
from server.runtime.lease import LeaseConflictError

router = APIRouter(tags=["streams"])

STREAM_PERIOD_S = 0.04
"""Snapshots at 25 Hz (the issue asks for at least 20)."""
FRAME_WAIT_S = 0.5
"""A viewer re-checks at least this often even without a signal (s)."""
BOUNDARY = "frame"


async def _authorised_websocket(websocket: WebSocket) -> Principal | None:
    try:
        principal = websocket_principal(websocket)
    except HTTPException as error:
        await websocket.close(code=4401, reason=str(error.detail))
        return None
    if not principal.may("read"):
        await websocket.close(code=4403, reason="this role may not read")
        return None
    await websocket.accept()
    return principal


@router.websocket("/stream")
async def stream(websocket: WebSocket) -> None:
    """Snapshots (>= 20 Hz), job and state events and log lines, each message with a sequence
    number. The client may send ``{"type": "heartbeat"}`` to renew its control lease and
    ``{"type": "stop"}`` for STOP."""
    principal = await _authorised_websocket(websocket)
    if principal is None:
        return
    host: EngineHost = websocket.app.state.host
    receiver = asyncio.create_task(_receive(websocket, host, principal))
    try:
        await _send_loop(websocket, host)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        receiver.cancel()


def _shared_status(app, snapshot) -> str:
    """The status of a snapshot as JSON, built once and shared by every viewer (twenty viewers
    at 25 Hz would otherwise build five hundred documents a second, all the same)."""
    cached = getattr(app.state, "status_cache", None)
    if cached is not None and cached[0] == snapshot.seq:
        return cached[1]
    text = status_of(app.state.host, snapshot).model_dump_json()
    app.state.status_cache = (snapshot.seq, text)
    return text


def _encode(seq: int, message: dict) -> str:
    """One stream message; a snapshot's status is already JSON and is spliced in as it is."""
    if message["type"] == "snapshot":
        return f'{{"seq": {seq}, "type": "snapshot", "status": {message["status"]}}}'
    return json.dumps({"seq": seq, **message})


async def _send_loop(websocket: WebSocket, host: EngineHost) -> None:
    message_seq = 0
    last_snapshot = event_seq = 0
    existing = host.loop.publisher.log_entries()
    log_seq = existing[-1].seq if existing else 0
    while True:
        batch = []
        snapshot = host.snapshot()
        if snapshot is not None and snapshot.seq != last_snapshot:
            last_snapshot = snapshot.seq
            batch.append({"type": "snapshot", "status": _shared_status(websocket.app, snapshot)})
        for event in host.events_since(event_seq):
            event_seq = event["seq"]
            batch.append({"type": "event", "event": event})
        for entry in host.loop.publisher.log_entries(log_seq):
            log_seq = entry.seq
            batch.append(
                {
                    "type": "log",
                    "log": {
                        "seq": entry.seq,
                        "t_s": entry.t_s,
                        "level": entry.level,
                        "message": entry.message,
                        "state": entry.state,
                        "job_id": entry.job_id,
                    },
                }
            )
        for message in batch:
            message_seq += 1
            await websocket.send_text(_encode(message_seq, message))
        await asyncio.sleep(STREAM_PERIOD_S)


async def _receive(websocket: WebSocket, host: EngineHost, principal: Principal) -> None:
    try:
        while True:
            text = await websocket.receive_text()
            try:
                message = json.loads(text)
                kind = message.get("type") if isinstance(message, dict) else None
            except json.JSONDecodeError:
                kind = None
            if kind == "heartbeat" and principal.may("lease"):
                with contextlib.suppress(KeyError, LeaseConflictError):
                    host.lease.heartbeat(principal.token_id)
            elif kind == "stop" and principal.may("stop"):
                host.stop(f"STOP by {principal.label}")
                host.store.audit(principal.label, principal.role, "stop", "from the stream")
    except (WebSocketDisconnect, RuntimeError):
        return


def _frame_signal(app) -> asyncio.Event:
    """An event set on every new camera frame, on this event loop: viewers wait on it rather
    than poll (twenty viewers polling every few ms starve the vision thread of the GIL)."""
    signal = getattr(app.state, "frame_signal", None)
    if signal is None:
        signal = asyncio.Event()
        event_loop = asyncio.get_running_loop()
        app.state.frame_signal = signal

        def on_frame() -> None:
            event_loop.call_soon_threadsafe(signal.set)

        app.state.host.add_frame_listener(on_frame)
    return signal


async def _next_frame(app, after_seq: int) -> EncodedFrame:
    host: EngineHost = app.state.host
    signal = _frame_signal(app)
    while True:
        frame = host.latest_frame()
        if frame is not None and frame.seq > after_seq:
            return frame
        signal.clear()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(signal.wait(), FRAME_WAIT_S)


@router.get(
    "/video.mjpeg",
    response_class=StreamingResponse,
    responses={200: {"content": {f"multipart/x-mixed-replace; boundary={BOUNDARY}": {}}}},
)
async def video_mjpeg(request: Request) -> StreamingResponse:
    """Camera frames as MJPEG; each part carries X-Frame-Seq and X-Frame-Stamp (capture time,
    s on the engine clock). Slow viewers get frames dropped, never delayed."""
    principal = current_principal(request)
    if not principal.may("read"):
        raise HTTPException(403, f"role {principal.role} may not read")

    async def parts():
        last = 0
        while not await request.is_disconnected():
            frame = await _next_frame(request.app, last)
            last = frame.seq
            header = (
                f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(frame.jpeg)}"
                f"\r\nX-Frame-Seq: {frame.seq}\r\nX-Frame-Stamp: {frame.stamp_s:.4f}\r\n\r\n"
            )
            yield header.encode() + frame.jpeg + b"\r\n"

    return StreamingResponse(parts(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}")


def pack_frame(frame: EncodedFrame) -> bytes:
    """Binary video message: 4-byte big-endian header length, JSON header, JPEG bytes."""
    header = json.dumps({"seq": frame.seq, "stamp_s": frame.stamp_s}).encode()
    return struct.pack(">I", len(header)) + header + frame.jpeg


@router.websocket("/video")
async def video_websocket(websocket: WebSocket) -> None:
    """Camera frames as binary WebSocket messages (see :func:`pack_frame`), latest-wins."""
    if await _authorised_websocket(websocket) is None:
        return
    last = 0
    try:
        while True:
            frame = await _next_frame(websocket.app, last)
            last = frame.seq
            await websocket.send_bytes(pack_frame(frame))
    except (WebSocketDisconnect, RuntimeError):
        return
