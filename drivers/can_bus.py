"""CAN bus configuration (python-can on any interface) and the receive-driver base for CAN.

`interface`/`channel`/`bus_kwargs` go straight to `can.Bus`: `virtual` in one process,
`udp_multicast` across processes on one host (needs msgpack: `pip install python-can[multicast]`),
`socketcan` on the robot (e.g. channel `can0`; set `bitrate_bps` where the interface takes it).
Times in seconds; bus timestamps become integer microseconds on samples.

`receive_filter: crguard` asks the interface to deliver only the identifiers of the DBC (exact
11-bit matches): on SocketCAN the kernel drops every other node's frames before they cost the
loop a receive. Interfaces that would filter in python-can instead (``virtual``,
``udp_multicast``) keep no filter: python-can's software filter ends a zero-timeout
``recv`` at the first frame it rejects, which would leave the frames behind it for the next
cycle; the drivers' own identifier check applies there, as without a filter.
"""

from __future__ import annotations

import socket
import time
from abc import abstractmethod
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, Literal

import can
from pydantic import Field, model_validator

from crguard.configs import StrictFrozen

from .base import (
    Clock,
    Driver,
    DriverConfigError,
    DriverError,
    Malformation,
    MalformedInput,
    SampleT,
)
from .protocol_can import DEFAULT_DBC_PATH, CanProtocol

if TYPE_CHECKING:
    from .can_hub import CanBusHub, Subscription

VIRTUAL_RX_QUEUE_SIZE = 65536
"""Bound on a `virtual` bus receive queue (python-can's default is unbounded)."""


_OPEN_HINTS = {
    "udp_multicast": "it needs msgpack: pip install 'python-can[multicast]'",
    "socketcan": "bring the link up: ip link set {channel} up type can bitrate ...",
    "virtual": "the virtual interface needs no setup; check bus_kwargs",
}


class CanBusConfig(StrictFrozen):
    """Which CAN bus to open. Extra python-can arguments go in `bus_kwargs`."""

    interface: str = "virtual"
    channel: str = "crguard"
    bitrate_bps: int | None = Field(default=None, gt=0)
    bus_kwargs: dict[str, Any] = Field(default_factory=dict)
    send_timeout_s: float = Field(default=0.0, ge=0.0)
    dbc_path: Path = DEFAULT_DBC_PATH
    multicast_interface: str | None = Field(
        default=None,
        description="udp_multicast only: IPv4 address of the interface the frames use (send "
        "and group membership), e.g. 127.0.0.1 to keep a simulation on this host; python-can "
        "otherwise sends on the default route's interface (onto the network, and through a "
        "virtual machine's NIC at every frame)",
    )

    receive_filter: Literal["none", "crguard"] = Field(
        default="none",
        description="crguard: have the interface deliver only the DBC's identifiers (kernel "
        "filters on SocketCAN; see the module docstring); none: every frame, other nodes' "
        "counted as unknown identifiers",
    )

    @model_validator(mode="after")
    def _one_filter(self) -> CanBusConfig:
        if self.receive_filter != "none" and "can_filters" in self.bus_kwargs:
            raise ValueError(
                "receive_filter and bus_kwargs.can_filters both set filters: give one "
                "(receive_filter: none to pass your own can_filters)")
        return self

    def receive_filters(self) -> list[dict[str, Any]] | None:
        """python-can ``can_filters`` for `receive_filter` (None: no filter)."""
        if self.receive_filter == "none":
            return None
        ids = sorted(CanProtocol(self.dbc_path).frame_ids)
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    def open_bus(self) -> can.BusABC:
        """Open the python-can bus; raises `DriverError` naming the interface on failure."""
        kwargs = dict(self.bus_kwargs)
        if self.bitrate_bps is not None:
            kwargs.setdefault("bitrate", self.bitrate_bps)
        if self.interface == "virtual":
            kwargs.setdefault("rx_queue_size", VIRTUAL_RX_QUEUE_SIZE)
        filters = self.receive_filters()
        if filters is not None:
            kwargs["can_filters"] = filters
        try:
            bus = can.Bus(interface=self.interface, channel=self.channel, **kwargs)
            try:
                if self.multicast_interface is not None and self.interface == "udp_multicast":
                    _pin_multicast(bus, self.channel, self.multicast_interface)
                if filters is not None and not kernel_filtered(bus):
                    bus.set_filters(None)  # python-can would filter in software: see above
            except BaseException:
                bus.shutdown()
                raise
            return bus
        except (can.CanError, OSError, ImportError, ValueError) as exc:
            hint = _OPEN_HINTS.get(self.interface, "check the interface name and channel")
            raise DriverError(
                f"could not open CAN interface={self.interface!r} channel={self.channel!r}: "
                f"{exc} ({hint.format(channel=self.channel)})"
            ) from exc


def kernel_filtered(bus: can.BusABC) -> bool:
    """Whether ``bus`` applies its receive filters itself (SocketCAN's kernel, a device's
    hardware), so that python-can's ``recv`` does not filter again (python-can 4.x marks
    this with ``bus._is_filtered``)."""
    return bool(getattr(bus, "_is_filtered", False))


def _pin_multicast(bus: can.BusABC, group: str, address: str) -> None:
    """Send and receive a python-can ``udp_multicast`` bus's frames on one IPv4 interface.

    python-can joins the group on INADDR_ANY and sends on the default route; it has no option
    for the interface, so this sets the two socket options on its socket (python-can 4.x keeps
    it at ``bus._multicast._socket``; a ValueError names the version that does not).
    """
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if not isinstance(sock, socket.socket) or sock.family != socket.AF_INET:
        raise ValueError(
            f"multicast_interface needs an IPv4 group and python-can's udp_multicast socket at "
            f"bus._multicast._socket (python-can {can.__version__} has none)")
    iface = socket.inet_aton(address)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, iface)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + iface)


class CanDriver(Driver[SampleT], Generic[SampleT]):
    """A receive driver on its own python-can bus: drains frames, keeps only its own.

    Frames whose identifier belongs to another crguard message are skipped uncounted (each
    driver sees the whole bus, as separate SocketCAN sockets do). Identifiers the DBC does not
    know, extended identifiers, remote and error frames are counted as malformed.
    """

    def __init__(
        self,
        bus_config: CanBusConfig,
        n_channels: int,
        max_packets_per_poll: int,
        clock: Clock = time.monotonic,
        resync_after_s: float = 0.05,
        hub: CanBusHub | None = None,
    ) -> None:
        super().__init__(n_channels, max_packets_per_poll, clock, resync_after_s)
        if hub is not None and hub.config != bus_config:
            raise DriverConfigError(
                f"{type(self).__name__}: the shared bus is {hub.config.interface}/"
                f"{hub.config.channel}, the driver's config names {bus_config.interface}/"
                f"{bus_config.channel}")
        self.bus_config = bus_config
        self.protocol = CanProtocol(bus_config.dbc_path)
        self._known = self.protocol.frame_ids
        self._bus: can.BusABC | None = None
        self._hub = hub
        self._sub: Subscription | None = None

    def _open_transport(self) -> None:
        if self._hub is not None:
            self._sub = self._hub.subscribe()
        else:
            self._bus = self.bus_config.open_bus()

    def _close_transport(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None and self._hub is not None:
            self._hub.unsubscribe(sub)
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()

    def _drain(self, now: float, budget: int) -> None:
        if self._sub is not None:
            self._drain_shared(now, budget)
            return
        bus = self._bus
        if bus is None:
            return
        # python-can has no batch read: one recv(0.0) per frame (about 2 µs on `virtual`) and
        # one more that finds the queue empty
        recv, handle = bus.recv, self._handle
        for _ in range(budget):
            try:
                msg = recv(0.0)
            except can.CanError:
                self._counters.io_errors += 1
                return
            if msg is None:
                return
            handle(msg, now)

    def _drain_shared(self, now: float, budget: int) -> None:
        """Frames of a shared bus: the hub moves what arrived into every subscriber's queue,
        this driver handles its own queue (at most ``budget`` frames a poll)."""
        sub, hub = self._sub, self._hub
        assert sub is not None and hub is not None
        try:
            hub.pump(budget)
        except can.CanError:
            self._counters.io_errors += 1
        if sub.overflowed:  # frames lost while this driver was not polled
            self._counters.io_errors += sub.overflowed
            sub.overflowed = 0
        frames, handle = sub.frames, self._handle
        for _ in range(min(budget, len(frames))):
            handle(frames.popleft(), now)

    def _handle(self, msg: can.Message, now: float) -> None:
        """One received frame: counted, and decoded when this driver owns its identifier."""
        counters = self._counters
        frame_id = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame:
            counters.received += 1
            self._count_malformed(Malformation.NOT_DATA_FRAME)
            return
        if msg.is_extended_id or frame_id not in self._known:
            counters.received += 1
            self._count_malformed(Malformation.UNKNOWN_ID)
            return
        if not self._owns(frame_id):
            return
        counters.received += 1
        try:
            self._on_frame(frame_id, msg.data, int(msg.timestamp * 1e6), now)
        except MalformedInput as exc:
            self._count_malformed(exc.reason)

    @abstractmethod
    def _owns(self, frame_id: int) -> bool:
        """Whether this driver decodes `frame_id`."""

    @abstractmethod
    def _on_frame(self, frame_id: int, data: bytearray, bus_time_us: int, now: float) -> None:
        """Decode one owned frame (raise `MalformedInput` to reject it) and store its state."""
