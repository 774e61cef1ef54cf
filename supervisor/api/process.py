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
import itertools
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, NamedTuple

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


#: seconds to wait before each further try to start a REST process that died and does not
#: come back (the last repeats): a port another program took meanwhile, a broken install
RESTART_BACKOFF_S = (0.5, 1.0, 2.0, 5.0, 10.0, 30.0)


class _Server(NamedTuple):
    """One launched server process, its control end and the bridge answering its calls."""

    process: subprocess.Popen[bytes]
    control: Connection
    bridge: HandleBridge


class ApiProcess:
    """The API server as a child process; the same `url`/`port`/`stop()` as `ApiServer`.

    Once serving, a watch thread waits on the process: when it ends without `stop` (killed,
    crashed) the watch notes it in the event log (``note``, a ``LocalService.note``), starts
    a new one on the same port and notes that too, retrying after :data:`RESTART_BACKOFF_S`
    while it cannot. The loop never waits for any of this; `health_reason` says the REST
    front end is down meanwhile.
    """

    def __init__(self, service: ServiceHandle, settings: ApiSettings, token: str | None,
                 note: Callable[..., object] | None = None) -> None:
        self.service = service
        self.settings = settings
        self.host = settings.host
        self._token = token
        self._note = note
        self.port: int | None = None
        self._server: _Server | None = None
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._watch: threading.Thread | None = None
        #: times a dead server process was replaced by a serving one
        self.restarts = 0
        #: why the REST front end is down right now (None: serving, or never started)
        self.down: str | None = None

    @property
    def process(self) -> subprocess.Popen[bytes] | None:
        server = self._server
        return server.process if server is not None else None

    @property
    def bridge(self) -> HandleBridge | None:
        """The thread answering the current server process's calls."""
        server = self._server
        return server.bridge if server is not None else None

    @property
    def url(self) -> str:
        return http_url(self.host, self.port)

    @property
    def running(self) -> bool:
        proc = self.process
        return proc is not None and proc.poll() is None and self.port is not None

    def start(self, timeout: float = 30.0) -> ApiProcess:
        """:meth:`launch`, then :meth:`wait_serving`."""
        return self.launch().wait_serving(timeout)

    def launch(self) -> ApiProcess:
        """Start the server process and its bridge; returns at once (the process imports its
        web stack and binds meanwhile)."""
        if self._server is not None:
            raise ServerError("the server is already started")
        self._server = self._spawn(self.settings)
        return self

    def _spawn(self, settings: ApiSettings) -> _Server:
        control, control_child = socket.socketpair()
        calls, calls_child = socket.socketpair()
        fds = (control_child.fileno(), calls_child.fileno())
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "crguard.supervisor.api.process", *map(str, fds)],
                pass_fds=fds, stdin=subprocess.DEVNULL)
        except OSError as exc:
            control.close()
            calls.close()
            raise ServerError(f"cannot start the API server process: {exc}") from exc
        finally:
            control_child.close()
            calls_child.close()
        ctl = Connection(control.detach())
        bridge = HandleBridge(self.service, Connection(calls.detach())).start()
        ctl.send(_ServerSpec(settings, self._token, tuple(self.service.segment_names)))
        return _Server(proc, ctl, bridge)

    def wait_serving(self, timeout: float = 30.0) -> ApiProcess:
        """Wait until the launched server accepts connections; ServerError with its reason
        (a port in use, …) when it cannot, or does not within ``timeout`` s. From then on a
        server process that dies is replaced (see the class)."""
        if self.port is not None:
            return self
        server = self._server
        if server is None:
            raise ServerError("the server is not launched")
        try:
            self.port = self._await(server, timeout)
        except ServerError:
            self.stop()
            raise
        log.info("API listening on %s (process %d)", self.url, server.process.pid)
        self._watch = threading.Thread(target=self._watch_process, name="crguard-api-watch",
                                       daemon=True)
        self._watch.start()
        return self

    def _await(self, server: _Server, timeout: float) -> int:
        """The port ``server`` reports serving on; ServerError with its reason otherwise (a
        :meth:`stop` meanwhile ends the wait)."""
        reason = f"it did not report serving within {timeout:.0f} s"
        deadline = time.monotonic() + timeout
        try:
            while not server.control.poll(0.1):
                if time.monotonic() > deadline:
                    raise ServerError(f"the API server failed to start: {reason}")
                if self._stopping.is_set():
                    raise ServerError("the API server was stopped while starting")
            kind, value = server.control.recv()
            if kind == "serving":
                return int(value)
            reason = str(value)
        except (EOFError, OSError):
            reason = "it exited before serving"
        raise ServerError(f"the API server failed to start: {reason}")

    def _watch_process(self) -> None:
        """Replace the server process whenever it ends without :meth:`stop`."""
        while not self._stopping.is_set():
            server = self._server
            if server is None:
                return
            code = server.process.wait()
            with self._lock:
                if self._stopping.is_set() or self._server is not server:
                    return
                self._server = None
                self.down = f"the REST server process exited (code {code}); restarting it"
            log.error("the API server process exited with code %s; restarting it on port %s",
                      code, self.port)
            self._end(server, 1.0)
            self._record("REST server process exited; restarting it", exit_code=code,
                         port=self.port)
            if not self._restart():
                return

    def _restart(self) -> bool:
        """Start server processes on the same port until one serves (True) or stop (False)."""
        settings = self.settings.model_copy(update={"port": self.port})
        for attempt in itertools.count():
            try:
                server = self._spawn(settings)
            except ServerError as exc:
                reason = str(exc)
            else:
                try:
                    port = self._await(server, 30.0)
                except ServerError as exc:
                    self._end(server, 1.0)
                    reason = str(exc)
                else:
                    with self._lock:
                        if self._stopping.is_set():
                            self._end(server, 5.0)
                            return False
                        self._server = server
                        self.port = port
                        self.restarts += 1
                        self.down = None
                    log.info("API serving again on %s (process %d)", self.url,
                             server.process.pid)
                    self._record("REST server process restarted", port=port,
                                 restarts=self.restarts)
                    return True
            delay = RESTART_BACKOFF_S[min(attempt, len(RESTART_BACKOFF_S) - 1)]
            self.down = f"the REST server process cannot be restarted ({reason}); next try " \
                        f"in {delay:g} s"
            log.error("%s", self.down)
            if self._stopping.wait(delay):
                return False
        return False  # unreachable: the loop above runs until it returns

    def _record(self, message: str, **data: Any) -> None:
        if self._note is None:
            return
        try:
            self._note(message, **data)
        except Exception:  # the event log may be what failed; the log line above stays
            log.exception("could not log %r", message)

    def health_reason(self) -> str | None:
        """Why the REST front end is not serving now (None: it is)."""
        return self.down

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the server to stop (closing streams), wait for its process, end the bridge."""
        with self._lock:
            self._stopping.set()
            server, self._server = self._server, None
        watch, self._watch = self._watch, None
        if server is not None:
            self._end(server, timeout)
        if watch is not None and watch is not threading.current_thread():
            watch.join(timeout)
        self.port = None

    @staticmethod
    def _end(server: _Server, timeout: float) -> None:
        proc, control, bridge = server
        with contextlib.suppress(OSError):
            control.send(("stop", None))
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.error("the API server process did not stop within %.1f s; killing it", timeout)
            proc.kill()
            proc.wait(5.0)
        control.close()
        bridge.stop(timeout)  # the server has exited: nothing more to answer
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
