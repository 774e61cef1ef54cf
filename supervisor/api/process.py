"""The REST/WebSocket server in a process of its own (`api.process`, the default).

`ApiProcess` starts ``python -m crguard.supervisor.api.process CONTROL_FD CALL_FD`` with two
socket pairs: on the control pair the service sends the settings and the token, and the server
answers with the port it bound (or why it could not) and later stops on ``stop`` or when the
service's end closes (the service died); on the call pair its app's `RemoteService` calls the
service's `LocalService` through a `HandleBridge` thread.

Why: uvicorn, FastAPI and pydantic spend a large share of a 1 kHz cycle's budget in interpreter
time on every request. On a thread of the service's process that time holds the GIL the
real-time loop needs (docs/performance.md, "The service loop", has the figures). In a process of
its own the service's part of a request is the bridge's snapshot copy and two pickles.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from crguard.configs.process_env import become_helper_process
from crguard.supervisor.api.remote import HandleBridge
from crguard.supervisor.api.server import ServerError, http_url
from crguard.supervisor.handle import ServiceHandle
from crguard.supervisor.settings import ApiSettings

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _ServerSpec:
    settings: ApiSettings
    token: str | None
    segment_names: tuple[str, ...]


class ApiProcess:
    """The API server as a child process; the same `url`/`port`/`stop()` as `ApiServer`."""

    def __init__(self, service: ServiceHandle, settings: ApiSettings, token: str | None) -> None:
        self.service = service
        self.settings = settings
        self.host = settings.host
        self._token = token
        self.port: int | None = None
        self.process: subprocess.Popen[bytes] | None = None
        self._control: Connection | None = None
        self._bridge: HandleBridge | None = None

    @property
    def url(self) -> str:
        return http_url(self.host, self.port)

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None and self.port is not None

    def start(self, timeout: float = 30.0) -> ApiProcess:
        """:meth:`launch`, then :meth:`wait_serving`."""
        return self.launch().wait_serving(timeout)

    def launch(self) -> ApiProcess:
        """Start the server process and its bridge; returns at once (the process imports its
        web stack and binds meanwhile)."""
        if self.process is not None:
            raise ServerError("the server is already started")
        control, control_child = socket.socketpair()
        calls, calls_child = socket.socketpair()
        fds = (control_child.fileno(), calls_child.fileno())
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "crguard.supervisor.api.process", *map(str, fds)],
                pass_fds=fds, stdin=subprocess.DEVNULL)
        except OSError as exc:
            control.close()
            calls.close()
            raise ServerError(f"cannot start the API server process: {exc}") from exc
        finally:
            control_child.close()
            calls_child.close()
        self._control = Connection(control.detach())
        self._bridge = HandleBridge(self.service, Connection(calls.detach())).start()
        self._control.send(_ServerSpec(self.settings, self._token,
                                       tuple(self.service.segment_names)))
        return self

    def wait_serving(self, timeout: float = 30.0) -> ApiProcess:
        """Wait until the launched server accepts connections; ServerError with its reason
        (a port in use, …) when it cannot, or does not within ``timeout`` s."""
        if self.port is not None:
            return self
        if self._control is None or self.process is None:
            raise ServerError("the server is not launched")
        reason = f"it did not report serving within {timeout:.0f} s"
        try:
            if self._control.poll(timeout):
                kind, value = self._control.recv()
                if kind == "serving":
                    self.port = int(value)
                    log.info("API listening on %s (process %d)", self.url, self.process.pid)
                    return self
                reason = str(value)
        except (EOFError, OSError):
            reason = "it exited before serving"
        self.stop()
        raise ServerError(f"the API server failed to start: {reason}")

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the server to stop (closing streams), wait for its process, end the bridge."""
        proc, control, bridge = self.process, self._control, self._bridge
        if proc is None:
            return
        self.process = self._control = self._bridge = None
        if control is not None:
            with contextlib.suppress(OSError):
                control.send(("stop", None))
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.error("the API server process did not stop within %.1f s; killing it", timeout)
            proc.kill()
            proc.wait(5.0)
        if control is not None:
            control.close()
        if bridge is not None:
            bridge.stop(timeout)  # the server has exited: nothing more to answer
        self.port = None
        if proc.returncode not in (0, -signal.SIGKILL):
            log.warning("the API server process exited with code %s", proc.returncode)

    def close(self) -> None:
        self.stop()

    def __enter__(self) -> ApiProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def _serve(control_fd: int, calls_fd: int) -> int:
    """The server process: build the app on a `RemoteService`, serve until told to stop or
    until the service's process goes away."""
    become_helper_process("crguard-api")  # the service decides when its API stops
    from crguard.supervisor.api.app import create_app
    from crguard.supervisor.api.remote import RemoteService
    from crguard.supervisor.api.server import ApiServer

    control = Connection(control_fd)
    try:
        spec: _ServerSpec = control.recv()
        remote = RemoteService(Connection(calls_fd), spec.segment_names)
        app = create_app(remote, spec.settings, spec.token)
        server = ApiServer(app, spec.settings.host, spec.settings.port,
                           graceful_shutdown_s=spec.settings.graceful_shutdown_s).start()
    except Exception as exc:
        with contextlib.suppress(OSError):
            control.send(("error", f"{type(exc).__name__}: {exc}"))
        return 1
    control.send(("serving", server.port))
    try:
        while True:
            kind, _ = control.recv()
            if kind == "stop":
                break
    except (EOFError, OSError):
        log.error("the supervisor's process went away; stopping the API")
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    from crguard.supervisor.api.process import _serve as serve

    raise SystemExit(serve(int(sys.argv[1]), int(sys.argv[2])))
