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


def test_keep_alive_connections_send_without_nagle(rig: Rig) -> None:
    """The listening socket has TCP_NODELAY, which its connections inherit: without it every
    keep-alive request waited for the client's delayed ACK (48 ms median measured through
    `crguard sim` with httpx, 4.6 ms with it). Several requests on one connection all answer."""
    app = create_app(rig.service, ApiSettings(port=0), generate_token())
    with ApiServer(app, "127.0.0.1", 0) as server:
        assert server._socket is not None
        assert server._socket.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
        with httpx.Client(base_url=server.url, timeout=5) as client:  # one kept-alive connection
            for path in ("/v1/health", "/v1/health", "/v1/health"):
                assert client.get(path).status_code == 200
