"""Test support: `leak_check`, an autouse pytest fixture failing tests that leak resources.

A test leaks when, at its end, a socket it created is still open, a python-can bus it created
was not shut down, or a thread it started is still alive after a short grace period. The
failure names each leaked object and where it was created; the fixture then closes what it
can, so one leak does not cascade into later tests. Reuse it from any conftest.py::

    from crguard.drivers.testing import leak_check  # noqa: F401  (autouse in that folder)

`LeakTracker` is the machinery, usable without pytest (e.g. around a supervisor run);
`wait_for` is a bounded wait for tests that must not sleep longer than needed.
Test-only module: it imports pytest.
"""

from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

THREAD_GRACE_S = 1.0
"""How long threads started by a test may take to finish after it returns."""


#: threads a library starts once per process at its first use and keeps for the process's life:
#: not a test's leak. "tqdm_monitor" is tqdm's progress-bar monitor, started by the first bar
#: (inductor shows one while it compiles a model package)
PROCESS_THREADS = frozenset({"tqdm_monitor"})


class LeakTracker:
    """Records sockets, python-can buses and threads created between `start()` and `stop()`."""

    def __init__(self, thread_grace_s: float = THREAD_GRACE_S) -> None:
        self.thread_grace_s = thread_grace_s
        self._sockets: list[tuple[socket.socket, str]] = []
        self._buses: list[tuple[can.BusABC, str]] = []
        self._threads_before: set[threading.Thread] = set()
        self._socket_init: Callable[..., None] | None = None
        self._bus_init: Callable[..., None] | None = None

    def start(self) -> None:
        if self._socket_init is not None:
            raise RuntimeError("LeakTracker already started")
        self._threads_before = set(threading.enumerate())
        sockets, buses = self._sockets, self._buses
        socket_init = socket.socket.__init__
        bus_init = can.BusABC.__init__

        def tracked_socket_init(sock: socket.socket, *args: Any, **kwargs: Any) -> None:
            socket_init(sock, *args, **kwargs)
            sockets.append((sock, _where()))

        def tracked_bus_init(bus: can.BusABC, *args: Any, **kwargs: Any) -> None:
            bus_init(bus, *args, **kwargs)
            buses.append((bus, _where()))

        self._socket_init, self._bus_init = socket_init, bus_init
        socket.socket.__init__ = tracked_socket_init  # type: ignore[method-assign,assignment]
        can.BusABC.__init__ = tracked_bus_init  # type: ignore[method-assign,assignment]

    def stop(self) -> list[str]:
        """Restore the patches, release leaked resources, and describe each leak."""
        if self._socket_init is None or self._bus_init is None:
            raise RuntimeError("LeakTracker was not started")
        socket.socket.__init__ = self._socket_init  # type: ignore[method-assign]
        can.BusABC.__init__ = self._bus_init  # type: ignore[method-assign]
        self._socket_init = self._bus_init = None
        leaks: list[str] = []
        for bus, where in self._buses:
            if not getattr(bus, "_is_shutdown", True):
                leaks.append(f"python-can bus {bus.channel_info!r} not shut down; created at\n"
                             f"{where}")
                bus.shutdown()
        for sock, where in self._sockets:
            if sock.fileno() != -1:
                leaks.append(f"socket {_describe_socket(sock)} not closed; created at\n{where}")
                sock.close()
        self._sockets.clear()
        self._buses.clear()
        deadline = time.monotonic() + self.thread_grace_s
        for thread in set(threading.enumerate()) - self._threads_before:
            if thread.name in PROCESS_THREADS:
                continue
            thread.join(max(0.0, deadline - time.monotonic()))
            if thread.is_alive():
                leaks.append(f"thread {thread.name!r} still running (daemon={thread.daemon}); "
                             f"stop and join it before the test ends")
        return leaks


def wait_for(condition: Callable[[], bool], timeout_s: float = 2.0,
             interval_s: float = 0.0005) -> bool:
    """Poll `condition` until it is true or `timeout_s` passes; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if condition():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)


def _where() -> str:
    frames = traceback.format_stack(limit=10)[:-2]
    return "".join(frames[-6:])


def _describe_socket(sock: socket.socket) -> str:
    try:
        return f"{sock.family.name}/{sock.type.name} bound to {sock.getsockname()!r}"
    except OSError:
        return f"fd {sock.fileno()}"


@pytest.fixture(autouse=True)
def leak_check() -> Iterator[LeakTracker]:
    """Fail the test if it leaks a socket, a python-can bus or a thread."""
    tracker = LeakTracker()
    tracker.start()
    try:
        yield tracker
    finally:
        leaks = tracker.stop()
    if leaks:
        pytest.fail("resource leak:\n" + "\n".join(leaks), pytrace=False)


class JsonLinesProcess:
    """A child process (``argv``) whose stdout is read as JSON lines without blocking.

    Used by the cross-process tests: ``read_events()`` drains what arrived, ``wait_event``
    waits (bounded) for an event matching a predicate and fails with the child's stderr if it
    exits first, ``stop()`` kills the child and closes its pipes.
    """

    def __init__(self, argv: list[str], name: str) -> None:
        self.name = name
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        if self.proc.stdout is None:
            raise RuntimeError("child process has no stdout pipe")
        self._fd = self.proc.stdout.fileno()
        os.set_blocking(self._fd, False)
        self._partial = b""
        self.events: list[dict[str, Any]] = []

    def read_events(self) -> list[dict[str, Any]]:
        while select.select([self._fd], [], [], 0)[0]:
            chunk = os.read(self._fd, 65536)
            if not chunk:
                break
            self._partial += chunk
        *lines, self._partial = self._partial.split(b"\n")
        self.events += [json.loads(line) for line in lines if line.strip()]
        return self.events

    def wait_event(self, predicate: Callable[[dict[str, Any]], bool], timeout_s: float = 10.0,
                   poll: Callable[[], object] | None = None) -> dict[str, Any]:
        found: list[dict[str, Any]] = []

        def check() -> bool:
            if poll is not None:
                poll()
            found[:] = [e for e in self.read_events() if predicate(e)]
            if not found and self.proc.poll() is not None:
                self.read_events()
                stderr = self.proc.stderr.read().decode() if self.proc.stderr else ""
                raise AssertionError(f"{self.name} exited ({self.proc.returncode}): {stderr}")
            return bool(found)

        if not wait_for(check, timeout_s, interval_s=0.002):
            raise AssertionError(f"no such event from {self.name} in {self.events}")
        return found[0]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=5)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def multicast_bus_config_or_skip(group: str, what: str) -> Any:
    """A ``udp_multicast`` CAN bus config on a fresh port, or skip the test (printing why)
    when a probe frame cannot make the round trip on this machine's loopback."""
    from .can_bus import CanBusConfig

    config = CanBusConfig(interface="udp_multicast", channel=group,
                          bus_kwargs={"port": free_udp_port()}, multicast_interface="127.0.0.1")
    a = b = None
    reason = ""
    try:
        a, b = config.open_bus(), config.open_bus()
        a.send(can.Message(arbitration_id=0x7FF, data=b"probe", is_extended_id=False))
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            msg = b.recv(0.05)
            if msg is not None and msg.arbitration_id == 0x7FF:
                break
        else:
            reason = "a probe frame sent on udp_multicast never arrived on loopback"
    except Exception as exc:  # any failure to open means: unavailable here
        reason = f"CAN udp_multicast unavailable here: {exc}"
    finally:
        for bus in (a, b):
            if bus is not None:
                bus.shutdown()
    if reason:
        print(f"SKIP {what}: {reason}")
        pytest.skip(reason)
    return config
