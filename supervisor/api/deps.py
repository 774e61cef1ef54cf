"""Shared FastAPI dependencies as Annotated aliases: the service handle, settings, auth."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from crguard.supervisor.api.handle import ServiceHandle
from crguard.supervisor.auth import TokenChecker
from crguard.supervisor.settings import ApiSettings

_bearer = HTTPBearer(auto_error=False, description="the service token (CRGUARD_TOKEN)")


def get_service(request: Request) -> ServiceHandle:
    service: ServiceHandle = request.app.state.service
    return service


def get_settings(request: Request) -> ApiSettings:
    settings: ApiSettings = request.app.state.settings
    return settings


def require_token(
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
