"""The soak's per-helper memory is labelled by each process's command line: a `-m` module, a
`-c` program's first statement, else the script."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from crguard.supervisor.reliability.sim_process import process_label, rss_mb

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


@pytest.mark.parametrize(("args", "label"), [
    (["-m", "timeit", "-n", "1", "import time; time.sleep(30)"], "timeit"),
    (["-c", "import time; time.sleep(30)"], "python -c import time"),
])
def test_a_child_is_labelled_by_its_module_or_program(args: list[str], label: str) -> None:
    proc = subprocess.Popen([sys.executable, *args])
    try:
        deadline = time.monotonic() + 10.0
        while process_label(proc.pid) != label and time.monotonic() < deadline:
            time.sleep(0.02)  # until the child has exec'd
        assert process_label(proc.pid) == label
        mb = rss_mb(proc.pid)
        assert mb is not None and mb > 0.0  # resident, MB (just after exec: a fraction of one)
    finally:
        proc.kill()
        proc.wait(5.0)
    assert process_label(proc.pid) == f"pid {proc.pid}"  # gone: its pid
