"""What every request passes before routing: a body size limit (413) and JSON bodies only (415).

A pure ASGI middleware (no per-request task or copy): the Content-Length is checked before any
byte is read, a body sent without one (chunked) is counted as it arrives, and a body with a
content type other than JSON is refused before it is parsed. Refusals are the API's usual
``{"detail": "..."}`` in one line.
"""

from __future__ import annotations

import json

from fastapi import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})


class BodyTooLarge(HTTPException):
    """A body that grew past the limit while it was read (raised from `receive`)."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body larger than {limit} bytes (api.max_body_bytes)")


def _is_json(content_type: bytes) -> bool:
    media = content_type.split(b";", 1)[0].strip().lower()
    return media == b"application/json" or (media.startswith(b"application/")
                                            and media.endswith(b"+json"))


class RequestGuard:
    """Refuse bodies over `max_body_bytes` (413) and non-JSON bodies (415)."""

    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or ())
        limit = self.max_body_bytes
        declared = headers.get(b"content-length")
        length = 0
        if declared is not None:
            try:
                length = int(declared)
            except ValueError:
                await _refuse(send, 400, "Content-Length is not a number")
                return
            if length > limit:
                await _refuse(send, 413, f"request body of {length} bytes is larger than "
                                         f"{limit} bytes (api.max_body_bytes)")
                return
        has_body = length > 0 or b"transfer-encoding" in headers
        if scope["method"] in BODY_METHODS and has_body:
            content_type = headers.get(b"content-type", b"")
            if not _is_json(content_type):
                shown = content_type.decode("latin-1")[:60] or "none"
                await _refuse(send, 415, f"send the body as JSON with Content-Type: "
                                         f"application/json (got {shown})")
                return
        received = 0

        async def limited() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        await self.app(scope, limited, send)


async def _refuse(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})
