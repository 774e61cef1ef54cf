"""Faults injected into a running `crguard sim` from outside (its own processes, real HTTP):
the REST server process killed, the recording writer killed, the event log's disk full.
What each must leave is in `crguard.supervisor.reliability.process_faults`; these tests run
them and fail with the list of what went otherwise."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from crguard.supervisor.reliability.process_faults import (
    event_log_unwritable,
    recording_writer_killed,
    rest_process_killed,
)

pytestmark = [
    pytest.mark.fault_injection,
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="needs /proc and prlimit"),
]


def test_a_killed_rest_process_is_restarted_on_its_port_and_noted(tmp_path: Path) -> None:
    run = rest_process_killed(tmp_path)
    print(run.figures)
    assert run.passed, run.failures
    assert run.figures["restart_s"] < 15.0


def test_a_killed_recording_writer_degrades_health_and_the_loop_runs_on(tmp_path: Path
                                                                        ) -> None:
    run = recording_writer_killed(tmp_path)
    print(run.figures)
    assert run.passed, run.failures


def test_a_full_disk_holds_the_events_until_there_is_room_and_loses_none(tmp_path: Path
                                                                         ) -> None:
    run = event_log_unwritable(tmp_path)
    print(run.figures)
    assert run.passed, run.failures
    assert run.figures["event_log_failures"] > 0
