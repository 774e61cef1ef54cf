"""REST checks over the OpenAPI schema of a running service: every mutating operation sent
without a valid token must be refused (:func:`probe_unauthorized`), and schemathesis-generated
requests must get no 5xx (:func:`schemathesis_server_errors`). Test-support module: it imports
hypothesis and schemathesis (the ``dev`` extra).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import httpx
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from .fuzz import KEPT_EXAMPLES

MUTATING_METHODS = ("post", "put", "patch", "delete")

#: Authorization headers that must not pass (None: no header at all); "{token}" is replaced
#: by the service's real token, to check near misses
BAD_AUTHORIZATIONS: tuple[str | None, ...] = (
    None, "", "Bearer", "Bearer ", "Bearer wrong-token", "bearer {token}x", "Basic {token}",
    "Bearer {token} extra", "Token {token}", "Bearer {token}\u00e9",
)


def mutating_operations(schema: dict[str, Any]) -> list[tuple[str, str]]:
    """(METHOD, path template) of every mutating operation of an OpenAPI schema."""
    return [(method.upper(), path) for path, item in schema.get("paths", {}).items()
            for method in item if method in MUTATING_METHODS]


def _example_path(template: str) -> str:
    """A concrete path for a template: each ``{param}`` becomes 1."""
    return re.sub(r"\{[^}]+\}", "1", template)


@dataclass
class AuthProbe:
    """Unauthorized mutation attempts: sent, accepted (a 2xx or 3xx answer), and answered
    otherwise than 401/403 (e.g. a 422 before the token check)."""

    operations: list[str] = field(default_factory=list)
    sent: int = 0
    accepted: int = 0
    not_401: int = 0
    examples: list[str] = field(default_factory=list)


def probe_unauthorized(url: str, token: str, bodies: Sequence[Any] = ({}, None)) -> AuthProbe:
    """Send every mutating operation of the service's schema (``GET /openapi.json``) with
    each bad Authorization header and each body; count what was not refused."""
    probe = AuthProbe()
    with httpx.Client(base_url=url, timeout=5.0) as client:
        schema = client.get("/openapi.json").raise_for_status().json()
        for method, template in mutating_operations(schema):
            probe.operations.append(f"{method} {template}")
            for auth in BAD_AUTHORIZATIONS:
                headers: dict[bytes, bytes] = {} if auth is None else {
                    b"Authorization": auth.format(token=token).encode()}  # raw UTF-8 bytes
                for body in bodies:
                    try:
                        r = client.request(method, _example_path(template), headers=headers,
                                           json=body)
                    except httpx.LocalProtocolError:  # a header httpx refuses to send
                        continue
                    probe.sent += 1
                    if r.status_code < 400:
                        probe.accepted += 1
                        probe.examples.append(f"{method} {template} {auth!r}: {r.status_code}")
                    elif r.status_code not in (401, 403):
                        probe.not_401 += 1
                        if len(probe.examples) < KEPT_EXAMPLES:
                            probe.examples.append(
                                f"{method} {template} {auth!r}: {r.status_code}")
    return probe


@dataclass
class SchemaFuzz:
    """schemathesis over a running service: requests sent and 5xx answers, per operation."""

    requests: int = 0
    server_errors: int = 0
    transport_errors: int = 0
    invalid_operations: int = 0
    by_operation: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)


def schemathesis_server_errors(url: str, token: str | None, max_examples: int,
                               *, derandomize: bool = False) -> SchemaFuzz:
    """Generate requests for every operation of the service's OpenAPI schema with
    schemathesis (valid and invalid data), send them with ``token`` (None: without), and
    count the 5xx answers."""
    import schemathesis
    from schemathesis import GenerationMode
    from schemathesis.core.result import Ok

    schema = schemathesis.openapi.from_url(f"{url}/openapi.json")
    result = SchemaFuzz()
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    for op_result in schema.get_all_operations():
        if not isinstance(op_result, Ok):  # an operation schemathesis cannot read
            result.invalid_operations += 1
            continue
        operation = op_result.ok()
        result.by_operation[operation.label] = 0
        strategy = st.one_of(operation.as_strategy(generation_mode=GenerationMode.POSITIVE),
                             operation.as_strategy(generation_mode=GenerationMode.NEGATIVE))
        _send_cases(strategy, operation.label, url, headers, result, max_examples, derandomize)
    return result


def _send_cases(strategy: st.SearchStrategy[Any], label: str, url: str,
                headers: dict[str, str], result: SchemaFuzz, max_examples: int,
                derandomize: bool) -> None:
    """Send up to `max_examples` schemathesis cases of one operation; count into `result`."""

    @settings(max_examples=max_examples, database=None, deadline=None,
              derandomize=derandomize, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def run(case: Any) -> None:
        try:
            r = case.call(base_url=url, headers=headers, timeout=5.0)
        except Exception:  # connection refused, reset, timed out: not an answer
            result.transport_errors += 1
            return
        result.requests += 1
        result.by_operation[label] += 1
        if r.status_code >= 500:
            result.server_errors += 1
            if len(result.examples) < KEPT_EXAMPLES:
                result.examples.append(f"{label} {r.status_code}: {case.path_parameters} "
                                       f"{case.query} {case.body!r}"[:400])

    run()
