"""Run the API's uvicorn server on a background thread inside the service process.

The socket is bound before the thread starts, so port 0 works and `port` is the real one; the
thread runs its own asyncio loop; `stop()` asks uvicorn to exit and joins the thread.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import threading
import time
from types import TracebackType

import uvicorn
from fastapi import FastAPI

from crguard.supervisor.api.app import create_app
from crguard.supervisor.handle import ServiceHandle
from crguard.supervisor.settings import ApiSettings

log = logging.getLogger(__name__)


class ServerError(RuntimeError):
    """The API server failed to start or to stop in time."""


def http_url(host: str, port: int | None) -> str:
    """The server's base URL (IPv6 hosts bracketed); ServerError before it has a port."""
    if port is None:
        raise ServerError("the server is not started")
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


class ApiServer:
    """uvicorn on a daemon thread: `start()` returns once it accepts connections."""

    def __init__(
        self,
        app: FastAPI,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        log_level: str = "warning",
        graceful_shutdown_s: float = 2.0,
    ) -> None:
        self.app = app
        self.host = host
        self.requested_port = port
        self._config = uvicorn.Config(
            app,
            log_level=log_level,
            lifespan="on",
            timeout_graceful_shutdown=max(1, round(graceful_shutdown_s)),
            ws="websockets-sansio" if _has_sansio() else "auto",
            access_log=False,
        )
        self._server = uvicorn.Server(self._config)
        self._socket: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.port: int | None = None

    @property
    def url(self) -> str:
        return http_url(self.host, self.port)

    def start(self, timeout: float = 10.0) -> ApiServer:
        """Bind, start the thread, wait until uvicorn serves; raise ServerError on failure."""
        if self._thread is not None:
            raise ServerError("the server is already started")
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            # accepted connections inherit it: a response's header and body segments go out at
            # once instead of the body waiting for the client's delayed ACK (~40 ms on every
            # keep-alive request otherwise)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.bind((self.host, self.requested_port))
        except OSError as exc:
            sock.close()
            raise ServerError(f"cannot bind {self.host}:{self.requested_port}: {exc}") from exc
        sock.set_inheritable(True)
        self._socket = sock
        self.port = sock.getsockname()[1]
        self._thread = threading.Thread(target=self._run, name="crguard-api", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self._server.started:
            if self._error is not None or not self._thread.is_alive():
                self._cleanup()
                raise ServerError(f"the API server failed to start: {self._error!r}")
            if time.monotonic() > deadline:
                self.stop()
                raise ServerError(f"the API server did not start within {timeout} s")
            time.sleep(0.005)
        log.info("API listening on %s", self.url)
        return self

    def _run(self) -> None:
        try:
            asyncio.run(self._server.serve(sockets=[self._socket] if self._socket else None))
        except BaseException as exc:  # reported by start()/stop()
            self._error = exc
            log.exception("the API server thread ended with an error")

    def stop(self, timeout: float = 10.0) -> None:
        """Ask uvicorn to exit (closing streams), join the thread, close the socket."""
        thread = self._thread
        if thread is None:
            return
        self._server.should_exit = True
        thread.join(timeout)
        if thread.is_alive():
            self._server.force_exit = True
            thread.join(2.0)
        alive = thread.is_alive()
        self._cleanup()
        if alive:
            raise ServerError(f"the API server thread did not stop within {timeout} s")

    def _cleanup(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None
        self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and self._server.started

    def __enter__(self) -> ApiServer:
        return self.start()

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def start_api(
    service: ServiceHandle, settings: ApiSettings, token: str | None, *, timeout: float = 10.0
) -> ApiServer:
    """Build the app for `service` and serve it at settings.host:settings.port (0: any free
    port; read `.port`/`.url`). The caller stops it with `.stop()`."""
    app = create_app(service, settings, token)
    return ApiServer(
        app, settings.host, settings.port, graceful_shutdown_s=settings.graceful_shutdown_s
    ).start(timeout)


def _has_sansio() -> bool:
    try:
        import uvicorn.protocols.websockets.websockets_sansio_impl  # noqa: F401
    except ImportError:
        return False
    return True
