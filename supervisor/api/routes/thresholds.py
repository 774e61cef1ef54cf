"""GET/PUT /v1/thresholds: per-segment low/high force thresholds (N, or ratio)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from crguard.supervisor.api.deps import Authorized, ServiceDep
from crguard.supervisor.api.models import ThresholdsListPublic, ThresholdsUpdate

router = APIRouter(prefix="/v1/thresholds", tags=["thresholds"])


def _unit(service: ServiceDep) -> str:
    snap = service.snapshot()
    return snap.unit if snap is not None else "N"


@router.get("", operation_id="get_thresholds", response_model=ThresholdsListPublic)
async def get_thresholds(service: ServiceDep) -> ThresholdsListPublic:
    return ThresholdsListPublic.of(service.thresholds(), _unit(service))


@router.put(
    "",
    operation_id="set_thresholds",
    response_model=ThresholdsListPublic,
    dependencies=[Authorized],
    responses={
        401: {"description": "missing or wrong bearer token"},
        422: {"description": "not a positive finite number, low ≥ high, above "
              "policy.max_thresholds, or an unknown segment"},
    },
)
def set_thresholds(update: ThresholdsUpdate, service: ServiceDep) -> ThresholdsListPublic:
    unknown = sorted(set(update.segments) - set(service.segment_names))
    if unknown:
        raise HTTPException(
            422,  # Unprocessable Content
            f"unknown segments {unknown}; segments are {list(service.segment_names)}",
        )
    return ThresholdsListPublic.of(
        service.set_thresholds(update.thresholds(), update.by), _unit(service)
    )
