"""Durable, append-only event log (SQLite, WAL, synchronous=FULL) and its background writer.

Ids are monotonic integers (AUTOINCREMENT: never reused, also across restarts). `append` returns
only after the row is committed and fsynced, so no reader can see an event that is not on disk:
readers use their own connection and SQLite shows them committed rows only. Rows are never
updated or deleted (triggers refuse it); an acknowledgement is a row of its own (`kind = 'ack'`,
`ack_of` naming the acknowledged event), at most one per event.

The 1 kHz loop must not wait on fsync: it hands events to `EventWriter.submit`, which queues them
for a dedicated thread that commits them in batches and only then publishes them.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from crguard.supervisor.events import Event, EventKind, LoggedEvent, SegmentState

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    wall_time REAL NOT NULL,
    kind TEXT NOT NULL,
    t REAL NOT NULL,
    segment TEXT,
    state TEXT,
    faults INTEGER NOT NULL DEFAULT 0,
    latch_id INTEGER NOT NULL DEFAULT 0,
    message TEXT NOT NULL DEFAULT '',
    data TEXT NOT NULL DEFAULT '{}',
    ack_of INTEGER REFERENCES events(id),
    by TEXT
);
CREATE UNIQUE INDEX IF NOT EXISTS events_one_ack ON events(ack_of) WHERE kind = 'ack';
CREATE TRIGGER IF NOT EXISTS events_no_update BEFORE UPDATE ON events
BEGIN SELECT RAISE(ABORT, 'the event log is append-only'); END;
CREATE TRIGGER IF NOT EXISTS events_no_delete BEFORE DELETE ON events
BEGIN SELECT RAISE(ABORT, 'the event log is append-only'); END;
"""

_COLUMNS = (
    "e.id, e.wall_time, e.kind, e.t, e.segment, e.state, e.faults, e.latch_id, "
    "e.message, e.data, e.ack_of, e.by, a.id, a.by"
)
_SELECT = (
    f"SELECT {_COLUMNS} FROM events e LEFT JOIN events a ON a.ack_of = e.id AND a.kind = 'ack' "
)


class EventLogError(RuntimeError):
    """The event log could not be opened or written."""


class UnknownEvent(KeyError):
    """No event with that id."""


class AlreadyAcknowledged(EventLogError):
    """The event has an acknowledgement already (the log keeps exactly one per event)."""

    def __init__(self, event_id: int, ack: LoggedEvent) -> None:
        super().__init__(f"event {event_id} was acknowledged by {ack.by!r} (ack id {ack.id})")
        self.event_id = event_id
        self.ack = ack

    def __reduce__(self) -> tuple[Any, ...]:  # to the API's process and back
        return type(self), (self.event_id, self.ack)


class NotAcknowledgeable(EventLogError):
    """Acknowledgement rows themselves cannot be acknowledged."""


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return _sanitize(value.tolist())
    return str(value)


def _dump(data: dict[str, Any]) -> str:
    """JSON of event data; non-finite floats become null (JSON has no NaN)."""
    return json.dumps(
        _sanitize(data), default=_json_default, allow_nan=False, separators=(",", ":")
    )


def _sanitize(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _sanitize(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_sanitize(v) for v in value]
    return value


def _row(r: Sequence[Any]) -> LoggedEvent:
    return LoggedEvent(
        id=r[0],
        wall_time=r[1],
        kind=EventKind(r[2]),
        t=r[3],
        segment=r[4],
        state=SegmentState[r[5]] if r[5] is not None else None,
        faults=r[6],
        latch_id=r[7],
        message=r[8],
        data=json.loads(r[9]),
        ack_of=r[10],
        by=r[11],
        ack_id=r[12],
        acked_by=r[13],
    )


class EventLog:
    """The SQLite event log: one write connection and one read connection, each under a lock.

    Thread-safe. Open with `EventLog(path)`; use as a context manager or call `close()`.
    """

    def __init__(self, path: str | Path, *, busy_timeout_s: float = 5.0) -> None:
        self.path = Path(path)
        self._write_lock = threading.Lock()
        self._read_lock = threading.Lock()
        try:
            if str(self.path) != ":memory:":
                self.path.parent.mkdir(parents=True, exist_ok=True)
            self._w = sqlite3.connect(
                str(self.path),
                isolation_level=None,
                check_same_thread=False,
                timeout=busy_timeout_s,
            )
            mode = self._w.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise EventLogError(f"{self.path}: SQLite refused WAL mode (got {mode!r})")
            self._w.execute("PRAGMA synchronous=FULL")
            self._w.execute("PRAGMA foreign_keys=ON")
            self._w.executescript(_SCHEMA)
            self._w.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
            self._r = sqlite3.connect(
                str(self.path),
                isolation_level=None,
                check_same_thread=False,
                timeout=busy_timeout_s,
            )
            self._r.execute("PRAGMA query_only=ON")
        except sqlite3.Error as exc:
            raise EventLogError(f"cannot open the event log at {self.path}: {exc}") from exc
        self._closed = False

    # -- writing -----------------------------------------------------------------------------

    def append(self, event: Event) -> int:
        """Commit `event` durably; return its id."""
        return self.append_many((event,))[0]

    def append_many(self, events: Iterable[Event]) -> list[int]:
        """Commit several events in one transaction (one fsync); return their ids in order."""
        now = time.time()
        rows = [
            (
                now,
                e.kind.value,
                float(e.t),
                e.segment,
                e.state.name if e.state is not None else None,
                int(e.faults),
                int(e.latch_id),
                e.message,
                _dump(e.data),
                e.ack_of,
                e.by,
            )
            for e in events
        ]
        if not rows:
            return []
        with self._write_lock:
            self._check_open()
            try:
                self._w.execute("BEGIN IMMEDIATE")
                ids = []
                for row in rows:
                    cur = self._w.execute(
                        "INSERT INTO events (wall_time, kind, t, segment, state, faults, "
                        "latch_id, message, data, ack_of, by) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                        row,
                    )
                    if cur.lastrowid is None:
                        raise EventLogError("SQLite returned no row id")
                    ids.append(cur.lastrowid)
                self._w.execute("COMMIT")
            except BaseException:
                if self._w.in_transaction:
                    self._w.execute("ROLLBACK")
                raise
        return ids

    def ack(
        self,
        event_id: int,
        by: str,
        *,
        t: float = 0.0,
        message: str = "",
        data: dict[str, Any] | None = None,
        also: Sequence[Event] = (),
    ) -> LoggedEvent:
        """Append the acknowledgement of `event_id` by `by`; return the committed ack row.

        `also`: events committed in the same transaction after the ack (e.g. RELEASED).
        Raises UnknownEvent, NotAcknowledgeable (an acknowledgement row) or AlreadyAcknowledged.
        """
        target = self.check_ackable(event_id)
        event = Event(
            kind=EventKind.ACK,
            t=t,
            segment=target.segment,
            state=None,
            latch_id=target.latch_id,
            message=message or f"ack of event {event_id} by {by}",
            data=data or {},
            ack_of=event_id,
            by=by,
        )
        try:
            ack_id = self.append_many((event, *also))[0]
        except sqlite3.IntegrityError:
            # Another ack committed since check_ackable; the unique index refused this one.
            self.check_ackable(event_id)
            raise
        row = self.get(ack_id)
        if row is None:
            raise EventLogError(f"ack {ack_id} not readable after commit")
        return row

    def check_ackable(self, event_id: int) -> LoggedEvent:
        """The event `event_id` if it can be acknowledged; else raise (see `ack`)."""
        target = self.get(event_id)
        if target is None:
            raise UnknownEvent(event_id)
        if target.kind in (EventKind.ACK, EventKind.ACK_REFUSED):
            raise NotAcknowledgeable(f"event {event_id} is itself an acknowledgement")
        if target.ack_id is not None:
            existing = self.get(target.ack_id)
            if existing is None:
                raise EventLogError(f"ack {target.ack_id} of event {event_id} vanished")
            raise AlreadyAcknowledged(event_id, existing)
        return target

    # -- reading -----------------------------------------------------------------------------

    def get(self, event_id: int) -> LoggedEvent | None:
        with self._read_lock:
            self._check_open()
            return self._get(self._r, event_id)

    def since(self, after_id: int = 0, limit: int = 100) -> list[LoggedEvent]:
        """Committed events with id > after_id, oldest first, at most `limit`."""
        if limit < 1:
            raise ValueError(f"limit must be at least 1, got {limit}")
        with self._read_lock:
            self._check_open()
            cur = self._r.execute(
                _SELECT + "WHERE e.id > ? ORDER BY e.id LIMIT ?", (int(after_id), int(limit))
            )
            return [_row(r) for r in cur.fetchall()]

    def last_id(self) -> int:
        """Id of the newest committed event, 0 for an empty log."""
        with self._read_lock:
            self._check_open()
            r = self._r.execute("SELECT COALESCE(MAX(id), 0) FROM events").fetchone()
            return int(r[0])

    @staticmethod
    def _get(conn: sqlite3.Connection, event_id: int) -> LoggedEvent | None:
        r = conn.execute(_SELECT + "WHERE e.id = ?", (int(event_id),)).fetchone()
        return _row(r) if r is not None else None

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise EventLogError(f"the event log at {self.path} is closed")

    def close(self) -> None:
        with self._write_lock, self._read_lock:
            if self._closed:
                return
            self._closed = True
            self._r.close()
            self._w.close()

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Flush:
    __slots__ = ("done",)

    def __init__(self) -> None:
        self.done = threading.Event()


_STOP = object()


class EventWriter:
    """Commits events handed over by the real-time loop on a thread of its own.

    `submit` never blocks on disk. The thread drains the queue, commits the batch in one
    transaction and only then calls the `on_commit` listeners (snapshot, recording, streams):
    persist before publish. A failing commit is retried with back-off; events stay queued.
    """

    def __init__(
        self,
        event_log: EventLog,
        *,
        max_batch: int = 256,
        on_commit: Sequence[Callable[[list[LoggedEvent]], None]] = (),
    ) -> None:
        self.event_log = event_log
        self.max_batch = max_batch
        self._listeners = list(on_commit)
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self.committed = 0
        self.last_committed_id = 0
        self.failures = 0  # failed commit attempts since start
        self.failing = False  # the latest commit attempt failed
        self.last_error: str | None = None
        #: the most items the queue held at once (after a submit), since start
        self.peak = 0

    def add_listener(self, listener: Callable[[list[LoggedEvent]], None]) -> None:
        """Register a callback for committed batches (from then on)."""
        self._listeners.append(listener)

    def start(self) -> EventWriter:
        if self._thread is not None:
            raise RuntimeError("the event writer is already started")
        self._thread = threading.Thread(target=self._run, name="crguard-eventlog", daemon=True)
        self._thread.start()
        return self

    def submit(self, event: Event) -> None:
        """Queue `event` for commit; returns at once (safe from the real-time loop)."""
        self._queue.put(event)
        depth = self._queue.qsize()
        if depth > self.peak:
            self.peak = depth

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until everything submitted before this call is committed; False on timeout."""
        if self._thread is None or not self._thread.is_alive():
            return self._queue.empty()
        marker = _Flush()
        self._queue.put(marker)
        return marker.done.wait(timeout)

    def close(self, timeout: float = 5.0) -> None:
        """Commit what is queued, then stop the thread."""
        if self._thread is None:
            return
        self._queue.put(_STOP)
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error(
                "event writer did not stop within %.1f s; %d events may be unwritten",
                timeout,
                self._queue.qsize(),
            )
        self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def queued(self) -> int:
        """Items submitted and not yet taken by the writer thread (approximate)."""
        return self._queue.qsize()

    def publish(self, logged: list[LoggedEvent]) -> None:
        """Hand rows committed elsewhere (acks, operator changes) to the listeners."""
        for listener in self._listeners:
            try:
                listener(logged)
            except Exception:  # a listener must never stop the log
                log.exception("event listener %r failed", listener)

    def _run(self) -> None:
        stopping = False
        while not stopping:
            first = self._queue.get()
            batch: list[Event] = []
            markers: list[_Flush] = []
            item = first
            while True:
                if item is _STOP:
                    stopping = True
                elif isinstance(item, _Flush):
                    markers.append(item)
                else:
                    batch.append(item)
                if len(batch) >= self.max_batch:
                    break
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
            if batch:
                self._commit(batch, give_up=stopping)
            for m in markers:
                m.done.set()

    def _commit(self, batch: list[Event], *, give_up: bool) -> None:
        delay = 0.01
        attempts = 0
        while True:
            try:
                ids = self.event_log.append_many(batch)
                break
            except (sqlite3.Error, EventLogError) as exc:
                attempts += 1
                self.failures += 1
                self.failing = True
                self.last_error = str(exc)
                if self.event_log.closed or (give_up and attempts > 3):
                    log.error("event log commit failed (%s); %d events lost", exc, len(batch))
                    return
                log.error("event log commit failed (%s); retrying in %.2f s", exc, delay)
                time.sleep(delay)
                delay = min(delay * 2, 1.0)
        self.failing = False
        self.committed += len(ids)
        self.last_committed_id = ids[-1]
        if not self._listeners:
            return
        self.publish([e for e in (self.event_log.get(i) for i in ids) if e is not None])
