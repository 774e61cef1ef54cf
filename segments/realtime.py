"""Process set-up for a real-time loop: keep freed heap memory instead of returning it, and
keep the start-up heap out of the garbage collector.

A compiled model call allocates its intermediates as one pool and frees it on return (the
AOTInductor wrapper does; ``torch.compile``'s does too). glibc gives large blocks back to the
OS — by ``mmap`` above a (dynamic) threshold, by trimming the top of the heap above another —
so the next call faults its pages in again. On the coupled-chain cycle (batch 1, one core)
that is the difference between ~425 µs and ~250 µs a call, and which one a process gets
depends on its allocation history (``benchmarks/bench_dynamics.py --default-malloc`` runs
without this setting).

:func:`keep_heap` turns both off (``M_TRIM_THRESHOLD`` = 256 MiB, ``M_MMAP_MAX`` = 0, the
usual real-time Linux setting): the heap then stays at its peak size instead of shrinking.
A no-op where the C library is not glibc.

:func:`freeze_objects` takes the objects alive after start-up out of the cyclic garbage
collector's sight (``gc.freeze``). A built service holds ~640 000 of them (torch, the web
stack, rerun); a full collection of that heap takes 0.15–0.46 s on the 2-core test machine, and
the loop waits for it whichever thread triggers it (it holds the GIL): the watchdog then
stops the robot for a stalled loop. Frozen, a full collection visits only what was created
since: a few µs (``benchmarks/bench_stages.py``: ``gc_full_collection_ms``).
:func:`unfreeze_objects` hands them back (at shutdown, so they are freed as usual).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import sys

#: mallopt parameters (glibc malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
TRIM_THRESHOLD_BYTES = 256 << 20

_applied = False


def keep_heap() -> bool:
    """Stop glibc from returning freed memory to the OS; True where it applied (idempotent)."""
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others: no mallopt
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    _applied = bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)) and bool(
        mallopt(_M_MMAP_MAX, 0))
    return _applied


def freeze_objects(full_collection: bool = True) -> int:
    """Collect, then move every object alive into the collector's permanent generation;
    returns how many are frozen. Call after start-up, before the real-time loop runs.

    ``full_collection=False`` collects only the two young generations first (0.04 s with the
    freeze, measured in ``crguard sim``'s start): for a caller that ran the full collection
    (``gc.collect()``, the 0.15–0.46 s above) at the end of its build, while nothing was
    waiting on it yet."""
    gc.collect() if full_collection else gc.collect(1)
    gc.freeze()
    return gc.get_freeze_count()


def unfreeze_objects() -> None:
    """Return the frozen objects to the collector (the oldest generation)."""
    gc.unfreeze()
