"""String-encoder driver over real loopback UDP: conversion, counters, staleness, lifecycle."""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator

import pytest

from crguard.drivers.base import DriverClosedError, DriverError
from crguard.drivers.command_types import Heartbeat
from crguard.drivers.protocol_udp import encode_command_packet, encode_string_packet
from crguard.drivers.testing import wait_for
from crguard.drivers.udp_strings import (
    AM4096_5MM_DRUM_M_PER_COUNT,
    UdpStringEncoderConfig,
    UdpStringEncoderDriver,
)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def sender() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield sock
    sock.close()


def _deliver(driver: UdpStringEncoderDriver, sock: socket.socket, packets: list[bytes]) -> None:
    """Send and poll until every packet has been read (bounded wait)."""
    before = driver.counters.received
    for p in packets:
        sock.sendto(p, driver.bound_address)
    assert wait_for(lambda: (driver.poll(), driver.counters.received)[1] >= before + len(packets))


def test_counts_become_metres_with_sign_and_zero(sender: socket.socket) -> None:
    config = UdpStringEncoderConfig(bind_port=0, direction_signs=(1, -1, 1, 1),
                                    zero_offset_counts=(100, 0, 0, -4096))
    with UdpStringEncoderDriver(config) as driver:
        assert driver.latest() is None
        _deliver(driver, sender, [encode_string_packet(5, 123456, (4196, 4096, 0, 0))])
        sample = driver.latest()
        assert sample is not None
        assert (sample.seq, sample.sensor_time_us, sample.counts) == (5, 123456, (4196, 4096, 0, 0))
        k = 2 * math.pi * 0.005 / 4096
        assert k == AM4096_5MM_DRUM_M_PER_COUNT
        assert sample.lengths_m == pytest.approx((4096 * k, -4096 * k, 0.0, 4096 * k))
        assert sample.lengths_m[0] == pytest.approx(2 * math.pi * 0.005)  # one drum turn


def test_gaps_late_and_restart_are_counted(sender: socket.socket) -> None:
    with UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0)) as driver:
        seqs = [1000, 1001, 1004, 1002, 1004, 1005, 3, 1]
        _deliver(driver, sender, [encode_string_packet(s, s, (s, 0, 0, 0)) for s in seqs])
        c = driver.counters
        assert (c.received, c.accepted, c.sequence_gaps, c.late, c.dropped) == (8, 5, 2, 3, 3)
        assert c.resyncs == 1  # 1005 → 3 is further back than the reorder window; 1 is late
        assert driver.latest() is not None and driver.latest().seq == 3
        assert c.received == c.accepted + c.dropped


def test_a_jump_no_outage_explains_is_a_restart(sender: socket.socket) -> None:
    """A forward jump of 2**31 − 1 (a sender restarted at another number, or a corrupted
    number with a valid CRC) is one resync, not two billion lost packets."""
    with UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0)) as driver:
        seqs = [5, 6, 6 + 2**31 - 1, 7 + 2**31 - 1, 10 + 2**31 - 1]
        _deliver(driver, sender, [encode_string_packet(s, 1, (0, 0, 0, 0)) for s in seqs])
        c = driver.counters
        assert (c.accepted, c.sequence_gaps, c.resyncs) == (5, 2, 1)


def test_every_malformation_is_counted_and_dropped(sender: socket.socket) -> None:
    good = encode_string_packet(1, 1, (1, 2, 3, 4))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    wrong_version = bytearray(good)
    wrong_version[4] = 9
    packets = [b"", good[:12], good + b"xx", b"XXXX" + good[4:], bytes(wrong_version),
               bytes(bad_crc), encode_command_packet(1, 1, Heartbeat(1)), good + bytes(2960), good]
    with UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0)) as driver:
        _deliver(driver, sender, packets)
        assert driver.malformed_by_reason() == {
            "truncated": 2, "oversized": 2, "bad_magic": 2, "bad_version": 1, "bad_crc": 1}
        c = driver.counters
        assert (c.received, c.malformed, c.accepted, c.dropped) == (9, 8, 1, 8)
        assert driver.latest() is not None


def test_staleness_follows_the_clock() -> None:
    clock = FakeClock()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0), clock=clock) as driver:
            assert driver.is_stale(limit_s=1.0) and math.isinf(driver.age_s())
            sender.sendto(encode_string_packet(1, 1, (0, 0, 0, 0)), driver.bound_address)
            assert wait_for(lambda: driver.poll() == 1)
            assert driver.latest().receive_time_s == 100.0
            clock.t = 100.004
            assert driver.age_s() == pytest.approx(0.004)
            assert not driver.is_stale(limit_s=0.005)
            assert driver.is_stale(100.006, limit_s=0.005)
    finally:
        sender.close()


def test_poll_reads_at_most_its_budget(sender: socket.socket) -> None:
    config = UdpStringEncoderConfig(bind_port=0, max_packets_per_poll=4)
    with UdpStringEncoderDriver(config) as driver:
        for s in range(10):
            sender.sendto(encode_string_packet(s, s, (0, 0, 0, 0)), driver.bound_address)
        assert wait_for(lambda: driver.poll() == 4, timeout_s=1.0)
        assert driver.latest().seq == 3
        assert wait_for(lambda: (driver.poll(), driver.counters.accepted)[1] == 10)
        assert driver.latest().seq == 9 and driver.counters.sequence_gaps == 0


def test_one_sample_per_poll_with_news() -> None:
    with UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0)) as driver:
        assert driver.poll() == 0 and driver.latest() is None
        first = driver.latest()
        assert driver.latest() is first


def test_lifecycle_is_owned_and_close_is_idempotent() -> None:
    driver = UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0))
    with pytest.raises(DriverClosedError, match="open"):
        driver.poll()
    driver.open()
    with pytest.raises(DriverError, match="already open"):
        driver.open()
    driver.close()
    driver.close()
    assert not driver.is_open
    with driver:
        assert driver.is_open
    assert not driver.is_open


def test_port_in_use_raises_at_open() -> None:
    with UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0)) as first:
        port = first.bound_address[1]
        second = UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=port))
        with pytest.raises(OSError):
            second.open()
        assert not second.is_open


def test_config_refuses_bad_signs() -> None:
    with pytest.raises(ValueError):
        UdpStringEncoderConfig(direction_signs=(1, 0, 1, 1))
