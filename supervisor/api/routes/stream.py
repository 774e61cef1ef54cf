"""WebSocket /v1/stream: contact state as JSON messages at a limited rate (Hz)."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from typing import Annotated

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect, status

from crguard.supervisor.api.models import ContactListPublic
from crguard.supervisor.handle import ServiceHandle
from crguard.supervisor.settings import ApiSettings

router = APIRouter(prefix="/v1/stream", tags=["stream"])


async def _until_closed(websocket: WebSocket, closed: asyncio.Event) -> None:
    """Drain client messages; set `closed` when the client goes away."""
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        closed.set()


def _rate(raw: str | None, limit_hz: float) -> float | str:
    """The stream rate (Hz) asked for, or why it is refused."""
    if raw is None:
        return limit_hz
    try:
        rate = float(raw)
    except ValueError:
        rate = math.nan
    if not (math.isfinite(rate) and rate > 0.0):
        return f"rate_hz must be a number above 0 (at most {limit_hz:g}), got {raw[:20]!r}"
    return min(rate, limit_hz)


@router.websocket("")
async def stream_contact(
    websocket: WebSocket,
    rate_hz: Annotated[
        str | None, Query(description="Hz, above 0; at most api.stream_rate_hz")
    ] = None,
) -> None:
    """Send the contact state (same schema as GET /v1/contact) at min(rate_hz, the configured
    rate); a tick is skipped when the loop published nothing new since the last message. A bad
    rate_hz is accepted and closed at once with code 1008 (policy violation) and the reason:
    refused before the accept it would read as a bare HTTP 403, like an auth failure."""
    service: ServiceHandle = websocket.app.state.service
    settings: ApiSettings = websocket.app.state.settings
    shutdown: asyncio.Event = websocket.app.state.shutdown
    rate = _rate(rate_hz, settings.stream_rate_hz)
    await websocket.accept()
    if isinstance(rate, str):
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION, reason=rate)
        return
    period = 1.0 / rate
    closed = asyncio.Event()
    watcher = asyncio.create_task(_until_closed(websocket, closed))
    last_seq = -1
    next_t = time.monotonic()
    try:
        while not (closed.is_set() or shutdown.is_set()):
            snap = service.snapshot()
            if snap is not None and snap.seq != last_seq:
                last_seq = snap.seq
                await websocket.send_text(ContactListPublic.of(snap).model_dump_json())
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0.0:  # fell behind (slow client): skip ticks, do not burst
                next_t = time.monotonic()
                delay = 0.0
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(closed.wait(), delay)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        watcher.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await watcher
    if not closed.is_set():
        with contextlib.suppress(Exception):
            await websocket.close(code=1001)
