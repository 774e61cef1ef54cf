"""Process set-up for a real-time loop: keep freed heap memory instead of returning it, keep
the start-up heap out of the garbage collector, and give the loop's thread a real-time
scheduling class and its own CPUs.

A compiled model call allocates its intermediates as one pool and frees it on return (the
AOTInductor wrapper does; ``torch.compile``'s does too). glibc gives large blocks back to the
OS — by ``mmap`` above a (dynamic) threshold, by trimming the top of the heap above another —
so the next call faults its pages in again, and how often depends on the process's allocation
history (``benchmarks/bench_dynamics.py --default-malloc`` runs without this setting; the
figures are in docs/performance.md).

:func:`keep_heap` turns both off (``M_TRIM_THRESHOLD`` = 256 MiB, ``M_MMAP_MAX`` = 0, the
usual real-time Linux setting): the heap then stays at its peak size instead of shrinking.
A no-op where the C library is not glibc.

:func:`freeze_objects` takes the objects alive after start-up out of the cyclic garbage
collector's sight (``gc.freeze``). A built service holds hundreds of thousands of them (torch,
the web stack, rerun); a full collection of that heap takes long enough for the watchdog to
stop the robot for a stalled loop, and the loop waits for it whichever thread triggers it (it
holds the GIL). Frozen, a full collection visits only what was created since
(``benchmarks/bench_stages.py``: ``gc_full_collection_ms``).
:func:`unfreeze_objects` hands them back (at shutdown, so they are freed as usual).

:func:`set_thread_scheduling` puts the calling thread under ``SCHED_FIFO`` at a priority
and/or onto a set of CPUs (Linux, per thread): a normal-priority thread or process on the
loop's CPU (a simulated robot, a recording writer, the REST client) then waits for the loop
instead of the loop waiting for it. :func:`check_thread_scheduling` tries the same on the
calling thread and puts it back, so a service can refuse a setting it will not get at build,
before anything runs.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import os
import sys
from collections.abc import Collection

#: mallopt parameters (glibc malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
TRIM_THRESHOLD_BYTES = 256 << 20

_applied = False


@functools.cache
def _libc() -> ctypes.CDLL:
    """The C library, loaded once (OSError where there is none to load)."""
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def keep_heap() -> bool:
    """Stop glibc from returning freed memory to the OS; True where it applied (idempotent)."""
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = _libc().mallopt
    except (OSError, AttributeError):  # musl and others: no mallopt
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    _applied = bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)) and bool(
        mallopt(_M_MMAP_MAX, 0))
    return _applied


#: prctl option that names the calling thread (linux/prctl.h); the kernel keeps 15 bytes
_PR_SET_NAME = 15


def name_os_thread(name: str) -> bool:
    """Give the calling thread ``name`` (its first 15 bytes) in the kernel, where ``top -H``,
    ``ps -L`` and ``/proc/<pid>/task/<tid>/comm`` show it; True where it applied (Linux)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        return int(_libc().prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def freeze_objects(full_collection: bool = True) -> int:
    """Collect, then move every object alive into the collector's permanent generation;
    returns how many are frozen. Call after start-up, before the real-time loop runs.

    ``full_collection=False`` collects only the two young generations first (a fraction of a
    full collection's time): for a caller that ran the full collection (``gc.collect()``) at
    the end of its build, while nothing was waiting on it yet."""
    gc.collect() if full_collection else gc.collect(1)
    gc.freeze()
    return gc.get_freeze_count()


def unfreeze_objects() -> None:
    """Return the frozen objects to the collector (the oldest generation)."""
    gc.unfreeze()


class SchedulingError(RuntimeError):
    """The requested thread scheduling is not available to this process."""


def set_thread_scheduling(fifo_priority: int | None = None,
                          cpus: Collection[int] | None = None) -> None:
    """The calling thread under ``SCHED_FIFO`` at ``fifo_priority`` (1–99) and/or on
    ``cpus``; None leaves that part as it is. Raises :class:`SchedulingError` naming the fix."""
    if fifo_priority is None and cpus is None:
        return
    if not sys.platform.startswith("linux"):
        raise SchedulingError("real-time priority and CPU affinity of the loop thread are "
                              "Linux-only here; unset loop.realtime_priority and loop.cpus")
    if cpus is not None:
        wanted = set(cpus)
        allowed = os.sched_getaffinity(0)
        if not wanted or not wanted <= allowed:
            raise SchedulingError(
                f"loop.cpus {sorted(wanted)}: this process may run on CPUs {sorted(allowed)} "
                f"only; choose among them")
        os.sched_setaffinity(0, wanted)  # pid 0: the calling thread
    if fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
        except PermissionError as exc:
            limit = _rtprio_limit()
            raise SchedulingError(
                f"loop.realtime_priority {fifo_priority}: SCHED_FIFO refused ({exc.strerror}; "
                f"RLIMIT_RTPRIO is {limit}). Run with CAP_SYS_NICE (systemd: "
                f"AmbientCapabilities=CAP_SYS_NICE) or an RLIMIT_RTPRIO of at least "
                f"{fifo_priority} (systemd: LimitRTPRIO={fifo_priority}; "
                f"/etc/security/limits.conf: rtprio), or unset loop.realtime_priority"
            ) from exc


def check_thread_scheduling(fifo_priority: int | None = None,
                            cpus: Collection[int] | None = None) -> None:
    """Raise :class:`SchedulingError` where :func:`set_thread_scheduling` would; the calling
    thread's policy and CPUs are put back either way (lowering needs no privilege)."""
    if fifo_priority is None and cpus is None:
        return
    if not sys.platform.startswith("linux"):
        set_thread_scheduling(fifo_priority, cpus)  # raises
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    affinity = os.sched_getaffinity(0)
    try:
        set_thread_scheduling(fifo_priority, cpus)
    finally:
        os.sched_setscheduler(0, policy, param)
        os.sched_setaffinity(0, affinity)


def _rtprio_limit() -> str:
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
