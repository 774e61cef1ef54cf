"""The service process's C-library settings that can only be made before it starts.

glibc keeps a per-thread cache of freed small blocks ("tcache"), 7 per size class by default.
Each compiled model call (an AOTInductor package, :mod:`crguard.segments.aot`) creates and
frees ~540 tensor handles, two or three small blocks each, so most of its frees overflow that
cache into the shared bins, and the next call's mallocs sort and consolidate them again (a
large share of the call in a profile of the coupled chain's cycle package). A cache of
:data:`TCACHE_COUNT` blocks per size class keeps them in the thread (docs/performance.md has
the figures).

The cache size is a glibc *tunable*: it is read from ``GLIBC_TUNABLES`` when the process
starts, and no call changes it later. :func:`reexec_with_malloc_tunables` therefore replaces
the process with itself (``exec``: the same pid, arguments and environment plus the tunable),
once, before anything heavy is imported. The ``crguard`` command and the service benchmarks
call it first; the simulated robot's child process inherits the setting.

Cost: a thread keeps up to that many freed blocks per size class for its own reuse instead of
returning them to the shared bins, so a thread that once freed many blocks holds on to them:
the service's peak resident memory grows with the count (``bench_service.py``,
``max_rss_mib``; docs/performance.md).

The native thread pools' sizes (:func:`default_native_threads`) are the same kind of setting:
read from the environment when each library loads.

The malloc re-execution does nothing where the C library is not glibc, where
``GLIBC_TUNABLES`` already sets ``glibc.malloc.tcache_count`` (the operator's own choice
stays), or with ``CRGUARD_MALLOC_TUNABLES=off``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping

#: freed blocks a thread keeps per size class (glibc's default is 7; its maximum 65535)
TCACHE_COUNT = 1024
TUNABLE = f"glibc.malloc.tcache_count={TCACHE_COUNT}"
#: set in the re-executed process (so it never executes itself again), and the opt-out
MARK_ENV = "CRGUARD_MALLOC_TUNED"
OPT_OUT_ENV = "CRGUARD_MALLOC_TUNABLES"


def tunables_env(environ: dict[str, str]) -> dict[str, str] | None:
    """The environment to re-execute with, or None when nothing is to be done."""
    if environ.get(MARK_ENV) or environ.get(OPT_OUT_ENV, "").strip().lower() in (
            "off", "0", "false", "no"):
        return None
    current = environ.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.tcache_count=" in current:
        return None
    env = dict(environ)
    env["GLIBC_TUNABLES"] = f"{current}:{TUNABLE}" if current else TUNABLE
    env[MARK_ENV] = "1"
    return env


def _is_glibc() -> bool:
    try:
        return os.confstr("CS_GNU_LIBC_VERSION") is not None  # "glibc 2.36"; musl: None
    except (ValueError, OSError, AttributeError):  # no such name here (not Linux)
        return False


def reexec_with_malloc_tunables() -> None:
    """Replace this process with itself under :data:`TUNABLE` (see the module docstring);
    returns only where nothing is to be done."""
    if not _is_glibc():
        return
    env = tunables_env(dict(os.environ))
    if env is None:
        return
    argv = list(getattr(sys, "orig_argv", [])) or [sys.executable, *sys.argv]
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *argv[1:]], env)


#: the native thread pools a process's numeric libraries start (libgomp, MKL, OpenBLAS): each
#: reads its size from the environment once, when it loads, and otherwise makes it the number
#: of CPUs. torch.set_num_threads only reaches the thread that calls it, so a pool sized from
#: the CPU count appears in any other thread that runs a torch or BLAS call (the loop thread,
#: the simulated robot's physics thread), and its workers spin on the CPUs the loop needs.
NATIVE_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def default_native_threads(environ: MutableMapping[str, str] | None = None,
                           count: int = 1) -> list[str]:
    """Set each of :data:`NATIVE_THREAD_ENV` to ``count`` where it is unset (an operator's own
    value stays), in ``environ`` (default: this process's, so its children inherit it). Takes
    effect for a library loaded after the call. Returns the names it set."""
    env = os.environ if environ is None else environ
    missing = [name for name in NATIVE_THREAD_ENV if not env.get(name, "").strip()]
    for name in missing:
        env[name] = str(count)
    return missing


#: niceness the service's helper processes (the REST server, the recording writer) give
#: themselves: under the normal scheduler the loop's thread (nice 0) then wins the CPU when both
#: are runnable, without any privilege (raising one's own niceness needs none)
HELPER_PROCESS_NICE = 5


def lower_own_priority(nice: int = HELPER_PROCESS_NICE) -> None:
    """Add ``nice`` to this process's niceness (a helper process, at its start)."""
    if hasattr(os, "nice"):
        os.nice(nice)


def become_helper_process(name: str) -> None:
    """Set up a helper process of the service (the REST server, the recording writer) at its
    start: it ignores SIGINT and SIGTERM (a terminal's Ctrl-C and a service manager's SIGTERM
    reach the whole process group; the service ends its helpers in order, and a helper also
    ends when the service's end of its socket closes), runs :data:`HELPER_PROCESS_NICE`
    below the service, and logs to stderr under ``name``."""
    import logging
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    lower_own_priority()
    logging.basicConfig(format=f"{name} %(levelname)s %(name)s: %(message)s")
