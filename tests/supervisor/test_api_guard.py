"""The API refuses bad input with a 4xx and a short JSON body, never a 5xx (issue 18).

Everything goes through a real HTTP client (httpx, websockets) against a real uvicorn server,
on a thread of this process and from a process of its own (the `api` fixture's two kinds).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from crguard.supervisor.api import ApiServer, create_app
from crguard.supervisor.auth import generate_token
from crguard.supervisor.events import SegmentState
from crguard.supervisor.settings import ApiSettings, PolicySettings, Thresholds

from .conftest import SEGMENTS, Api, Rig

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def put_thresholds(api: Api, body: Any) -> httpx.Response:
    return api.client.put("/v1/thresholds", content=json.dumps(body),
                          headers={**api.auth, "content-type": "application/json"})


@pytest.mark.parametrize("value", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_threshold_is_422_with_a_clean_body(rig: Rig, api: Api, value: str) -> None:
    # Python's json (and FastAPI's parser) read these non-standard literals as floats
    body = '{"segments": {"distal": {"low": 1.0, "high": ' + value + "}}}"
    r = api.client.put("/v1/thresholds", content=body,
                       headers={**api.auth, "content-type": "application/json"})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail[0]["loc"][-1] == "high" and "finite" in detail[0]["msg"]
    assert rig.policy.segments[1].high == 15.0


def test_threshold_strings_and_booleans_are_refused(rig: Rig, api: Api) -> None:
    for low, high in (("5", "12"), (5.0, "12"), (True, 12.0)):
        r = put_thresholds(api, {"segments": {"distal": {"low": low, "high": high}}})
        assert r.status_code == 422, (low, high, r.text)
    assert put_thresholds(api, {"segments": {"distal": {"low": 5, "high": 12}}}).status_code == 200


def test_threshold_above_the_configured_maximum_is_refused(rig: Rig, api: Api) -> None:
    r = put_thresholds(api, {"segments": {"distal": {"low": 5.0, "high": 1e308}}})
    assert r.status_code == 422
    assert "max_thresholds" in r.json()["detail"] and "1e+308" in r.json()["detail"]
    assert rig.policy.segments[1].high == 15.0
    assert not [e for e in rig.log.since(0) if e.kind.value == "thresholds"]


def test_a_threshold_change_is_an_event_with_who_old_and_new(rig: Rig, api: Api) -> None:
    body = {"segments": {"distal": {"low": 4.0, "high": 10.0}}, "by": "alice"}
    assert put_thresholds(api, body).status_code == 200
    rig.writer.flush()
    (event,) = [e for e in rig.log.since(0) if e.kind.value == "thresholds"]
    assert event.by == "alice"
    assert event.data["distal"] == {"old": {"low": 5.0, "high": 15.0},
                                    "new": {"low": 4.0, "high": 10.0}}
    listed = api.client.get("/v1/events").json()["events"]
    assert [e["by"] for e in listed if e["kind"] == "thresholds"] == ["alice"]


def test_the_maximum_is_validated_at_load() -> None:
    with pytest.raises(ValueError, match=r"policy.default_thresholds: high 80 is above the "
                                         r"maximum 60.*raise policy.max_thresholds"):
        PolicySettings(default_thresholds=Thresholds(low=5.0, high=80.0))
    with pytest.raises(ValueError, match=r"policy.thresholds.distal: low 45"):
        PolicySettings(thresholds={"distal": Thresholds(low=45.0, high=50.0)})
    ok = PolicySettings(default_thresholds=Thresholds(low=5.0, high=80.0),
                        max_thresholds=Thresholds(low=10.0, high=100.0))
    assert ok.default_thresholds.high == 80.0


def test_big_body_is_413_and_never_echoed(api: Api) -> None:
    big = {"segments": {"distal": {"low": 1.0, "high": 2.0}}, "by": "x" * 5_000_000}
    r = put_thresholds(api, big)
    assert r.status_code == 413 and len(r.content) < 300, r.content[:300]
    assert "max_body_bytes" in r.json()["detail"]

    def chunks() -> Any:  # no Content-Length: counted as it arrives
        yield b'{"by": "'
        for _ in range(100):
            yield b"x" * 10_000
        yield b'"}'

    r = api.client.post("/v1/events/1/ack", content=chunks(),
                        headers={**api.auth, "content-type": "application/json"})
    assert r.status_code == 413 and len(r.content) < 300


def test_a_long_refused_value_is_not_echoed(api: Api) -> None:
    r = put_thresholds(api, {"segments": {"distal": {"low": 1.0, "high": 2.0}}, "by": "y" * 200})
    assert r.status_code == 422
    assert "y" * 100 not in r.text and len(r.content) < 500


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded",
                                          None])
def test_wrong_content_type_is_415(api: Api, content_type: str | None) -> None:
    headers = dict(api.auth)
    if content_type is not None:
        headers["content-type"] = content_type
    r = api.client.put("/v1/thresholds", headers=headers,
                       content=b'{"segments": {"distal": {"low": 1, "high": 2}}}')
    assert r.status_code == 415, r.text
    assert "application/json" in r.json()["detail"]
    # an ack needs no body, and none is no content type to check
    assert api.client.post("/v1/events/999/ack", headers=api.auth).status_code == 404


@pytest.mark.parametrize("rate", ["0", "-1", "abc", "nan", "inf"])
def test_bad_stream_rate_closes_with_a_reason(rig: Rig, api: Api, rate: str) -> None:
    url = api.server.url.replace("http://", "ws://") + f"/v1/stream?rate_hz={rate}"
    with connect(url, open_timeout=5, close_timeout=2) as ws:
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=5.0)
    close = info.value.rcvd
    assert close is not None and close.code == 1008
    assert "rate_hz must be a number above 0" in close.reason


def test_health_says_stopped_and_degraded_and_why(rig: Rig, api: Api) -> None:
    c = api.client
    rig.cycle(2)
    assert c.get("/v1/health").json()["status"] == "ok"
    assert c.get("/v1/health").json()["reasons"] == []
    rig.levels[1] = 20.0
    rig.cycle(3)
    assert rig.policy.segments[1].state == SegmentState.STOP
    h = c.get("/v1/health").json()
    assert h["status"] == "stopped" and h["alive"]
    assert any(r.startswith("distal: latched STOP") for r in h["reasons"]), h["reasons"]
    # overruns: more than 5 % of the window's cycles late → degraded (after the latch ends)
    for _ in range(20):
        rig.buffer.stats.record(900.0, overrun=True)
    h = c.get("/v1/health").json()
    assert any("cycles overran" in r for r in h["reasons"]), h["reasons"]
    # stale sensors are a fault on every segment
    rig.levels[1] = 0.0
    rig.sensor_age_s = 1.0
    rig.cycle(1)
    h = c.get("/v1/health").json()
    assert any(r == "proximal: faults SENSOR_STALE" for r in h["reasons"]), h["reasons"]


def test_health_degraded_by_overruns_alone(rig: Rig, api: Api) -> None:
    rig.cycle(1)
    for _ in range(10):
        rig.buffer.stats.record(900.0, overrun=True)
    rig.cycle(1)
    h = api.client.get("/v1/health").json()
    assert h["status"] == "degraded", h
    assert h["reasons"] == ["10 of the last 12 cycles overran (83 %)"]


def test_ack_of_an_earlier_runs_event_is_409(tmp_path: Path) -> None:
    db = tmp_path / "shared.sqlite3"
    first = Rig(db)
    try:
        first.levels[1] = 20.0
        first.cycle(3)
        first.writer.flush()
        stop = [e for e in first.log.since(0) if e.kind.value == "stop"][0]
    finally:
        first.close()
    second = Rig(db)
    token = generate_token()
    server = ApiServer(create_app(second.service, ApiSettings(port=0), token), "127.0.0.1",
                       0).start()
    try:
        r = httpx.post(f"{server.url}/v1/events/{stop.id}/ack",
                       headers={"Authorization": f"Bearer {token}"}, timeout=5.0)
        assert r.status_code == 409
        assert "earlier run" in r.json()["detail"]
    finally:
        server.stop()
        second.close()


# -- property: no request gets a 5xx ---------------------------------------------------------

PATHS = ["/v1/health", "/v1/contact", "/v1/segments", "/v1/segments/distal/state",
         "/v1/segments/elbow/state", "/v1/events", "/v1/events/1/ack", "/v1/events/abc/ack",
         "/v1/events/-1/ack", "/v1/mode", "/v1/thresholds", "/v1/stream", "/", "/v1",
         "/openapi.json", "/v1/events?since=-5", "/v1/events?limit=0", "/v1/events?since=1e400"]
json_scalars = (st.none() | st.booleans() | st.integers(-10**30, 10**30)
                | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=30))
json_values = st.recursive(
    json_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["segments", "distal", "proximal", "low", "high", "by", "motion",
                         "reaction", "x"]) | st.text(max_size=8), inner, max_size=4),
    max_leaves=12)


@pytest.fixture(scope="module")
def open_server(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A served rig whose loop runs (a stalled loop's health is a legitimate 503)."""
    rig = Rig(tmp_path_factory.mktemp("prop") / "events.sqlite3")
    token = generate_token()
    server = ApiServer(create_app(rig.service, ApiSettings(port=0), token), "127.0.0.1",
                       0).start()
    client = httpx.Client(base_url=server.url, timeout=10.0)
    try:
        with rig.running(rate_hz=200.0):
            yield client, {"Authorization": f"Bearer {token}"}
    finally:
        client.close()
        server.stop()
        rig.close()


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(method=st.sampled_from(["GET", "PUT", "POST", "DELETE", "PATCH", "HEAD", "OPTIONS"]),
       path=st.sampled_from(PATHS) | st.text(
           alphabet=st.characters(min_codepoint=0x21, max_codepoint=0x7e), max_size=20).map(
           lambda s: "/" + s),
       body=st.none() | json_values.map(lambda v: json.dumps(v).encode())
       | st.binary(max_size=64),
       content_type=st.sampled_from(["application/json", "text/plain", None]),
       authorized=st.booleans())
def test_no_request_gets_a_5xx(open_server: Any, method: str, path: str, body: bytes | None,
                               content_type: str | None, authorized: bool) -> None:
    client, auth = open_server
    headers = dict(auth) if authorized else {}
    if content_type is not None:
        headers["content-type"] = content_type
    try:
        r = client.request(method, path, content=body, headers=headers)
    except httpx.InvalidURL:
        return  # the client refuses to send it: nothing reached the server
    assert r.status_code < 500, (method, path, body, r.status_code, r.text[:300])


def test_property_server_is_still_well(open_server: Any) -> None:
    client, _ = open_server
    started = time.monotonic()
    assert client.get("/v1/thresholds").status_code == 200
    assert time.monotonic() - started < 5.0
    assert set(client.get("/v1/thresholds").json()["segments"]) == set(SEGMENTS)
