"""The background uvicorn runner: ephemeral ports, clean start/stop, bind errors."""

from __future__ import annotations

import socket
import threading

import httpx
import pytest

from crguard.supervisor.api import ApiServer, create_app
from crguard.supervisor.api.server import ServerError
from crguard.supervisor.auth import generate_token
from crguard.supervisor.settings import ApiSettings

from .conftest import Rig


def test_port_zero_start_stop_restartable(rig: Rig) -> None:
    app = create_app(rig.service, ApiSettings(port=0), generate_token())
    server = ApiServer(app, "127.0.0.1", 0)
    server.start()
    try:
        assert server.port and server.port > 0 and server.running
        assert httpx.get(server.url + "/v1/health", timeout=5).status_code == 200
        with pytest.raises(ServerError, match="already started"):
            server.start()
    finally:
        server.stop()
    assert not server.running
    assert not [t for t in threading.enumerate() if t.name == "crguard-api"]
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"http://127.0.0.1:{server.port}/v1/health", timeout=1)
    server.stop()  # idempotent


def test_bind_conflict_is_a_clear_error(rig: Rig) -> None:
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        app = create_app(rig.service, ApiSettings(), generate_token())
        with pytest.raises(ServerError, match="cannot bind"):
            ApiServer(app, "127.0.0.1", taken.getsockname()[1]).start()
    finally:
        taken.close()
