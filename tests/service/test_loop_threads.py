"""The loop thread runs the model on the configured number of intra-op threads.

torch.set_num_threads at the build reaches only the building thread; in the loop's own thread
a compiled model call would otherwise start a BLAS/OpenMP worker pool as large as the machine,
whose workers spin between calls on the CPUs the loop and the robot need. The check counts the
process's native threads that Python did not start, before the loop and after it has cycled.
"""

from __future__ import annotations

import os
import sys
import threading
from typing import Any

import pytest

from crguard.configs.process_env import NATIVE_THREAD_ENV

from .conftest import wait


def _native_only_threads() -> set[int]:
    """Thread ids of this process that no Python thread owns (library worker pools)."""
    python = {t.native_id for t in threading.enumerate()}
    return {int(tid) for tid in os.listdir("/proc/self/task")} - python


@pytest.mark.skipif(not sys.platform.startswith("linux") or (os.cpu_count() or 1) < 2,
                    reason="counts threads in /proc; one CPU: every pool is one thread")
@pytest.mark.skipif(any(os.environ.get(name) for name in NATIVE_THREAD_ENV),
                    reason="the environment already sizes the native thread pools")
def test_the_loop_thread_starts_no_native_worker_pool(rig_factory: Any) -> None:
    rig = rig_factory("loop.torch_threads=1")
    before = _native_only_threads()
    rig.start(settle_s=0.2)
    cycles = rig.service.counters.cycles
    assert wait(lambda: rig.service.counters.cycles > cycles + 50, 10.0)
    new = _native_only_threads() - before
    assert not new, f"native threads started while the loop ran: {sorted(new)}"
