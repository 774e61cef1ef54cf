"""GET /v1/health: liveness, loop statistics (µs), driver counters, event log status."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from crguard.supervisor.api.deps import ServiceDep
from crguard.supervisor.api.models import HealthPublic

router = APIRouter(prefix="/v1/health", tags=["health"])


@router.get(
    "",
    operation_id="get_health",
    response_model=HealthPublic,
    responses={503: {"model": HealthPublic, "description": "the loop has stalled"}},
)
async def get_health(service: ServiceDep, response: Response) -> HealthPublic:
    """Liveness: 200 while the loop publishes snapshots (or is starting), 503 when stalled."""
    health = service.health()
    if health.status == "stalled":
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return HealthPublic.of(health, service.snapshot(), service.mode())
