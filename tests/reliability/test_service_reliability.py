"""The running service (`crguard sim` in a child process, real HTTP): every mutating
operation of its OpenAPI schema refused without the token, no 5xx under schemathesis, and
no event a client saw lost to kill -9 during a contact."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from crguard.supervisor.reliability.rest import probe_unauthorized, schemathesis_server_errors
from crguard.supervisor.reliability.sim_process import SimProcess, kill9_during_contact

MUTATIONS = {"POST /v1/events/{event_id}/ack", "PUT /v1/mode", "PUT /v1/thresholds"}


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimProcess]:
    process = SimProcess(tmp_path_factory.mktemp("sim"), ["--duration", "300"]).start()
    try:
        yield process
    finally:
        process.stop()


def _state(client: httpx.Client) -> tuple[object, object]:
    """What the mutating operations change: the thresholds and the reaction mode."""
    return client.get("/v1/thresholds").json(), client.get("/v1/mode").json()["reaction"]


def test_every_mutation_without_the_token_is_refused(sim: SimProcess) -> None:
    with httpx.Client(base_url=sim.url, timeout=5.0) as client:
        before = _state(client)
        probe = probe_unauthorized(sim.url, sim.token)
        assert _state(client) == before
        assert set(probe.operations) >= MUTATIONS
        assert probe.sent >= 10 * len(MUTATIONS)
        assert probe.accepted == 0 and probe.not_401 == 0, probe.examples
        # with the token the same request is taken: the probe could have been accepted
        r = client.put("/v1/mode", json={"reaction": before[1]},
                       headers={"Authorization": f"Bearer {sim.token}"})
        assert r.status_code == 200, r.text


def test_schemathesis_finds_no_server_error(sim: SimProcess) -> None:
    result = schemathesis_server_errors(sim.url, sim.token, 15, derandomize=True)
    assert result.requests > 0 and all(result.by_operation.values()), result.by_operation
    assert result.server_errors == 0, result.examples


@pytest.mark.fault_injection
def test_kill9_during_a_contact_loses_no_seen_event(tmp_path: Path) -> None:
    result = kill9_during_contact(tmp_path)
    assert result.killed_at_t is not None and 1.0 <= result.killed_at_t <= 2.5
    assert result.seen > 0 and result.lost == 0, result.lost_ids
    assert result.logged_after_restart >= result.seen
    assert result.helpers_left_s["5s"] == 0  # the REST and rerun helpers end with it
    assert result.recording_error is None and result.recording_chunks


def test_an_event_id_beyond_sqlite_integers_is_a_422(sim: SimProcess) -> None:
    """Found by schemathesis: ``since`` above 2**63 - 1, and an ack's id outside SQLite's
    INTEGER, made sqlite raise (a 500)."""
    with httpx.Client(base_url=sim.url, timeout=5.0) as client:
        assert client.get("/v1/events", params={"since": 2**63}).status_code == 422
        assert client.get("/v1/events", params={"since": 2**63 - 1}).status_code == 200
        r = client.post(f"/v1/events/{2**63}/ack",
                        headers={"Authorization": f"Bearer {sim.token}"})
        assert r.status_code == 422
        # found by schemathesis at full size: an id below −2**63 was a 500 the same way
        for below in (-17479098048362352740233379840, -(2**63) - 1, -1, 0):
            r = client.post(f"/v1/events/{below}/ack", json={"by": "0"},
                            headers={"Authorization": f"Bearer {sim.token}"})
            assert r.status_code == 422, (below, r.status_code, r.text)
