"""GET /v1/segments and /v1/segments/{name}/state: q, q̇ and backbone points (m)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from crguard.supervisor.api.deps import ServiceDep
from crguard.supervisor.api.models import SegmentPublic, SegmentStatePublic, state_name

router = APIRouter(prefix="/v1/segments", tags=["segments"])


@router.get("", operation_id="list_segments", response_model=list[SegmentPublic])
async def list_segments(service: ServiceDep) -> list[SegmentPublic]:
    snap = service.snapshot()
    out = []
    for name in service.segment_names:
        seg = snap.segment(name) if snap is not None else None
        out.append(
            SegmentPublic(
                name=name,
                estimator=seg.estimator if seg is not None else "",
                state=state_name(seg.state) if seg is not None else None,
                n_coords=seg.q.shape[0] if seg is not None else 0,
                n_disks=seg.disks.shape[0] if seg is not None else 0,
            )
        )
    return out


@router.get(
    "/{name}/state",
    operation_id="get_segment_state",
    response_model=SegmentStatePublic,
    responses={404: {"description": "no segment of that name"}},
)
async def get_segment_state(name: str, service: ServiceDep) -> SegmentStatePublic:
    if name not in service.segment_names:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"unknown segment {name!r}; segments are {list(service.segment_names)}",
        )
    snap = service.snapshot()
    if snap is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the loop has not run yet")
    return SegmentStatePublic.of(snap.segment(name), snap.t)
