"""Shared FastAPI dependencies as Annotated aliases: the service handle, settings, auth.

They are ``async``: FastAPI runs a plain ``def`` dependency in its thread pool, and every such
hop is two more GIL hand-offs against the real-time loop in the same process. The GET routes
that only copy the loop's snapshot are ``async`` for the same reason; routes that wait on the
event log (disk) stay plain functions in the pool."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from crguard.supervisor.auth import TokenChecker
from crguard.supervisor.handle import ServiceHandle
from crguard.supervisor.settings import ApiSettings

_bearer = HTTPBearer(auto_error=False, description="the service token (CRGUARD_TOKEN)")


async def get_service(request: Request) -> ServiceHandle:
    service: ServiceHandle = request.app.state.service
    return service


async def get_settings(request: Request) -> ApiSettings:
    settings: ApiSettings = request.app.state.settings
    return settings


async def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """401 unless the request carries `Authorization: Bearer <token>` matching the service's."""
    checker: TokenChecker = request.app.state.token_checker
    presented = credentials.credentials if credentials is not None else None
    if not checker.check(presented):
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong bearer token" if presented else "bearer token required",
            headers={"WWW-Authenticate": "Bearer"},
        )


ServiceDep = Annotated[ServiceHandle, Depends(get_service)]
SettingsDep = Annotated[ApiSettings, Depends(get_settings)]
Authorized = Depends(require_token)
