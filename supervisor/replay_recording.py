"""``crguard replay RUN.rrd --config SERVICE.yaml``: the service's own stages on a recorded run.

A service recording holds the loop's raw inputs of every cycle (``recording.raw``,
crguard.drivers.playback). This builds the service from the given config with the ``playback``
robot I/O, no REST front end and no recorder of its own, and steps its loop body
(`Service.step`: sensing, velocity, estimators, contact stage, policy) once per recorded cycle,
with the recorded cycle index, loop time, source ages and overrun flag. So the replay is the
loop's code, not a copy: at the recorded run's settings it gives the recorded estimates (to
rounding), and with other settings (``--set estimators.gmo.gain_per_s=40``, another config) what
the service would have done on the same inputs. Not replayed: operator actions during the run
(acknowledgements, threshold or mode changes) and stalls the watchdog caught.

Writes a CSV (one row per cycle: per segment the policy state, contact disk, force level and
thresholds, the STOP level compared with the high one, force vector, residual and its
threshold), the replay's own event log beside it, and with ``--recording OUT.rrd`` a rerun
recording holding the original run and the replay's estimates under ``replay/``
(crguard.supervisor.recording_compare). The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crguard.drivers.playback import PlaybackRobotIO, RecordedInputs
from crguard.supervisor.config import compose_configs, load_service_config
from crguard.supervisor.events import EventKind, LoggedEvent
from crguard.supervisor.snapshot import FloatArray

#: settings a replay always runs with: its inputs from the recording, nothing on the machine's
#: scheduler, no recorder of the service's own (the comparison recording is written apart)
REPLAY_SETTINGS = ("robot_io.plugin=playback", "recording.enabled=false",
                   "loop.realtime_priority=null", "loop.cpus=null", "loop.freeze_gc=false")
#: cycles between progress-bar updates
PROGRESS_EVERY = 200


class ReplayError(ValueError):
    """The recording and the configuration do not fit together."""


@dataclass
class SegmentSeries:
    """One segment's replayed outputs, one row per cycle."""

    name: str
    state: FloatArray  # SegmentState value
    disk: FloatArray  # contact disk 1…n, 0: none
    level: FloatArray  # (N, 3) the policy's force level, low and high thresholds
    stop_level: FloatArray  # (N,) what the high threshold was compared with (policy unit)
    force: FloatArray  # (N, 3) estimated contact force, the segment's frame (policy unit)
    residual: FloatArray  # (N, n_residual)
    threshold: FloatArray  # (N, n_residual)


@dataclass
class ReplayResult:
    """What a replay of a recording produced."""

    t: FloatArray  # loop time per cycle, s
    cycle: FloatArray
    segments: list[SegmentSeries]
    events: list[LoggedEvent]
    unit: str
    events_path: Path
    wall_s: float  # stepping the recorded cycles, s
    build_s: float = 0.0  # building the service (compiled packages from the cache), s


class _ReplayClock:
    """The replayed loop's clock: the recorded loop time of the cycle being stepped (s)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def load_replay_config(rrd: Path, configs: Sequence[Path], overrides: Sequence[str],
                       events_path: Path) -> Any:
    """The service config to replay ``rrd`` with: ``configs`` (a base and overlays),
    ``overrides``, then the replay's own settings."""
    base, from_overlays = compose_configs(list(configs))
    forced = [*REPLAY_SETTINGS, f"robot_io.options.recording={rrd.resolve()}",
              f"eventlog.path={events_path}"]
    return load_service_config(base, [*from_overlays, *overrides, *forced])


def replay_recording(rrd: Path, configs: Sequence[Path], overrides: Sequence[str],
                     events_path: Path, progress: bool = False) -> ReplayResult:
    """Step the configured service once per recorded cycle of ``rrd`` (see the module)."""
    from crguard.supervisor.service import Service

    start = time.monotonic()
    loaded = load_replay_config(rrd, configs, overrides, events_path)
    clock = _ReplayClock()
    service = Service(loaded, token=None, rest=None, clock=clock)
    try:
        io = service.robot_io
        assert isinstance(io, PlaybackRobotIO) and io.inputs is not None
        inputs: RecordedInputs = io.inputs
        rate = loaded.service.loop.rate_hz
        if rate != inputs.layout.rate_hz:
            raise ReplayError(
                f"loop.rate_hz: the recording ran at {inputs.layout.rate_hz:g} Hz and the "
                f"configuration asks for {rate:g} Hz; the estimators' filters are discrete at "
                f"the loop's period: --set loop.rate_hz={inputs.layout.rate_hz:g}")
        built = time.monotonic()
        segments = _step_all(service, inputs, clock, progress)
        stepped = time.monotonic()
        service.writer.flush(10.0)
        events = _all_events(service)
    finally:
        service.stop()
    return ReplayResult(inputs.t.copy(), inputs.loop[:, 0].copy(), segments, events,
                        loaded.service.policy.unit, events_path, stepped - built, built - start)


def _step_all(service: Any, inputs: RecordedInputs, clock: _ReplayClock,
              progress: bool) -> list[SegmentSeries]:
    """Every recorded cycle through ``service.step``; the frames' outputs per segment."""
    n = len(inputs)
    layout = service.layout
    segments = [SegmentSeries(s.name, np.zeros(n), np.zeros(n), np.zeros((n, 3)), np.zeros(n),
                              np.zeros((n, 3)), np.zeros((n, s.n_residual)),
                              np.zeros((n, s.n_residual))) for s in layout.segments]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc="replay", unit="cycle", file=sys.stderr)
    service.writer.start()
    service.handle.loop_started(0.0)
    loop = service.loop
    policies = service.handle.policy.segments
    for k in range(n):
        row = inputs.loop[k]
        t = float(row[1])
        clock.now = t
        service.cycle = int(row[0])
        loop.last_overrun = bool(row[3] > 0.5)
        service.step(t, t)
        frame = service.buffer.newest()
        for out, s, pol in zip(segments, frame.segments, policies, strict=True):
            out.state[k] = s.state
            out.disk[k] = s.disk
            out.level[k] = (s.level, s.low, s.high)
            out.stop_level[k] = pol.stop_level
            out.force[k] = s.wrench[:3]
            out.residual[k] = s.residual
            out.threshold[k] = s.residual_threshold
        if bar is not None and (k + 1) % PROGRESS_EVERY == 0:
            bar.update(PROGRESS_EVERY)
    if bar is not None:
        bar.update(n - bar.n)
        bar.close()
    return segments


def _all_events(service: Any) -> list[LoggedEvent]:
    events: list[LoggedEvent] = []
    while batch := service.event_log.since(events[-1].id if events else 0, limit=1000):
        events += batch
    return events


def write_csv(path: Path, result: ReplayResult) -> None:
    """One row per cycle: t, cycle, then per segment its outputs (17 significant digits)."""
    names = ["t", "cycle"]
    columns: list[FloatArray] = [result.t[:, None], result.cycle[:, None]]
    for s in result.segments:
        p = s.name
        names += [f"{p}_state", f"{p}_disk", f"{p}_level", f"{p}_low", f"{p}_high",
                  f"{p}_stop_level", f"{p}_fx", f"{p}_fy", f"{p}_fz"]
        names += [f"{p}_r{i}" for i in range(s.residual.shape[1])]
        names += [f"{p}_threshold{i}" for i in range(s.threshold.shape[1])]
        columns += [s.state[:, None], s.disk[:, None], s.level, s.stop_level[:, None], s.force,
                    s.residual, s.threshold]
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.hstack(columns), delimiter=",", header=",".join(names), comments="",
               fmt="%.17g")


def summary(result: ReplayResult) -> dict[str, Any]:
    """The replay's events and extent as one JSON-ready mapping."""
    def first(kind: EventKind) -> dict[str, float]:
        out: dict[str, float] = {}
        for e in result.events:
            if e.kind == kind and e.segment is not None and e.segment not in out:
                out[e.segment] = round(e.t, 6)
        return out

    return {
        "cycles": len(result.t),
        "duration_s": float(result.t[-1] - result.t[0]) if len(result.t) else 0.0,
        "build_s": round(result.build_s, 3),
        "wall_s": round(result.wall_s, 3),
        "realtime_factor": round(float(result.t[-1] - result.t[0]) / result.wall_s, 2)
        if len(result.t) and result.wall_s > 0 else None,
        "events": len(result.events),
        "first_contact_s": first(EventKind.CONTACT_ONSET),
        "first_stop_s": first(EventKind.STOP),
        "stop_disks": {e.segment: e.data.get("disk") for e in result.events
                       if e.kind == EventKind.STOP and e.segment is not None},
        "events_path": str(result.events_path),
    }


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="crguard replay", description=__doc__.split("\n")[0])
    ap.add_argument("recording", type=Path, help="a service recording (.rrd; its later "
                    "parts <name>.part2.rrd, … are read with it)")
    ap.add_argument("--config", type=Path, action="append", required=True,
                    help="the service config to replay with (repeat: a base, then overlays)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a setting, e.g. estimators.gmo.gain_per_s=40 (repeatable)")
    ap.add_argument("--out", type=Path, required=True, help="output CSV, one row per cycle")
    ap.add_argument("--recording", dest="out_recording", type=Path, default=None,
                    help="also write a .rrd with the original run and the replay under replay/")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """``crguard replay RUN.rrd --config SERVICE.yaml --out OUT.csv [--recording OUT.rrd]``."""
    from crguard.drivers.base import DriverConfigError
    from crguard.supervisor.errors import ServiceError
    from crguard.supervisor.recording import events_path_beside
    from crguard.supervisor.recording_compare import write_comparison

    args = _parser().parse_args(argv)
    events_path = events_path_beside(args.out)
    try:
        result = replay_recording(args.recording, args.config, args.overrides, events_path,
                                  progress=not args.no_progress and sys.stderr.isatty())
    except (ReplayError, ServiceError, DriverConfigError) as exc:
        print(f"crguard replay: {exc}", file=sys.stderr)
        return 2
    write_csv(args.out, result)
    out = summary(result)
    out["out"] = str(args.out)
    if args.out_recording is not None:
        write_comparison(args.out_recording, args.recording, result)
        out["recording"] = str(args.out_recording)
    print(json.dumps(out))
    return 0


def replay_main(argv: Sequence[str] | None = None) -> int:
    """``crguard replay``: a service recording (``.rrd``) here, a CSV log by the estimators'
    replay (crguard.estimators.offline.replay)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a.endswith(".rrd") and not a.startswith("-") for a in argv[:1]):
        return main(argv)
    from crguard.estimators.offline.replay import main as replay_csv

    return replay_csv(argv)
