"""The FastAPI application factory: routers, error mapping and lifespan, no global state."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request, status
from fastapi.responses import JSONResponse

from crguard.supervisor.api.handle import AckRefused, ServiceHandle
from crguard.supervisor.api.remote import RemoteError
from crguard.supervisor.api.routes import contact, events, health, mode, segments, stream
from crguard.supervisor.api.routes import thresholds as thresholds_routes
from crguard.supervisor.auth import AuthConfigError, TokenChecker
from crguard.supervisor.eventlog import (
    AlreadyAcknowledged,
    EventLogError,
    NotAcknowledgeable,
    UnknownEvent,
)
from crguard.supervisor.settings import ApiSettings

log = logging.getLogger(__name__)

API_VERSION = "1"


def create_app(service: ServiceHandle, settings: ApiSettings, token: str | None) -> FastAPI:
    """Build the API over `service`. `token` guards the mutating endpoints; None is only
    accepted in dev mode (then they are open). Resolve it with `auth.load_token`."""
    if token is None and not settings.dev:
        raise AuthConfigError("create_app needs a token outside dev mode (see auth.load_token)")
    if token is not None and not token.strip():
        raise AuthConfigError("the API token is empty")

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.shutdown = asyncio.Event()
        log.info("crguard API up (segments %s)", ", ".join(service.segment_names))
        try:
            yield
        finally:
            app.state.shutdown.set()
            log.info("crguard API down")

    app = FastAPI(
        title="crguard supervisor",
        version=API_VERSION,
        summary="Contact state, events and thresholds of a continuum robot's safety supervisor",
        lifespan=lifespan,
    )
    app.state.service = service
    app.state.settings = settings
    app.state.token_checker = TokenChecker(token)
    # Streams started before the lifespan ran (they cannot) or after it ended see this event.
    app.state.shutdown = asyncio.Event()

    for module in (health, contact, segments, events, mode, thresholds_routes, stream):
        app.include_router(module.router)
    _install_error_handlers(app)
    return app


def _error(code: int, detail: str, **extra: object) -> JSONResponse:
    return JSONResponse(status_code=code, content={"detail": detail, **extra})


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(UnknownEvent)
    async def _unknown(_: Request, exc: UnknownEvent) -> JSONResponse:
        return _error(status.HTTP_404_NOT_FOUND, f"no event with id {exc.args[0]}")

    @app.exception_handler(AlreadyAcknowledged)
    async def _already(_: Request, exc: AlreadyAcknowledged) -> JSONResponse:
        return _error(status.HTTP_409_CONFLICT, str(exc), ack_id=exc.ack.id)

    @app.exception_handler(NotAcknowledgeable)
    async def _not_ackable(_: Request, exc: NotAcknowledgeable) -> JSONResponse:
        return _error(status.HTTP_409_CONFLICT, str(exc))

    @app.exception_handler(AckRefused)
    async def _refused(_: Request, exc: AckRefused) -> JSONResponse:
        return _error(
            status.HTTP_409_CONFLICT,
            f"acknowledgement refused, latch kept: {exc}",
            refusal_id=exc.refusal.id,
        )

    @app.exception_handler(RemoteError)
    async def _remote(_: Request, exc: RemoteError) -> JSONResponse:
        log.error("%s", exc)
        return _error(status.HTTP_503_SERVICE_UNAVAILABLE, f"supervisor unavailable: {exc}")

    @app.exception_handler(EventLogError)
    async def _log_error(_: Request, exc: EventLogError) -> JSONResponse:
        log.error("event log error in a request: %s", exc)
        return _error(status.HTTP_503_SERVICE_UNAVAILABLE, f"event log unavailable: {exc}")
