"""The `crguard` process re-executes itself once with glibc's malloc tunable, and glibc obeys.

The real exec runs in a child interpreter; the check that the tunable took effect counts the
small freed blocks glibc puts in its shared fast bins (``mallinfo2().smblks``) after one thread
frees 1000 blocks of one size: its own cache keeps 7 of them by default, all of them tuned.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from crguard.configs.process_env import (
    MARK_ENV,
    NATIVE_THREAD_ENV,
    OPT_OUT_ENV,
    TUNABLE,
    default_native_threads,
    tunables_env,
)

GLIBC = sys.platform.startswith("linux") and bool(
    getattr(os, "confstr", lambda _: None)("CS_GNU_LIBC_VERSION"))

CHILD = r"""
import ctypes, json, os, sys
from crguard.configs.process_env import reexec_with_malloc_tunables
reexec_with_malloc_tunables()

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
libc.mallinfo2.restype = MallInfo2
before = libc.mallinfo2().smblks
blocks = [libc.malloc(48) for _ in range(1000)]
for b in blocks:
    libc.free(b)
print(json.dumps({"pid": os.getpid(), "tunables": os.environ.get("GLIBC_TUNABLES"),
                  "fastbin_blocks": libc.mallinfo2().smblks - before}))
"""


def _child(env: dict[str, str]) -> tuple[int, dict[str, object]]:
    proc = subprocess.Popen([sys.executable, "-c", CHILD], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1, out  # the first image was replaced before it printed anything
    return proc.pid, json.loads(lines[0])


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("GLIBC_TUNABLES", MARK_ENV, OPT_OUT_ENV)}
    return env


def test_tunables_env_adds_the_tunable_once_and_keeps_the_operators_choice() -> None:
    env = tunables_env({"PATH": "/bin"})
    assert env is not None and env["GLIBC_TUNABLES"] == TUNABLE and env[MARK_ENV] == "1"
    assert tunables_env(env) is None  # the re-executed process does not exec again
    other = tunables_env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"})
    assert other is not None
    assert other["GLIBC_TUNABLES"] == f"glibc.malloc.arena_max=2:{TUNABLE}"
    assert tunables_env({"GLIBC_TUNABLES": "glibc.malloc.tcache_count=16"}) is None
    for off in ("off", "0", "false", "No"):
        assert tunables_env({OPT_OUT_ENV: off}) is None


@pytest.mark.skipif(not GLIBC, reason="glibc tunables: this C library is not glibc")
def test_the_process_reexecutes_itself_and_glibc_caches_the_freed_blocks() -> None:
    pid, tuned = _child(_clean_env())
    assert tuned["pid"] == pid  # exec: the same process (a service manager keeps its pid)
    assert tuned["tunables"] == TUNABLE
    pid, plain = _child({**_clean_env(), OPT_OUT_ENV: "off"})
    assert plain["tunables"] is None
    # default cache: 7 kept, the rest to the fast bins; tuned: the thread keeps them all
    assert int(plain["fastbin_blocks"]) >= 900, plain  # type: ignore[call-overload]
    assert int(tuned["fastbin_blocks"]) <= 10, tuned  # type: ignore[call-overload]



def test_native_thread_pools_default_to_one_thread_and_keep_the_operators_choice() -> None:
    env = {"PATH": "/bin", "MKL_NUM_THREADS": "4", "OPENBLAS_NUM_THREADS": " "}
    assert default_native_threads(env) == ["OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"]
    assert env["OMP_NUM_THREADS"] == "1" and env["OPENBLAS_NUM_THREADS"] == "1"
    assert env["MKL_NUM_THREADS"] == "4"  # set by the operator: kept
    assert default_native_threads(env) == []  # idempotent


THREADS_CHILD = r"""
import json, os, sys, threading
from crguard.configs.process_env import default_native_threads
if sys.argv[1] == "default":
    default_native_threads()
import torch
torch.set_num_threads(1)  # in the main thread, as a service's build does
seen = {}
def work():
    before = len(os.listdir("/proc/self/task"))
    a = torch.rand(256, 256, dtype=torch.float64)
    for _ in range(5):
        a @ a
    seen.update(new_threads=len(os.listdir("/proc/self/task")) - before)
worker = threading.Thread(target=work)
worker.start(); worker.join()
print(json.dumps(seen))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or (os.cpu_count() or 1) < 2,
                    reason="counts threads in /proc; one CPU: every pool is one thread")
def test_a_thread_that_did_not_set_the_count_starts_no_native_worker_pool() -> None:
    """The main thread's set_num_threads(1) does not reach a new thread: without the
    environment default a matrix product there starts a BLAS/OpenMP worker thread."""
    env = {k: v for k, v in os.environ.items() if k not in NATIVE_THREAD_ENV}
    new_threads = {}
    for mode in ("default", "bare"):
        out = subprocess.run([sys.executable, "-c", THREADS_CHILD, mode], env=env,
                             capture_output=True, text=True, timeout=120, check=True).stdout
        new_threads[mode] = json.loads(out.strip().splitlines()[-1])["new_threads"]
    assert new_threads["default"] == 0, new_threads
    assert new_threads["bare"] > 0, new_threads  # what the default prevents
