"""Event log: durability, monotonic ids across restarts, append-only, acks, the writer."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from crguard.supervisor.eventlog import (
    AlreadyAcknowledged,
    EventLog,
    EventLogError,
    EventWriter,
    NotAcknowledgeable,
    UnknownEvent,
)
from crguard.supervisor.events import Event, EventKind, LoggedEvent, SegmentState


def stop(t: float = 1.0, seg: str = "distal") -> Event:
    return Event(
        EventKind.STOP,
        t,
        seg,
        SegmentState.STOP,
        latch_id=7,
        message="stop",
        data={"level": 20.0, "nan": float("nan")},
    )


def test_pragmas_wal_and_full_sync(tmp_path: Path) -> None:
    with EventLog(tmp_path / "e.db") as log:
        assert log._w.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert log._w.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL


def test_append_since_roundtrip(tmp_path: Path) -> None:
    with EventLog(tmp_path / "e.db") as log:
        assert log.last_id() == 0
        ids = [log.append(stop(t=i)) for i in range(5)]
        assert ids == sorted(ids) and len(set(ids)) == 5
        got = log.since(ids[1], limit=2)
        assert [e.id for e in got] == ids[2:4]
        e = got[0]
        assert e.kind is EventKind.STOP and e.state is SegmentState.STOP and e.latch_id == 7
        assert e.data == {"level": 20.0, "nan": None}
        assert log.last_id() == ids[-1]
        with pytest.raises(ValueError):
            log.since(0, limit=0)


def test_ids_continue_after_reopen(tmp_path: Path) -> None:
    path = tmp_path / "e.db"
    with EventLog(path) as log:
        first = [log.append(stop()) for _ in range(3)]
    with EventLog(path) as log:
        assert [e.id for e in log.since(0)] == first
        nxt = log.append(stop())
        assert nxt == first[-1] + 1


def test_event_is_on_disk_when_append_returns(tmp_path: Path) -> None:
    """A child process appends and dies at once (no close, no atexit): the row survives."""
    path = tmp_path / "e.db"
    code = textwrap.dedent(f"""
        import os
        from crguard.supervisor.eventlog import EventLog
        from crguard.supervisor.events import Event, EventKind
        log = EventLog({str(path)!r})
        i = log.append(Event(EventKind.SERVICE, 0.0, message="before crash"))
        print(i, flush=True)
        os._exit(0)
    """)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, check=True
    )
    event_id = int(out.stdout.strip())
    with EventLog(path) as log:
        e = log.get(event_id)
        assert e is not None and e.message == "before crash"


def test_append_only(tmp_path: Path) -> None:
    path = tmp_path / "e.db"
    with EventLog(path) as log:
        log.append(stop())
    conn = sqlite3.connect(path)
    try:
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute("UPDATE events SET message = 'x'")
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute("DELETE FROM events")
    finally:
        conn.close()


def test_ack_is_its_own_durable_row_once(tmp_path: Path) -> None:
    path = tmp_path / "e.db"
    with EventLog(path) as log:
        eid = log.append(stop())
        ack = log.ack(eid, "alice", t=2.0)
        assert ack.kind is EventKind.ACK and ack.ack_of == eid and ack.by == "alice"
        assert ack.id > eid
        with pytest.raises(AlreadyAcknowledged) as info:
            log.ack(eid, "bob")
        assert info.value.ack.id == ack.id
        with pytest.raises(UnknownEvent):
            log.ack(9999, "bob")
        with pytest.raises(NotAcknowledgeable):
            log.ack(ack.id, "bob")
    with EventLog(path) as log:
        e = log.get(eid)
        assert e is not None and e.acked_by == "alice" and e.ack_id == ack.id


def test_closed_log_refuses(tmp_path: Path) -> None:
    log = EventLog(tmp_path / "e.db")
    log.close()
    with pytest.raises(EventLogError):
        log.append(stop())
    log.close()  # idempotent


def test_concurrent_writer_and_reader(tmp_path: Path) -> None:
    with EventLog(tmp_path / "e.db") as log:
        n = 300
        seen: list[int] = []
        done = threading.Event()

        def reader() -> None:
            last = 0
            while not done.is_set() or last < n:
                for e in log.since(last, 50):
                    assert e.id > last
                    seen.append(e.id)
                    last = e.id
                if done.is_set() and log.last_id() == last:
                    break

        t = threading.Thread(target=reader, name="crguard-test-reader")
        t.start()
        for i in range(n):
            log.append(stop(t=i))
        done.set()
        t.join(10)
        assert not t.is_alive()
        assert seen == list(range(1, n + 1))


def test_writer_persists_before_publishing(tmp_path: Path) -> None:
    path = tmp_path / "e.db"
    published: list[LoggedEvent] = []
    on_disk: list[bool] = []

    def listener(batch: list[LoggedEvent]) -> None:
        # An independent connection must already see every published row.
        conn = sqlite3.connect(path)
        try:
            for e in batch:
                on_disk.append(
                    conn.execute("SELECT 1 FROM events WHERE id = ?", (e.id,)).fetchone()
                    is not None
                )
        finally:
            conn.close()
        published.extend(batch)

    with EventLog(path) as log:
        writer = EventWriter(log, on_commit=[listener]).start()
        try:
            for i in range(50):
                writer.submit(stop(t=i))
            assert writer.flush(5.0)
            assert writer.committed == 50
            assert [e.t for e in published] == [float(i) for i in range(50)]
            assert all(on_disk)
            assert writer.last_committed_id == log.last_id()
        finally:
            writer.close()
        assert not writer.running


def test_writer_reports_its_queue_depth(tmp_path: Path) -> None:
    """What `/v1/health` shows under ``queues.events``: submitted, not yet taken."""
    with EventLog(tmp_path / "e.db") as log:
        writer = EventWriter(log)
        for i in range(7):
            writer.submit(stop(t=i))
        assert writer.queued() == 7 and writer.peak == 7  # no thread yet: all waiting
        writer.start()
        try:
            assert writer.flush(5.0)
            assert writer.queued() == 0 and writer.committed == 7 and writer.peak == 7
        finally:
            writer.close()


def test_writer_close_commits_the_queue(tmp_path: Path) -> None:
    with EventLog(tmp_path / "e.db") as log:
        writer = EventWriter(log).start()
        for i in range(20):
            writer.submit(stop(t=i))
        writer.close()
        assert len(log.since(0, 100)) == 20


def test_writer_survives_a_failing_listener(tmp_path: Path) -> None:
    def bad(_: list[LoggedEvent]) -> None:
        raise RuntimeError("listener bug")

    with EventLog(tmp_path / "e.db") as log:
        writer = EventWriter(log, on_commit=[bad]).start()
        try:
            writer.submit(stop())
            writer.submit(stop())
            assert writer.flush(5.0)
            assert writer.committed == 2
        finally:
            writer.close()


def test_writer_reports_failures_and_does_not_hang_on_a_closed_log(tmp_path: Path) -> None:
    log = EventLog(tmp_path / "e.db")
    writer = EventWriter(log).start()
    try:
        log.close()
        writer.submit(stop())
        assert writer.flush(5.0)
        assert writer.failures == 1 and writer.last_error and "closed" in writer.last_error
        assert writer.committed == 0
    finally:
        writer.close(5.0)
    assert not writer.running
