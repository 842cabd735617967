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
FRAME_POLL_S = 0.005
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


async def _send_loop(websocket: WebSocket, host: EngineHost) -> None:
    message_seq = 0
    last_snapshot = event_seq = 0
    log_seq = host.loop.publisher.log_entries()[-1].seq if host.loop.publisher.log_entries() else 0
    while True:
        batch = []
        snapshot = host.snapshot()
        if snapshot is not None and snapshot.seq != last_snapshot:
            last_snapshot = snapshot.seq
            batch.append({"type": "snapshot", "status": status_of(host, snapshot).model_dump()})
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
            await websocket.send_text(json.dumps({"seq": message_seq, **message}))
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


async def _next_frame(host: EngineHost, after_seq: int) -> EncodedFrame:
    while True:
        frame = host.latest_frame()
        if frame is not None and frame.seq > after_seq:
            return frame
        await asyncio.sleep(FRAME_POLL_S)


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
    host: EngineHost = request.app.state.host

    async def parts():
        last = 0
        while not await request.is_disconnected():
            frame = await _next_frame(host, last)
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
    host: EngineHost = websocket.app.state.host
    last = 0
    try:
        while True:
            frame = await _next_frame(host, last)
            last = frame.seq
            await websocket.send_bytes(pack_frame(frame))
    except (WebSocketDisconnect, RuntimeError):
        return
