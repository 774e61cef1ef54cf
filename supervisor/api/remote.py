"""A `ServiceHandle` across a process boundary: the REST server's process calls the service's
`LocalService` over a socket.

`HandleBridge` runs in the service's process: one thread answers calls from the API process,
one at a time, with the local handle's methods (a whitelist, `CALLS`). `RemoteService` is the
handle the API process's app is built on: each method is one round trip (a pickled call out,
the pickled value or exception back). The service's process then spends a snapshot copy and
two small pickles per REST read, a small part of the interpreter time the whole HTTP, routing,
validation and JSON work of the request would take on a thread beside the loop
(docs/performance.md, "The service loop").
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import socket
import threading
from collections.abc import Mapping
from multiprocessing.connection import Connection
from typing import Any

from crguard.supervisor.events import LoggedEvent
from crguard.supervisor.handle import Mode, Motion, ServiceHandle, ServiceHealth
from crguard.supervisor.settings import Reaction, Thresholds
from crguard.supervisor.snapshot import Snapshot

log = logging.getLogger(__name__)

#: the handle methods the API process may call, plus the event log's two reads
CALLS = frozenset({"snapshot", "health", "ack", "mode", "set_mode", "thresholds",
                   "set_thresholds", "events_since", "last_event_id"})


class RemoteError(RuntimeError):
    """The service's process did not answer (it is gone, or the call could not be sent)."""


class HandleBridge:
    """The service's side: answers `RemoteService` calls on ``conn`` with ``handle``."""

    def __init__(self, handle: ServiceHandle, conn: Connection) -> None:
        self.handle = handle
        self.conn = conn
        self.calls = 0
        self._thread = threading.Thread(target=self._serve, name="crguard-api-bridge",
                                        daemon=True)

    def start(self) -> HandleBridge:
        self._thread.start()
        return self

    def stop(self, timeout: float | None = None) -> None:
        """Stop answering: shut the socket down (the API process's calls then fail, and the
        thread's wait ends), join the thread, close the connection."""
        with contextlib.suppress(OSError):
            dup = socket.socket(fileno=os.dup(self.conn.fileno()))
            with dup:
                dup.shutdown(socket.SHUT_RDWR)
        self._thread.join(timeout)
        self.conn.close()

    def _serve(self) -> None:
        conn = self.conn
        while True:
            try:
                name, args, kwargs = conn.recv()
            except (EOFError, OSError):
                return  # the API process has gone or closed its end
            try:
                reply: tuple[str, Any] = ("ok", self._call(name, args, kwargs))
            except Exception as exc:  # the caller re-raises it (AckRefused, UnknownEvent, …)
                reply = ("raise", exc)
            self.calls += 1
            try:
                conn.send(reply)
            except (pickle.PicklingError, TypeError, AttributeError) as exc:
                conn.send(("raise", RuntimeError(f"{name}: reply not transferable: {exc}")))
            except OSError:
                return

    def _call(self, name: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        if name not in CALLS:
            raise AttributeError(f"no remote call {name!r}")
        handle = self.handle
        if name == "events_since":
            return handle.event_log.since(*args, **kwargs)
        if name == "last_event_id":
            return handle.event_log.last_id()
        return getattr(handle, name)(*args, **kwargs)


class _RemoteEvents:
    """`RemoteService.event_log`: the two reads the routes make, over the bridge."""

    def __init__(self, remote: RemoteService) -> None:
        self._remote = remote

    def since(self, after_id: int = 0, limit: int = 100) -> list[LoggedEvent]:
        events: list[LoggedEvent] = self._remote._call("events_since", after_id, limit)
        return events

    def last_id(self) -> int:
        return int(self._remote._call("last_event_id"))


class RemoteService(ServiceHandle):
    """The API process's handle: every call a round trip to the service's `HandleBridge`.

    Thread-safe (one lock serializes the round trips on the one connection). A service that
    is gone raises :class:`RemoteError`, which the app answers with 503.
    """

    def __init__(self, conn: Connection, segment_names: tuple[str, ...]) -> None:
        self._conn = conn
        self._names = tuple(segment_names)
        self._lock = threading.Lock()
        self._events = _RemoteEvents(self)

    def _call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        with self._lock:
            try:
                self._conn.send((name, args, kwargs))
                kind, value = self._conn.recv()
            except (EOFError, OSError) as exc:
                raise RemoteError(f"the supervisor's process did not answer {name}: {exc}"
                                  ) from exc
        if kind == "raise":
            raise value
        return value

    @property
    def segment_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def event_log(self) -> Any:  # the routes read `since` and `last_id` only
        return self._events

    def snapshot(self) -> Snapshot | None:
        snap: Snapshot | None = self._call("snapshot")
        return snap

    def health(self) -> ServiceHealth:
        health: ServiceHealth = self._call("health")
        return health

    def ack(self, event_id: int, by: str) -> Any:
        return self._call("ack", event_id, by)

    def mode(self) -> Mode:
        mode: Mode = self._call("mode")
        return mode

    def set_mode(self, *, motion: Motion | None, reaction: Reaction | None, by: str) -> Mode:
        mode: Mode = self._call("set_mode", motion=motion, reaction=reaction, by=by)
        return mode

    def thresholds(self) -> dict[str, Thresholds]:
        out: dict[str, Thresholds] = self._call("thresholds")
        return out

    def set_thresholds(self, update: Mapping[str, Thresholds], by: str) -> dict[str, Thresholds]:
        out: dict[str, Thresholds] = self._call("set_thresholds", dict(update), by)
        return out


__all__ = ["CALLS", "HandleBridge", "RemoteError", "RemoteService"]
