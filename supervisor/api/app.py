"""The FastAPI application factory: routers, error mapping and lifespan, no global state."""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from crguard.supervisor.api.guard import RequestGuard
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
from crguard.supervisor.handle import AckRefused, ServiceHandle, ThresholdRefused
from crguard.supervisor.settings import ApiSettings

log = logging.getLogger(__name__)

API_VERSION = "1"
#: a refused input is shown back up to this many characters (its repr), else left out
SHOWN_INPUT_CHARS = 80
#: a 422 lists at most this many problems
SHOWN_ERRORS = 20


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
    app.add_middleware(RequestGuard, max_body_bytes=settings.max_body_bytes)
    return app


def _error(code: int, detail: str, **extra: object) -> JSONResponse:
    return JSONResponse(status_code=code, content={"detail": detail, **extra})


def _shown_input(value: Any) -> Any:
    """A refused input as the 422 shows it: JSON-safe, short; None leaves it out."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)  # JSON has no NaN or Infinity: 'nan', 'inf'
    if value is None or isinstance(value, (bool, int, float)):
        return value
    if isinstance(value, str) and len(value) <= SHOWN_INPUT_CHARS:
        return value
    shown = repr(value)
    return shown if len(shown) <= SHOWN_INPUT_CHARS else None


def _validation_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for e in list(exc.errors())[:SHOWN_ERRORS]:
        item: dict[str, Any] = {
            "loc": [str(p) for p in e.get("loc", ())],
            "msg": str(e.get("msg", "invalid")),
            "type": str(e.get("type", "value_error")),
        }
        shown = _shown_input(e.get("input"))
        if shown is not None:
            item["input"] = shown
        out.append(item)
    return out


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler echoes the whole input back and fails on NaN/Infinity
        return JSONResponse(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
                            content={"detail": _validation_errors(exc)})

    @app.exception_handler(ThresholdRefused)
    async def _threshold(_: Request, exc: ThresholdRefused) -> JSONResponse:
        return _error(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc))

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
