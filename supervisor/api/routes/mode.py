"""GET/PUT /v1/mode: motion run|hold and reaction stop|compliance."""

from __future__ import annotations

from fastapi import APIRouter

from crguard.supervisor.api.deps import Authorized, ServiceDep
from crguard.supervisor.api.models import ModePublic, ModeUpdate

router = APIRouter(prefix="/v1/mode", tags=["mode"])


@router.get("", operation_id="get_mode", response_model=ModePublic)
async def get_mode(service: ServiceDep) -> ModePublic:
    return ModePublic.of(service.mode())


@router.put(
    "",
    operation_id="set_mode",
    response_model=ModePublic,
    dependencies=[Authorized],
    responses={401: {"description": "missing or wrong bearer token"}},
)
def set_mode(update: ModeUpdate, service: ServiceDep) -> ModePublic:
    """Hold takes effect before it is logged; run and reaction changes after. Latched
    segments stay latched either way (acknowledge them)."""
    return ModePublic.of(
        service.set_mode(motion=update.motion, reaction=update.reaction, by=update.by)
    )
