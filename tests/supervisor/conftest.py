"""Fixtures of the supervisor tests: a real in-process service rig and a real API server.

The rig wires the real EventLog (SQLite in tmp_path), EventWriter, Policy, SnapshotBuffer and
LocalService; tests drive loop cycles themselves (deterministic) or on a background thread.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from crguard.supervisor.api import ApiServer, LocalService, create_app
from crguard.supervisor.api.process import ApiProcess
from crguard.supervisor.auth import generate_token
from crguard.supervisor.eventlog import EventLog, EventWriter
from crguard.supervisor.policy import Policy
from crguard.supervisor.settings import ApiSettings, PolicySettings, Thresholds
from crguard.supervisor.snapshot import SnapshotBuffer, layout_for

SEGMENTS = ("proximal", "distal")
DT = 1e-3  # s, the 1 kHz loop period


def policy_settings(**overrides: object) -> PolicySettings:
    base: dict[str, object] = dict(
        default_thresholds=Thresholds(low=5.0, high=15.0),
        debounce_cycles=3,
        release_cycles=5,
        hysteresis_factor=0.8,
    )
    base.update(overrides)
    return PolicySettings.model_validate(base)


class Rig:
    """The real service parts plus a deterministic stand-in for the loop's compute stage."""

    def __init__(self, db: Path, settings: PolicySettings | None = None) -> None:
        self.log = EventLog(db)
        self.writer = EventWriter(self.log).start()
        self.policy = Policy(settings or policy_settings(), SEGMENTS)
        self.layout = layout_for(SEGMENTS, ("gmo", "gmo"), driver_counters=("rx", "tx"))
        self.buffer = SnapshotBuffer(self.layout)
        self.service = LocalService(self.policy, self.log, self.writer, self.buffer)
        self.levels = [0.0] * len(SEGMENTS)
        self.faults = [0] * len(SEGMENTS)
        self.sensor_age_s = 0.0
        self.t = 0.0
        self.cycles = 0
        self._lock = threading.Lock()

    def cycle(self, n: int = 1) -> None:
        """Run n loop cycles with the current levels/faults."""
        for _ in range(n):
            with self._lock:
                frame = self.buffer.begin()
                frame.t = self.t
                frame.cycle = self.cycles
                self.service.step_policy(frame, self.t, self.levels, self.faults, self.sensor_age_s)
                for k, seg in enumerate(frame.segments):
                    contact = self.policy.segments[k].contact
                    seg.detected = contact
                    seg.disk = 4 if contact else 0
                    seg.s_c = 4 * 0.32 / 6 if contact else math.nan
                    seg.wrench[:3] = (self.levels[k], 0.0, 0.0)
                    seg.contact_point[:] = (0.0, 0.0, 0.2)
                    seg.residual[:] = self.levels[k] / 10.0
                    seg.residual_threshold[:] = 0.5
                    seg.q[:] = np.arange(seg.q.shape[0]) * 1e-3 * self.cycles
                    seg.backbone[:, 2] = np.linspace(0.0, 0.32, seg.backbone.shape[0])
                frame.driver_counters[:] = (self.cycles, self.cycles)
                frame.cycle_us = 120.0
                self.buffer.stats.record(120.0 + (self.cycles % 10), overrun=False)
                self.buffer.publish()
                self.t += DT
                self.cycles += 1

    @contextlib.contextmanager
    def running(self, rate_hz: float = 500.0) -> Iterator[None]:
        """Cycle on a background thread (for health and streams); always joined."""
        stop = threading.Event()

        def loop() -> None:
            while not stop.is_set():
                self.cycle()
                stop.wait(1.0 / rate_hz)

        thread = threading.Thread(target=loop, name="crguard-test-loop", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join(5.0)

    def close(self) -> None:
        self.service.close()
        self.log.close()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path / "events.sqlite3")
    try:
        yield r
    finally:
        r.close()


class Api:
    def __init__(self, server: ApiServer | ApiProcess, token: str) -> None:
        self.server = server
        self.token = token
        self.client = httpx.Client(base_url=server.url, timeout=5.0)
        self.auth = {"Authorization": f"Bearer {token}"}


@pytest.fixture(params=["thread", "process"])
def api(rig: Rig, request: pytest.FixtureRequest) -> Iterator[Api]:
    """The app served on a thread of this process, and from a process of its own calling the
    rig's LocalService through the bridge (``api.process``, the service's default)."""
    token = generate_token()
    settings = ApiSettings(port=0, stream_rate_hz=50.0)
    server: ApiServer | ApiProcess
    if request.param == "process":
        server = ApiProcess(rig.service, settings, token).start()
    else:
        server = ApiServer(create_app(rig.service, settings, token), "127.0.0.1", 0).start()
    a = Api(server, token)
    try:
        yield a
    finally:
        a.client.close()
        server.stop()


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    """Fail a test that leaves a crguard thread running."""
    before = {t.ident for t in threading.enumerate()}
    yield
    deadline = time.monotonic() + 2.0
    while True:
        leaked = [
            t.name
            for t in threading.enumerate()
            if t.ident not in before and t.name.startswith("crguard")
        ]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    assert not leaked, f"threads left running: {leaked}"


@pytest.fixture(scope="session")
def draw_chain_contact():
    """``draw(rng, rows, force_n) -> (segment, disk, chain node, wrench)``: a point contact
    of ``force_n`` N on the coupled chain ``rows`` (a ``ChainRows``) at a detectable disk
    (distal 2–6, proximal 5–6), in a random direction in the disk plane; the wrench (6,) in
    the disk's local frame."""
    def draw(rng: np.random.Generator, rows, force_n: float):
        segment = str(rng.choice(["distal", "proximal"]))
        disk = int(rng.integers(2, 7)) if segment == "distal" else int(rng.integers(5, 7))
        chain_disk = disk + (rows.parent_disks if segment == "distal" else 0)
        node = int(rows.chain.disk_nodes[0, chain_disk - 1])
        angle = rng.uniform(0.0, 2.0 * np.pi)
        wrench = np.array([force_n * np.cos(angle), force_n * np.sin(angle), 0.0, 0.0, 0.0, 0.0])
        return segment, disk, node, wrench
    return draw
