"""GET /v1/events?since=ID (committed events, oldest first) and POST /v1/events/{id}/ack."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Path, Query

from crguard.supervisor.api.deps import Authorized, ServiceDep
from crguard.supervisor.api.models import AckPublic, AckUpdate, EventListPublic

router = APIRouter(prefix="/v1/events", tags=["events"])

EVENT_ID_MAX = 2**63 - 1
"""Largest event id SQLite's INTEGER holds; a larger one (or one below 1, which no event has,
and below −2**63 sqlite cannot bind) is a 422, not a 500 from sqlite."""


@router.get("", operation_id="list_events", response_model=EventListPublic)
def list_events(
    service: ServiceDep,
    since: Annotated[int, Query(ge=0, le=EVENT_ID_MAX,
                                description="return events with id > since")] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> EventListPublic:
    log = service.event_log
    last = log.last_id()
    return EventListPublic.of(log.since(since, limit), since, last)


@router.post(
    "/{event_id}/ack",
    operation_id="ack_event",
    response_model=AckPublic,
    dependencies=[Authorized],
    responses={
        401: {"description": "missing or wrong bearer token"},
        404: {"description": "no event with that id"},
        409: {"description": "already acknowledged, or the latch's condition persists"},
    },
)
def ack_event(
    event_id: Annotated[int, Path(ge=1, le=EVENT_ID_MAX,
                                  description="an event's id (ids start at 1)")],
    service: ServiceDep,
    body: Annotated[AckUpdate | None, Body()] = None
) -> AckPublic:
    """Acknowledge an event. A latching event's segment returns to RUN only when its contact
    and faults are gone; otherwise 409, the refusal is logged and the latch stays."""
    by = body.by if body is not None else "operator"
    return AckPublic.of(service.ack(event_id, by))
