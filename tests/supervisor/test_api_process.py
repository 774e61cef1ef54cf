"""The API in a process of its own: what the thread-served API cannot show (the whole REST
suite in test_api.py runs against both): start-up refusals, a service that stops answering,
and a service process that dies."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from crguard.configs.process_env import HELPER_PROCESS_NICE
from crguard.supervisor.api.process import ApiProcess
from crguard.supervisor.api.server import ServerError
from crguard.supervisor.auth import generate_token
from crguard.supervisor.settings import ApiSettings

from .conftest import Rig


def test_a_port_in_use_is_a_clear_error_and_leaves_nothing_running(rig: Rig) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        server = ApiProcess(rig.service, ApiSettings(port=port), generate_token())
        with pytest.raises(ServerError, match=f"cannot bind 127.0.0.1:{port}"):
            server.start()
    assert server.process is None and not server.running


def test_calls_after_the_service_stops_answering_get_503(rig: Rig) -> None:
    rig.cycle(3)
    with ApiProcess(rig.service, ApiSettings(port=0), generate_token()) as server:
        with httpx.Client(base_url=server.url, timeout=5.0) as client:
            assert client.get("/v1/contact").status_code == 200
            bridge = server.bridge
            assert bridge is not None and bridge.calls >= 1
            assert server.process is not None  # below the loop under the normal scheduler
            assert (os.getpriority(os.PRIO_PROCESS, server.process.pid)
                    == min(19, os.getpriority(os.PRIO_PROCESS, 0) + HELPER_PROCESS_NICE))
            bridge.stop(5.0)  # the service's side stops answering
            r = client.get("/v1/contact")
            assert r.status_code == 503 and "supervisor unavailable" in r.json()["detail"]


HOST_SCRIPT = """
import sys, time
from pathlib import Path
from crguard.supervisor.handle import LocalService
from crguard.supervisor.api.process import ApiProcess
from crguard.supervisor.eventlog import EventLog, EventWriter
from crguard.supervisor.policy import Policy
from crguard.supervisor.settings import ApiSettings, PolicySettings, Thresholds
from crguard.supervisor.snapshot import SnapshotBuffer, layout_for

log = EventLog(Path(sys.argv[1]))
writer = EventWriter(log).start()
names = ("proximal", "distal")
policy = Policy(PolicySettings(default_thresholds=Thresholds(low=5.0, high=15.0)), names)
buffer = SnapshotBuffer(layout_for(names, ("gmo", "gmo")))
service = LocalService(policy, log, writer, buffer)
server = ApiProcess(service, ApiSettings(port=0), "t" * 32).start()
print(server.process.pid, server.url, flush=True)
time.sleep(600)
"""


def test_the_api_process_ends_when_the_service_process_dies(tmp_path: Path) -> None:
    host = subprocess.Popen([sys.executable, "-c", HOST_SCRIPT, str(tmp_path / "e.sqlite3")],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert host.stdout is not None
        api_pid, url = host.stdout.readline().split()
        assert httpx.get(url + "/v1/health", timeout=5.0).json()["status"] == "starting"
        host.send_signal(signal.SIGKILL)  # no clean-up code runs in the host
        host.wait(10.0)
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and _alive(int(api_pid)):
            time.sleep(0.05)
        assert not _alive(int(api_pid)), "the API process outlived the service's process"
        with pytest.raises(httpx.ConnectError):
            httpx.get(url + "/v1/health", timeout=2.0)
    finally:
        if host.poll() is None:
            host.kill()
            host.wait(10.0)


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie awaiting its reaper counts as ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
    except OSError:
        return os.path.exists(f"/proc/{pid}")
