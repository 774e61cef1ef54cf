"""Sequence tracker edge cases and the leak-check fixture's own behaviour."""

from __future__ import annotations

import socket
import threading
import uuid

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crguard.drivers.sequence import LATE, SequenceTracker
from crguard.drivers.testing import LeakTracker

# Deterministic examples (same on every run and machine); no deadline on slow CI machines.
DETERMINISTIC = settings(derandomize=True, database=None, deadline=None)


def test_tracker_wraps_and_classifies() -> None:
    t = SequenceTracker(2**32, 64)
    assert t.update(2**32 - 2) == 0
    assert t.update(2**32 - 1) == 0
    assert t.update(1) == 1  # wrapped, 0 lost
    assert t.update(0) == LATE
    assert t.update(1) == LATE  # duplicate
    assert t.update(1_000_000) == 1_000_000 - 2
    assert t.update(5) == 0 and t.resyncs == 1  # restart far backwards


def test_a_jump_beyond_max_gap_is_a_restart_not_lost_packets() -> None:
    t = SequenceTracker(2**32, 64, max_gap=65_536)
    assert t.update(10) == 0
    assert t.update(10 + 65_537) == 65_536 and t.resyncs == 0  # an outage of that length
    assert t.update(2**31) == 0 and t.resyncs == 1  # no outage is that long
    assert t.update(2**31 + 3) == 2  # counting goes on from the re-adopted number
    with pytest.raises(ValueError):
        SequenceTracker(2**32, 64, max_gap=-1)


@DETERMINISTIC
@given(st.integers(0, 255), st.lists(st.integers(1, 100), max_size=50))
def test_8bit_counter_gaps_add_up(start: int, steps: list[int]) -> None:
    t = SequenceTracker(256, 16)
    t.update(start)
    seq, lost = start, 0
    for step in steps:
        seq = (seq + step) % 256
        lost += t.update(seq)
    assert lost == sum(s - 1 for s in steps)


def test_tracker_refuses_bad_parameters() -> None:
    with pytest.raises(ValueError):
        SequenceTracker(100, 0)
    with pytest.raises(ValueError):
        SequenceTracker(256, 128)


def test_leak_tracker_reports_and_releases_each_kind() -> None:
    tracker = LeakTracker(thread_grace_s=0.05)
    tracker.start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bus = can.Bus(interface="virtual", channel=f"leak-{uuid.uuid4().hex}")
    release = threading.Event()
    thread = threading.Thread(target=release.wait, name="leaky-worker")
    thread.start()
    closed_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    closed_sock.close()
    try:
        leaks = tracker.stop()
    finally:
        release.set()
        thread.join()
    assert len(leaks) == 3
    assert any("python-can bus" in leak for leak in leaks)
    assert any("socket" in leak and "test_sequence_and_leaks.py" in leak for leak in leaks)
    assert any("leaky-worker" in leak for leak in leaks)
    assert sock.fileno() == -1 and bus._is_shutdown  # released so later tests stay clean


def test_leak_tracker_is_quiet_for_clean_code() -> None:
    tracker = LeakTracker()
    tracker.start()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM):
        pass
    bus = can.Bus(interface="virtual", channel="clean")
    bus.shutdown()
    t = threading.Thread(target=lambda: None)
    t.start()
    assert tracker.stop() == []
