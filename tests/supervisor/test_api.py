"""REST and WebSocket API through a real HTTP client against a real uvicorn server."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from crguard.supervisor.api import ApiServer, create_app, start_api
from crguard.supervisor.auth import AuthConfigError, generate_token
from crguard.supervisor.settings import ApiSettings

from .conftest import SEGMENTS, Api, Rig

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def wait_for(predicate: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout:.1f} s")
        time.sleep(0.005)


def drive_to_stop(rig: Rig) -> None:
    rig.levels[1] = 20.0  # distal over the high threshold
    rig.cycle(3)


def test_health_contact_segments(rig: Rig, api: Api) -> None:
    c = api.client
    r = c.get("/v1/health")
    assert r.status_code == 200 and r.json()["status"] == "starting"
    with rig.running():
        wait_for(lambda: rig.cycles > 5)
        h = c.get("/v1/health").json()
        assert h["alive"] and h["status"] == "ok"
        assert h["loop"]["cycles"] > 0 and h["loop"]["cycle_p99_us"] >= 120.0
        assert set(h["driver_counters"]) == {"rx", "tx"}
        assert h["mode"] == {"motion": "run", "reaction": "stop"}
        assert set(h["queues"]) == {"events"} and 0 <= h["queues"]["events"] < 10
        assert set(h["queue_peaks"]) == {"events"}
    contact = c.get("/v1/contact").json()
    assert [s["segment"] for s in contact["segments"]] == list(SEGMENTS)
    d = contact["segments"][1]
    assert d["state"] == "RUN" and not d["detected"] and d["disk"] is None
    assert d["thresholds"] == {"low": 5.0, "high": 15.0} and d["unit"] == "N"
    assert d["estimator"] == "gmo" and len(d["wrench"]["force"]) == 3
    assert d["diagnostic"] is None  # the GMO does not judge sources against each other
    segs = c.get("/v1/segments").json()
    assert [s["name"] for s in segs] == list(SEGMENTS) and segs[0]["n_coords"] == 6
    st = c.get("/v1/segments/distal/state").json()
    assert len(st["q"]) == 6 and len(st["backbone"][0]) == 3
    assert c.get("/v1/segments/elbow/state").status_code == 404


def test_health_reports_a_stalled_loop(rig: Rig, api: Api) -> None:
    rig.cycle()
    rig.service.stale_after_s = 0.01
    time.sleep(0.05)
    r = api.client.get("/v1/health")
    assert r.status_code == 503 and r.json()["status"] == "stalled"


def test_contact_stop_event_ack_flow(rig: Rig, api: Api) -> None:
    c = api.client
    rig.cycle()
    drive_to_stop(rig)
    assert rig.policy.segments[1].state == 2  # STOP in the loop at once
    assert rig.writer.flush(5.0)
    events = c.get("/v1/events", params={"since": 0}).json()
    stops = [e for e in events["events"] if e["kind"] == "stop"]
    assert len(stops) == 1
    stop = stops[0]
    assert stop["segment"] == "distal" and stop["state"] == "STOP" and not stop["acked"]
    assert events["next_since"] == events["last_id"] == stop["id"]
    contact = c.get("/v1/contact").json()["segments"][1]
    assert contact["state"] == "STOP" and contact["detected"] and contact["disk"] == 4
    assert contact["latch_id"] == stop["latch_id"] and contact["margin"] == -5.0

    url = f"/v1/events/{stop['id']}/ack"
    assert c.post(url).status_code == 401
    r = c.post(url, headers={"Authorization": "Bearer wrong-token-wrong-token"})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    # The contact persists: refused, logged, still latched.
    r = c.post(url, headers=api.auth, json={"by": "alice"})
    assert r.status_code == 409 and "contact still detected" in r.json()["detail"]
    refusal = rig.log.get(r.json()["refusal_id"])
    assert refusal is not None and refusal.kind.value == "ack_refused" and refusal.by == "alice"
    assert rig.policy.segments[1].state == 2

    rig.levels[1] = 0.0
    rig.cycle(10)  # contact released and clear for release_cycles
    r = c.post(url, headers=api.auth, json={"by": "alice"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["result"] == "released" and body["released"] == ["distal"]
    rig.cycle()
    assert c.get("/v1/contact").json()["segments"][1]["state"] == "RUN"
    after = c.get("/v1/events", params={"since": stop["id"]}).json()["events"]
    kinds = [e["kind"] for e in after]
    assert kinds[:1] == ["ack_refused"] and "ack" in kinds and "released" in kinds
    again = c.get("/v1/events", params={"since": stop["id"] - 1, "limit": 1}).json()["events"]
    assert again[0]["id"] == stop["id"] and again[0]["acked_by"] == "alice"
    # Exactly one ack per event.
    r = c.post(url, headers=api.auth)
    assert r.status_code == 409 and "acknowledged" in r.json()["detail"]
    assert c.post("/v1/events/99999/ack", headers=api.auth).status_code == 404


def test_event_is_visible_only_after_commit(rig: Rig, api: Api) -> None:
    """Events the loop produced are not served until the writer thread committed them."""
    rig.cycle()
    before = api.client.get("/v1/events").json()["last_id"]
    drive_to_stop(rig)
    assert rig.writer.flush(5.0)
    seen = api.client.get("/v1/events", params={"since": before}).json()["events"]
    for e in seen:
        assert rig.log.get(e["id"]) is not None
    assert any(e["kind"] == "stop" for e in seen)


def test_ack_of_non_latching_event_is_recorded(rig: Rig, api: Api) -> None:
    rig.levels[0] = 6.0
    rig.cycle(3)
    assert rig.writer.flush(5.0)
    onset = api.client.get("/v1/events").json()["events"][0]
    assert onset["kind"] == "contact_onset"
    r = api.client.post(f"/v1/events/{onset['id']}/ack", headers=api.auth)
    assert r.status_code == 200 and r.json()["result"] == "recorded"
    ack_id = r.json()["ack_id"]
    r = api.client.post(f"/v1/events/{ack_id}/ack", headers=api.auth)
    assert r.status_code == 409


def test_thresholds_get_put_and_validation(rig: Rig, api: Api) -> None:
    c = api.client
    rig.cycle()
    th = c.get("/v1/thresholds").json()
    assert th == {"unit": "N", "segments": {s: {"low": 5.0, "high": 15.0} for s in SEGMENTS}}
    new = {"segments": {"distal": {"low": 3.0, "high": 9.0}}}
    assert c.put("/v1/thresholds", json=new).status_code == 401
    r = c.put("/v1/thresholds", json=new, headers=api.auth)
    assert r.status_code == 200 and r.json()["segments"]["distal"] == {"low": 3.0, "high": 9.0}
    assert rig.policy.segments[1].high == 9.0
    rig.cycle()
    assert c.get("/v1/contact").json()["segments"][1]["thresholds"]["high"] == 9.0

    def bad(body: dict[str, object]) -> str:
        r = c.put("/v1/thresholds", json=body, headers=api.auth)
        assert r.status_code == 422, r.text
        return json.dumps(r.json()["detail"])

    assert "must be below" in bad({"segments": {"distal": {"low": 9.0, "high": 3.0}}})
    assert "greater than 0" in bad({"segments": {"distal": {"low": -1.0, "high": 3.0}}})
    assert "unknown segments" in bad({"segments": {"elbow": {"low": 1.0, "high": 3.0}}})
    bad({"segments": {}})
    assert rig.policy.segments[1].high == 9.0  # nothing changed by the refused calls
    kinds = [e.kind.value for e in rig.log.since(0)]
    assert kinds.count("thresholds") == 1


def test_mode(rig: Rig, api: Api) -> None:
    c = api.client
    assert c.get("/v1/mode").json() == {"motion": "run", "reaction": "stop"}
    assert c.put("/v1/mode", json={"motion": "hold"}).status_code == 401
    r = c.put("/v1/mode", json={"motion": "hold", "by": "bob"}, headers=api.auth)
    assert r.status_code == 200 and r.json()["motion"] == "hold" and rig.service.hold
    r = c.put("/v1/mode", json={"reaction": "compliance", "motion": "run"}, headers=api.auth)
    assert r.json() == {"motion": "run", "reaction": "compliance"} and not rig.service.hold
    assert c.put("/v1/mode", json={}, headers=api.auth).status_code == 422
    assert c.put("/v1/mode", json={"motion": "fly"}, headers=api.auth).status_code == 422
    rig.levels[1] = 20.0
    rig.cycle(3)
    assert rig.policy.segments[1].state == 3  # COMPLIANCE
    modes = [e for e in rig.log.since(0) if e.kind.value == "mode"]
    assert len(modes) == 2 and modes[0].by == "bob"


def test_stream_sends_contact_state_at_a_limited_rate(rig: Rig, api: Api) -> None:
    url = api.server.url.replace("http://", "ws://") + "/v1/stream?rate_hz=20"
    with rig.running(rate_hz=500.0):
        wait_for(lambda: rig.cycles > 0)
        with connect(url, open_timeout=5, close_timeout=2) as ws:
            start = time.monotonic()
            msgs = [json.loads(ws.recv(timeout=2.0)) for _ in range(6)]
            elapsed = time.monotonic() - start
    assert [s["segment"] for s in msgs[0]["segments"]] == list(SEGMENTS)
    seqs = [m["seq"] for m in msgs]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert elapsed >= 5 * (1 / 20) * 0.8  # rate-limited to 20 Hz


def test_openapi_operation_ids_are_stable(api: Api) -> None:
    spec = api.client.get("/openapi.json").json()
    ids = {op["operationId"] for path in spec["paths"].values() for op in path.values()}
    assert ids == {
        "get_health",
        "get_contact",
        "list_segments",
        "get_segment_state",
        "list_events",
        "ack_event",
        "get_mode",
        "set_mode",
        "get_thresholds",
        "set_thresholds",
    }


def test_create_app_refuses_no_token_outside_dev(rig: Rig) -> None:
    with pytest.raises(AuthConfigError):
        create_app(rig.service, ApiSettings(), None)
    app = create_app(rig.service, ApiSettings(dev=True), None)
    with ApiServer(app) as server:
        r = httpx.put(server.url + "/v1/mode", json={"motion": "hold"}, timeout=5)
        assert r.status_code == 200  # dev mode without a token: open


def test_nan_sample_stops_and_serialises_as_null(rig: Rig, api: Api) -> None:
    rig.cycle()
    rig.levels[0] = math.nan
    rig.cycle()
    assert rig.writer.flush(5.0)
    seg = api.client.get("/v1/contact").json()["segments"][0]
    assert seg["state"] == "STOP" and seg["level"] is None and seg["margin"] is None
    assert seg["faults"] == ["NON_FINITE_STATE"]
    (stop,) = [e for e in api.client.get("/v1/events").json()["events"] if e["kind"] == "stop"]
    assert stop["faults"] == ["NON_FINITE_STATE"] and stop["data"]["level"] is None


def test_concurrent_acks_release_once(rig: Rig, api: Api) -> None:
    drive_to_stop(rig)
    rig.levels[1] = 0.0
    rig.cycle(10)
    assert rig.writer.flush(5.0)
    (stop,) = [e for e in rig.log.since(0) if e.kind.value == "stop"]
    codes: list[int] = []

    def ack() -> None:
        with httpx.Client(base_url=api.server.url, timeout=5.0) as c:
            codes.append(c.post(f"/v1/events/{stop.id}/ack", headers=api.auth).status_code)

    threads = [threading.Thread(target=ack, name=f"crguard-test-ack{i}") for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert sorted(codes) == [200, 409, 409, 409]
    assert rig.policy.segments[1].state == 0  # RUN, not re-latched by a lost race
    assert [e.kind.value for e in rig.log.since(stop.id)].count("ack") == 1


def test_contact_read_after_a_release_shows_it(rig: Rig, api: Api) -> None:
    """An ack that answers `released` is visible in the next GET /v1/contact, even when the
    loop publishes slowly (25 ms a cycle here): the ack returns once a frame begun after the
    release is published."""
    drive_to_stop(rig)
    rig.levels[1] = 0.0
    rig.cycle(10)
    assert rig.writer.flush(5.0)
    (stop,) = [e for e in rig.log.since(0) if e.kind.value == "stop"]
    with rig.running(rate_hz=40.0):
        r = api.client.post(f"/v1/events/{stop.id}/ack", headers=api.auth)
        assert r.status_code == 200 and r.json()["released"] == ["distal"]
        distal = api.client.get("/v1/contact").json()["segments"][1]
    assert distal["segment"] == "distal" and distal["state"] == "RUN", distal


def test_stream_ends_when_the_server_stops(rig: Rig) -> None:
    rig.cycle()
    server = start_api(rig.service, ApiSettings(port=0), generate_token())
    url = server.url.replace("http://", "ws://") + "/v1/stream"
    try:
        with connect(url, open_timeout=5, close_timeout=2) as ws:
            assert json.loads(ws.recv(timeout=2.0))["segments"]
            start = time.monotonic()
            server.stop()
            assert time.monotonic() - start < 1.5
            with pytest.raises(ConnectionClosed):
                while True:
                    ws.recv(timeout=2.0)
    finally:
        server.stop()
