"""Wrapping sequence-number bookkeeping: gaps, late (reordered/duplicate) packets, restarts.

Counters on the wire wrap modulo `modulus` (2**32 for the UDP u32 sequence, 256 for the CAN
8-bit rolling counter). A step `d = (seq - last) mod modulus` is read as:

- `0 < d < modulus / 2`: newer; `d - 1` numbers were lost (a gap), unless that is more than
  `max_gap`: a jump no outage explains (a sender that restarted at another number, a
  corrupted number with a valid checksum) re-adopts `seq` as a restart;
- `d == 0`, or backwards by at most `reorder_window`: late (reordered or duplicate), dropped;
- backwards by more than `reorder_window`: the sender restarted; re-adopt `seq`.

An 8-bit counter cannot tell a long outage from reordering, so after the sender was silent
the caller passes `resync=True` and a would-be-late number is re-adopted instead of dropped.
"""

from __future__ import annotations

LATE = -1
"""`SequenceTracker.update` result for a packet that is not newer than the last accepted."""


class SequenceTracker:
    """Tracks one sender's wrapping sequence number."""

    __slots__ = ("_modulus", "_half", "_window", "_max_gap", "_last", "resyncs")

    def __init__(self, modulus: int, reorder_window: int, max_gap: int | None = None) -> None:
        if modulus < 4 or modulus & (modulus - 1):
            raise ValueError("sequence modulus must be a power of two >= 4")
        if not 0 <= reorder_window < modulus // 2:
            raise ValueError("reorder_window must be in [0, modulus/2)")
        self._modulus = modulus
        self._half = modulus // 2
        self._window = reorder_window
        if max_gap is not None and max_gap < 0:
            raise ValueError("max_gap must be >= 0 (None: any forward jump is a gap)")
        self._max_gap = self._half if max_gap is None else max_gap
        self._last: int | None = None
        self.resyncs = 0

    @property
    def last(self) -> int | None:
        return self._last

    def reset(self) -> None:
        self._last = None

    def update(self, seq: int, resync: bool = False) -> int:
        """Classify `seq`: the number of lost packets before it (>= 0), or `LATE`.

        With `resync` (the sender was silent), a number that would be late is re-adopted.
        """
        last = self._last
        if last is None:
            self._last = seq
            return 0
        d = (seq - last) % self._modulus
        if 0 < d < self._half:
            self._last = seq
            if d - 1 <= self._max_gap:
                return d - 1
            self.resyncs += 1
            return 0
        back = (last - seq) % self._modulus
        if back <= self._window and not resync:
            return LATE
        self._last = seq
        self.resyncs += 1
        return 0
