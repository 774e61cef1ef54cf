"""WebSocket /v1/stream: contact state as JSON messages at a limited rate (Hz)."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect

from crguard.supervisor.api.handle import ServiceHandle
from crguard.supervisor.api.models import ContactListPublic
from crguard.supervisor.settings import ApiSettings

router = APIRouter(prefix="/v1/stream", tags=["stream"])


@router.websocket("")
async def stream_contact(
    websocket: WebSocket,
    rate_hz: Annotated[float | None, Query(gt=0.0, description="at most api.stream_rate_hz")]
    = None,
) -> None:
    """Send the contact state (same schema as GET /v1/contact) at min(rate_hz, the configured
    rate); a message is skipped when the loop published nothing new."""
    service: ServiceHandle = websocket.app.state.service
    settings: ApiSettings = websocket.app.state.settings
    shutdown: asyncio.Event = websocket.app.state.shutdown
    rate = min(rate_hz or settings.stream_rate_hz, settings.stream_rate_hz)
    period = 1.0 / rate
    await websocket.accept()
    last_seq = -1
    next_t = time.monotonic()
    try:
        while not shutdown.is_set():
            snap = service.snapshot()
            if snap is not None and snap.seq != last_seq:
                last_seq = snap.seq
                await websocket.send_text(ContactListPublic.of(snap).model_dump_json())
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0.0:  # fell behind (slow client): skip, do not burst
                next_t = time.monotonic()
                delay = 0.0
            await asyncio.sleep(delay)
    except WebSocketDisconnect:
        return
    await websocket.close(code=1001)
