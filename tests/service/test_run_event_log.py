"""Each run keeps its own event log, beside its recording, by default (issue 18)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from crguard.supervisor.recording import events_path_beside

from .conftest import Rig, wait


def test_a_new_log_beside_the_recording_never_an_existing_one(tmp_path: Path) -> None:
    rrd = tmp_path / "crguard-20250101T000000Z.rrd"
    first = events_path_beside(rrd)
    assert first == tmp_path / "crguard-20250101T000000Z.events.sqlite3"
    first.write_bytes(b"")
    assert events_path_beside(rrd) == tmp_path / "crguard-20250101T000000Z-2.events.sqlite3"


def test_two_runs_two_logs(rig_factory: Callable[..., Rig], tmp_path: Path) -> None:
    own = ("eventlog.path=null", "recording.enabled=false",
           f"recording.directory={tmp_path / 'recordings'}")
    first = rig_factory(*own).start(settle_s=0.0)
    assert wait(lambda: bool(first.events("service")), 5.0)
    first.service.stop()
    log_a = first.service.event_log.path
    second = rig_factory(*own)
    log_b = second.service.event_log.path
    assert log_a != log_b
    assert log_a.parent == log_b.parent == tmp_path / "recordings"
    assert log_a.name.endswith(".events.sqlite3") and log_b.name.endswith(".events.sqlite3")
    assert second.events() == []  # nothing of the first run in the second run's log
