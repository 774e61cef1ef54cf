"""GET /v1/contact: per-segment contact state, wrench (N, N·m), residuals and thresholds."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from crguard.supervisor.api.deps import ServiceDep
from crguard.supervisor.api.models import ContactListPublic

router = APIRouter(prefix="/v1/contact", tags=["contact"])


@router.get("", operation_id="get_contact", response_model=ContactListPublic)
async def get_contact(service: ServiceDep) -> ContactListPublic:
    snap = service.snapshot()
    if snap is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the loop has not run yet")
    return ContactListPublic.of(snap)
