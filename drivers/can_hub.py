"""One python-can bus shared by the CAN drivers and outputs of one process on the same bus.

Each python-can bus object receives, and python-can unpacks, every frame on the bus: a motor
driver, a skin driver and a command output each on their own bus pay for every frame three
times (docs/performance.md, "Drivers", has the per-frame cost). A :class:`CanBusHub` opens the
bus once; its subscribers (the receive drivers) each get every received frame in their own
bounded queue, so each still sees the whole bus as separate SocketCAN sockets do, and counts
what it counts without one; outputs send on :attr:`CanBusHub.bus` and read nothing.

Build, then run: :meth:`subscribe` at open, :meth:`pump` from each subscriber's poll (the first
poll in a cycle moves what has arrived; later ones what arrived since), :meth:`close` after
every subscriber has closed. Not thread-safe: one loop thread polls.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import can

from .can_bus import VIRTUAL_RX_QUEUE_SIZE, CanBusConfig


class Subscription:
    """A subscriber's queue of received frames (oldest first) and its losses."""

    def __init__(self, maxlen: int) -> None:
        self.frames: deque[can.Message] = deque(maxlen=maxlen)
        #: frames dropped because this queue was full (its owner stopped polling)
        self.overflowed = 0


class CanBusHub:
    """A python-can bus opened once for several drivers (see the module docstring)."""

    def __init__(self, config: CanBusConfig, queue_size: int = VIRTUAL_RX_QUEUE_SIZE) -> None:
        self.config = config
        self.queue_size = int(queue_size)
        self._bus: can.BusABC | None = None
        self._subs: list[Subscription] = []
        #: frames read from the bus so far
        self.received = 0

    def open(self) -> CanBusHub:
        """Open the bus (raises DriverError naming the interface on failure)."""
        if self._bus is None:
            self._bus = self.config.open_bus()
        return self

    @property
    def bus(self) -> can.BusABC:
        if self._bus is None:
            raise RuntimeError("the CAN hub is not open: call open() first")
        return self._bus

    def subscribe(self) -> Subscription:
        sub = Subscription(self.queue_size)
        self._subs.append(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        if sub in self._subs:
            self._subs.remove(sub)

    def pump(self, budget: int) -> int:
        """Move up to ``budget`` waiting frames from the bus into every subscriber's queue;
        returns how many. A bus error propagates (the polling driver counts it)."""
        bus = self.bus
        subs = self._subs
        n = 0
        while n < budget:
            msg = bus.recv(0.0)
            if msg is None:
                break
            n += 1
            for sub in subs:
                frames = sub.frames
                if len(frames) == frames.maxlen:
                    sub.overflowed += 1
                frames.append(msg)
        self.received += n
        return n

    def close(self) -> None:
        """Shut the bus down (idempotent); subscribers should have closed first."""
        bus, self._bus = self._bus, None
        self._subs.clear()
        if bus is not None:
            bus.shutdown()

    def __enter__(self) -> CanBusHub:
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()
