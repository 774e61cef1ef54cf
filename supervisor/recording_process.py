"""One recording writer process as the service's process sees it: started with its spec, ready
once it has opened its sinks, finished (the .rrd's footer written) when told to stop.

The writer is ``python -m crguard.supervisor.recording FD``, not a multiprocessing child:
spawn would re-run the parent's main script, and fork is unsafe in a threaded process. The
spec goes over the socket as the first message. A recording in parts (``recording.part_s``)
is one writer process per part, each writing ``part_path(path, k)``: rerun-sdk's memory in a
process with a file sink grows as long as it writes (docs/known-issues.md), and a new stream
in the same process does not give it back.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path

from crguard.supervisor.recording_layout import RecordingError
from crguard.supervisor.recording_writer import WriterSpec

log = logging.getLogger(__name__)


def part_path(path: Path, k: int) -> Path:
    """Part ``k`` (1, 2, …) of the recording ``path``: the path itself, then
    ``<stem>.part2.rrd``, …"""
    return path if k <= 1 else path.with_name(f"{path.stem}.part{k}{path.suffix}")


class WriterProcess:
    """A started writer process and this side of its socket."""

    def __init__(self, spec: WriterSpec, ready_timeout_s: float) -> None:
        self.path = spec.path
        ours, theirs = socket.socketpair()
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "crguard.supervisor.recording", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        except OSError as exc:
            ours.close()
            raise RecordingError(f"cannot start the recording writer: {exc}") from exc
        finally:
            theirs.close()
        self.conn = Connection(ours.detach())
        self.conn.send(spec)
        self._await_ready(ready_timeout_s)

    def _await_ready(self, timeout_s: float) -> None:
        reason = f"it did not report ready within {timeout_s:.0f} s"
        try:
            if self.conn.poll(timeout_s):
                kind, message = self.conn.recv()
                if kind == "ready":
                    return
                reason = str(message)
        except (EOFError, OSError):
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(5.0)
            reason = f"it exited with code {self.process.returncode} before opening the sinks"
        self.end(5.0)
        self.conn.close()
        raise RecordingError(f"cannot open the recording ({self.path or 'no file'}): {reason}")

    def finish(self, timeout_s: float, send_stop: bool = True) -> int | None:
        """Tell it to stop (unless the caller did), wait for it to finish the file; returns
        the blocks it reported written (None: it did not say)."""
        written = None
        if send_stop:
            with contextlib.suppress(OSError):
                self.conn.send(("stop", None))
        with contextlib.suppress(EOFError, OSError):  # a writer gone already: nothing to read
            while self.conn.poll(timeout_s):
                kind, arg = self.conn.recv()
                if kind == "closed":
                    written = int(arg)
                    break
        self.end(timeout_s)
        self.conn.close()
        return written

    def end(self, timeout_s: float) -> None:
        try:
            self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.error("the recording writer did not finish within %.1f s; killing it", timeout_s)
            self.process.kill()
            self.process.wait(5.0)
