"""`crguard sim` as a child process watched from outside, as a user's client sees it: its REST
URL, token, event log and recording read from its output; resident memory (MB) from /proc;
and the durability check, kill -9 during the scenario's contact.

`SimProcess` starts ``python -m crguard.supervisor sim`` in a session of its own (so the
helper processes it starts can be found and ended afterwards); `kill9_during_contact` polls
``GET /v1/events`` as a client, sends SIGKILL once the client has seen the contact's events,
then opens the event log as a restart would and counts the events the client had seen that
it lacks, and reads the recording back with rerun's reader. Linux only (/proc).
Used by `tests/reliability/` and `benchmarks/reliability.py`.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from crguard.supervisor.eventlog import EventLog

START_TIMEOUT_S = 420.0
"""How long the service may take to print its URL (a fresh model cache compiles minutes)."""
_PREFIX = "crguard sim: "


def rss_mb(pid: int) -> float | None:
    """Resident memory of process `pid`, MB (10^6 bytes); None when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024 / 1e6
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def process_label(pid: int) -> str:
    """A short name for process `pid` from its command line (`crguard.supervisor.recording`,
    `crguard.drivers.sim.robot`, …): its `-m` module, a `-c` program's first statement, its
    script, else its executable (`pid N` once it is gone)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            args = [a.decode(errors="replace") for a in fh.read().split(b"\0") if a]
    except (FileNotFoundError, ProcessLookupError):
        return f"pid {pid}"
    if "-m" in args[:-1]:
        return args[args.index("-m") + 1]
    if "-c" in args[:-1]:  # multiprocessing children: python -c 'from multiprocessing…'
        code = (args[args.index("-c") + 1].strip().splitlines() or [""])[0]
        return "python -c " + code.split(";")[0][:60]
    scripts = [a for a in args[1:] if not a.startswith("-")]
    return os.path.basename(scripts[0] if scripts else args[0]) if args else f"pid {pid}"


def session_pids(sid: int) -> list[int]:
    """Living processes of session `sid` (the child and the helpers it started)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if fields[0] != "Z" and int(fields[3]) == sid:  # state, ppid, pgrp, session
            out.append(int(entry))
    return out


class SimProcess:
    """One ``crguard sim`` child in `cwd` (its recordings land there), with ``extra`` CLI
    arguments; `start()` waits until it prints its API URL."""

    def __init__(self, cwd: Path, extra: Sequence[str] = (), env: dict[str, str] | None = None
                 ) -> None:
        self.cwd = cwd
        argv = [sys.executable, "-m", "crguard.supervisor", "sim", "--port", "0", *extra]
        # its output goes to a pipe that a thread here copies into a file: the child never
        # writes a file of its own for it (a file-size limit injected into the child, see
        # process_faults, leaves its output alone), and the pipe never fills
        self.log_path = cwd / "crguard-sim.log"
        self._out = open(self.log_path, "wb")  # closed in stop()
        self._in = open(self.log_path)
        self.proc = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, start_new_session=True, env=env)
        self._drain = threading.Thread(target=self._copy_output, name="crguard-sim-output",
                                       daemon=True)
        self._drain.start()
        self.lines: list[str] = []
        self._partial = ""
        self.url = self.token = ""
        self.event_log: Path | None = None
        self.recording: Path | None = None

    def _copy_output(self) -> None:
        """Its output into the log file, as it comes, until every writer of the pipe (the
        child and its helpers) has closed it."""
        pipe = self.proc.stdout
        assert pipe is not None
        with pipe:
            while chunk := os.read(pipe.fileno(), 65536):
                self._out.write(chunk)
                self._out.flush()

    def _read_line(self, timeout_s: float) -> str | None:
        """The next complete line of its output ("" once it has exited), None on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._partial += self._in.readline()
            if self._partial.endswith("\n"):
                line, self._partial = self._partial, ""
                self.lines.append(line.rstrip("\n"))
                return line
            if self.proc.poll() is not None and not self._partial:
                return ""
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.02)

    def start(self, timeout_s: float = START_TIMEOUT_S) -> SimProcess:
        """Read its output until the event log's line (printed after the URL and token)."""
        deadline = time.monotonic() + timeout_s
        while self.event_log is None:
            left = deadline - time.monotonic()
            line = self._read_line(max(0.0, left))
            if line == "" or left <= 0:
                self.stop()
                raise RuntimeError("crguard sim did not start:\n" + "\n".join(self.lines[-20:]))
            if line is None or not line.startswith(_PREFIX):
                continue
            key, _, value = line[len(_PREFIX):].strip().partition(" ")
            if key == "API":
                self.url = value
            elif key == "token":
                self.token = value
            elif key == "recording":
                self.recording = self.cwd / value
            elif key == "event":  # "event log PATH"
                self.event_log = self.cwd / value.removeprefix("log ")
        self._wait_answering(deadline)
        return self

    def _wait_answering(self, deadline: float) -> None:
        """Until its REST server accepts connections (it may print the URL a moment before)."""
        host, _, port = self.url.removeprefix("http://").partition(":")
        while True:
            try:
                socket.create_connection((host, int(port)), timeout=1.0).close()
                return
            except OSError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    self.stop()
                    raise RuntimeError("crguard sim printed its URL but does not answer:\n"
                                       + "\n".join(self.lines[-20:])) from None
                time.sleep(0.05)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def output(self) -> str:
        """Everything it printed so far."""
        while self._read_line(0.0):
            pass
        return "\n".join(self.lines)

    def stop(self) -> list[int]:
        """End it and every process of its session (SIGKILL); returns the pids that were still
        alive besides the child itself (helpers left behind)."""
        left = [p for p in session_pids(self.proc.pid) if p != self.proc.pid]
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        for pid in session_pids(self.proc.pid):
            os.kill(pid, signal.SIGKILL)
        self._drain.join(10.0)
        self.output()
        self._in.close()
        self._out.close()
        return left


@dataclass
class Kill9Result:
    """What kill -9 during a contact left: events the client saw and those the log lacks
    (or holds differently), helpers alive after it, and the recording read back."""

    seen: int = 0
    lost: int = 0
    lost_ids: list[int] = field(default_factory=list)
    kinds_seen: list[str] = field(default_factory=list)
    killed_at_t: float | None = None
    logged_after_restart: int = 0
    helpers_left_s: dict[str, int] = field(default_factory=dict)
    recording_bytes: int | None = None
    recording_chunks: int | None = None
    recording_last_t: float | None = None
    recording_error: str | None = None


def _key(event: dict[str, Any]) -> tuple[Any, ...]:
    """The fields of an event that must survive the crash unchanged."""
    return (event["id"], event["kind"], event["t"], event.get("segment"), event.get("state"))


def read_recording(path: Path) -> tuple[int, float | None]:
    """(chunks, newest loop time in s) of an .rrd read with rerun's own reader, chunk by
    chunk from the start: a file whose writer was killed has no footer (rerun warns of a
    legacy format, expected here) and is read up to its last whole chunk."""
    import warnings

    import pyarrow as pa
    from rerun.chunk import RrdReader

    chunks = 0
    newest: float | None = None
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = RrdReader(path)
    for chunk in reader.stream():
        chunks += 1
        batch = chunk.to_record_batch()
        if "loop_time" in batch.schema.names:
            ns = [v for v in batch.column("loop_time").cast(pa.int64()).to_pylist()
                  if v is not None]  # a duration timeline, in nanoseconds
            if ns:
                newest = max(ns) * 1e-9 if newest is None else max(newest, max(ns) * 1e-9)
    return chunks, newest


def kill9_during_contact(cwd: Path, *, kill_at_t: float = 1.6, poll_s: float = 0.02,
                         timeout_s: float = 60.0, extra: Sequence[str] = ()) -> Kill9Result:
    """Run ``crguard sim`` on its default scenario (contact from t = 1 s to 2.5 s), poll the
    events as a client, kill -9 it once its loop time reaches `kill_at_t` (s) with at least
    one event seen, then check the log and the recording (see the module docstring)."""
    sim = SimProcess(cwd, ["--duration", "60", *extra]).start()
    result = Kill9Result()
    seen: dict[int, tuple[Any, ...]] = {}
    try:
        with httpx.Client(base_url=sim.url, timeout=2.0) as client:
            since = 0
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                body = client.get("/v1/events", params={"since": since}).json()
                for event in body["events"]:
                    seen[event["id"]] = _key(event)
                    result.kinds_seen.append(event["kind"])
                    since = max(since, event["id"])
                t = client.get("/v1/health").json().get("t")
                if seen and t is not None and t >= kill_at_t:
                    result.killed_at_t = t
                    break
                time.sleep(poll_s)
            else:
                raise RuntimeError(f"loop time {kill_at_t} s not reached in {timeout_s} s "
                                   f"(events seen: {result.kinds_seen})")
        os.kill(sim.pid, signal.SIGKILL)
        sim.proc.wait(timeout=10)
        for label, wait_s in (("1s", 1.0), ("5s", 4.0)):
            time.sleep(wait_s)
            result.helpers_left_s[label] = len(session_pids(sim.pid))
    finally:
        sim.stop()
    assert sim.event_log is not None
    with EventLog(sim.event_log) as log:
        logged = {e.id: e for e in log.since(0, limit=100_000)}
    result.logged_after_restart = len(logged)
    result.seen = len(seen)
    for event_id, key in seen.items():
        e = logged.get(event_id)
        if e is None or _key({"id": e.id, "kind": e.kind.value, "t": e.t, "segment": e.segment,
                               "state": None if e.state is None else e.state.name}) != key:
            result.lost_ids.append(event_id)
    result.lost = len(result.lost_ids)
    if sim.recording is not None and sim.recording.exists():
        result.recording_bytes = sim.recording.stat().st_size
        try:
            result.recording_chunks, result.recording_last_t = read_recording(sim.recording)
        except Exception as exc:  # any failure to read is the finding, reported as text
            result.recording_error = f"{type(exc).__name__}: {exc}"
    return result
