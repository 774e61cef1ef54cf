"""The loop's raw inputs as a service recording holds them, and a robot I/O that plays them back.

The service records, at the loop's rate (``recording.raw``, on by default), what its loop read
each cycle: the readings row per segment (string lengths m, then capstan angles rad), the
capstan torques (N·m), the robot's clock of the shape sample (s), the skin's per-disk contact and
force (N) where a segment has a skin, and per cycle the executed cycle index, the loop time (s),
each sensor source's sample age (s) and whether the previous cycle overran. `read_inputs`
reads them back from the ``.rrd`` files (rerun's own reader); `PlaybackRobotIO` (robot I/O
``playback``) serves them to a service one cycle per ``poll``, so ``crguard replay RUN.rrd``
runs the loop's own stages on them.

Entities (timeline ``loop_time``, every value a ``Scalars`` row of float64, exact):

=================================  ============================================  ==========
entity                             one row per cycle                             unit
=================================  ============================================  ==========
``inputs/loop``                    cycle, t, largest age, overrun, age per       -, s, s, -,
                                   source (the layout's ``sources``)             s
``inputs/{segment}/readings``      string lengths …, capstan angle 1, 2          m, rad
``inputs/{segment}/torques``       capstan torque 1, 2                           N·m
``inputs/{segment}/sensor_time``   the robot's clock of the shape sample         s
``inputs/{segment}/skin_contact``  per disk 1 … n: 1 in contact, else 0          -
``inputs/{segment}/skin_force``    per disk 1 … n                                N
=================================  ============================================  ==========

``inputs`` holds the layout as static JSON text (`InputLayout`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict

from .base import Clock, DriverConfigError, DriverCounters
from .command_types import Command
from .robot_io import RobotIO, SegmentChannels

FloatArray = npt.NDArray[np.float64]

INPUTS = "inputs"
LOOP_INPUTS = "inputs/loop"
READINGS = "inputs/{segment}/readings"
TORQUES = "inputs/{segment}/torques"
SENSOR_TIME = "inputs/{segment}/sensor_time"
SKIN_CONTACT = "inputs/{segment}/skin_contact"
SKIN_FORCE = "inputs/{segment}/skin_force"
#: the layout's text component in the ``inputs`` entity
LAYOUT_COMPONENT = "layout"
#: columns of ``inputs/loop`` before the per-source ages
LOOP_COLUMNS = ("cycle", "t", "age", "overrun")
#: the layout's format version (a reader refuses another)
FORMAT = 1


class InputsError(ValueError):
    """A recording lacks the loop's raw inputs, or holds them with gaps or another layout."""


@dataclass(frozen=True)
class SegmentInputs:
    """One segment's recorded interfaces."""

    name: str
    n_readings: int  # strings + 2 capstan angles
    n_disks: int
    skin: bool  # the skin's columns are recorded


@dataclass(frozen=True)
class InputLayout:
    """What a recording's raw inputs hold: segments in the service's order, sources, rate."""

    segments: tuple[SegmentInputs, ...]
    sources: tuple[str, ...]
    rate_hz: float

    def to_json(self) -> str:
        return json.dumps({"format": FORMAT, **asdict(self)})

    @classmethod
    def from_json(cls, text: str) -> InputLayout:
        data = json.loads(text)
        if data.get("format") != FORMAT:
            raise InputsError(f"the recording's raw inputs have format {data.get('format')!r}; "
                              f"this crguard reads format {FORMAT}")
        return cls(tuple(SegmentInputs(**s) for s in data["segments"]),
                   tuple(data["sources"]), float(data["rate_hz"]))


@dataclass
class RecordedInputs:
    """A recording's raw inputs, one row per executed cycle, in cycle order."""

    layout: InputLayout
    loop: FloatArray  # (N, 4 + sources): LOOP_COLUMNS, then the ages
    readings: list[FloatArray]  # per segment (N, n_readings)
    torques: list[FloatArray]  # per segment (N, 2)
    sensor_time: list[FloatArray]  # per segment (N,)
    skin_contact: list[FloatArray | None]  # per segment (N, n_disks) or None
    skin_force: list[FloatArray | None]

    @property
    def cycles(self) -> npt.NDArray[np.int64]:
        return self.loop[:, 0].astype(np.int64)

    @property
    def t(self) -> FloatArray:
        return self.loop[:, 1]

    def __len__(self) -> int:
        return len(self.loop)


def recording_parts(path: Path) -> list[Path]:
    """``path`` and the parts written after it (``<name>.part2.rrd``, … as the service's
    recorder names them), in order."""
    parts = [path]
    k = 2
    while (nxt := path.with_name(f"{path.stem}.part{k}{path.suffix}")).exists():
        parts.append(nxt)
        k += 1
    return parts


def scalar_rows(batches: list[Any], width: int, what: str
                ) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """(loop_time ns, values (N, width)) of an entity's ``Scalars`` chunks, sorted by time."""
    times: list[npt.NDArray[np.int64]] = []
    values: list[FloatArray] = []
    for b in batches:
        if "Scalars:scalars" not in b.schema.names or "loop_time" not in b.schema.names:
            continue
        col = b.column("Scalars:scalars")
        flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
        if flat.size != len(b) * width:
            raise InputsError(f"{what}: rows of {flat.size / max(1, len(b)):g} values, the "
                              f"layout says {width}")
        times.append(np.asarray(b.column("loop_time").cast("int64").to_numpy()))
        values.append(flat.reshape(len(b), width))
    if not times:
        return np.zeros(0, np.int64), np.zeros((0, width))
    t = np.concatenate(times)
    order = np.argsort(t, kind="stable")
    return t[order], np.concatenate(values)[order]


def read_inputs(path: str | Path) -> RecordedInputs:
    """The raw inputs of the service recording ``path`` (and its later parts); `InputsError`
    when it has none (a recording made with ``recording.raw: false`` or by an older crguard),
    when cycles are missing (blocks dropped while the writer was behind), or when the file is
    corrupt. rerun's reader runs in a child interpreter: on some corrupt files it aborts the
    process it runs in (a Rust panic), which here is an `InputsError` naming the file."""
    import pickle
    import subprocess
    import sys

    path = Path(path)
    if not path.exists():
        raise InputsError(f"{path}: no such recording")
    code = "import sys; from crguard.drivers.playback import child_main; child_main()"
    done = subprocess.run([sys.executable, "-c", code], input=str(path.resolve()).encode(),
                          capture_output=True, check=False)
    if done.returncode != 0 or not done.stdout:
        why = (done.stderr.decode(errors="replace").strip().splitlines() or ["no output"])
        at = next((k for k, line in enumerate(why) if "panicked" in line), None)
        reason = why[at + 1] if at is not None and at + 1 < len(why) else why[-1]
        raise InputsError(f"{path}: the recording is corrupt or unreadable (rerun's reader "
                          f"exited with {done.returncode}: {reason[:300]}); record the run "
                          "again")
    kind, value = pickle.loads(done.stdout)
    if kind == "error":
        raise InputsError(value)
    inputs: RecordedInputs = value
    return inputs


def child_main() -> None:
    """The child interpreter of `read_inputs`: a path on stdin, ("inputs", RecordedInputs) or
    ("error", message) pickled to stdout."""
    import pickle
    import sys

    path = Path(sys.stdin.read().strip())
    try:
        out: tuple[str, Any] = ("inputs", read_inputs_here(path))
    except InputsError as exc:
        out = ("error", str(exc))
    except (RuntimeError, OSError) as exc:  # the reader's refusal of a damaged file
        out = ("error", f"{path}: cannot read the recording: {exc}")
    sys.stdout.buffer.write(pickle.dumps(out))
    sys.stdout.flush()


def read_inputs_here(path: Path) -> RecordedInputs:
    """`read_inputs` in this process (a corrupt file may abort it: see there)."""
    import warnings

    from rerun.chunk import RrdReader  # rerun loads only for a replay

    chunks: dict[str, list[Any]] = {}
    layout_text: str | None = None
    for part in recording_parts(path):
        with warnings.catch_warnings():  # a file without its footer is read by a full scan
            warnings.simplefilter("ignore")
            reader = RrdReader(part)
        for chunk in reader.store().stream():
            entity = chunk.entity_path.lstrip("/")
            if not entity.startswith(INPUTS):
                continue
            batch = chunk.to_record_batch()
            if entity == INPUTS:
                for name in batch.schema.names:
                    if name.endswith(LAYOUT_COMPONENT):
                        value = batch.column(name).to_pylist()[0]
                        layout_text = value[0] if isinstance(value, list) else value
                continue
            chunks.setdefault(entity, []).append(batch)
    if layout_text is None:
        raise InputsError(
            f"{path} holds no raw loop inputs (entity {INPUTS!r}: string lengths, capstan "
            "angles, torques, skin, sample times): it was recorded with recording.raw: false "
            "(--no-raw) or by a crguard before raw inputs were recorded. Record the run again "
            "with recording.raw: true (the default)")
    layout = InputLayout.from_json(layout_text)
    n_loop = len(LOOP_COLUMNS) + len(layout.sources)
    t_ns, loop = scalar_rows(chunks.get(LOOP_INPUTS, []), n_loop, LOOP_INPUTS)
    if not len(loop):
        raise InputsError(f"{path}: the raw inputs' layout is there but no cycle was recorded")
    cycles = loop[:, 0]
    steps = np.diff(cycles)
    if len(cycles) and (cycles[0] != 0 or (steps != 1).any()):
        gaps = np.flatnonzero(steps != 1)
        first = (f"cycles {int(cycles[gaps[0]]) + 1}…{int(cycles[gaps[0] + 1]) - 1} "
                 f"(t = {loop[gaps[0], 1]:.3f} s)" if len(gaps) else
                 f"cycles 0…{int(cycles[0]) - 1}")
        raise InputsError(
            f"{path}: the raw inputs miss {first} and {max(0, len(gaps) - 1)} more gaps: blocks "
            "were dropped while the recording writer was behind (recording.drop_when_behind) "
            "or a part is missing; the observers integrate over every cycle, so this run "
            "cannot be replayed past the gap")

    def per_segment(template: str, seg: SegmentInputs, width: int) -> FloatArray:
        entity = template.format(segment=seg.name)
        t_seg, values = scalar_rows(chunks.get(entity, []), width, entity)
        if len(t_seg) != len(t_ns) or (t_seg != t_ns).any():
            raise InputsError(f"{path}: {entity} has {len(t_seg)} rows at other times than "
                              f"{LOOP_INPUTS}'s {len(t_ns)}")
        return values

    readings, torques, sensor_time, contact, force = [], [], [], [], []
    for seg in layout.segments:
        readings.append(per_segment(READINGS, seg, seg.n_readings))
        torques.append(per_segment(TORQUES, seg, 2))
        sensor_time.append(per_segment(SENSOR_TIME, seg, 1)[:, 0])
        contact.append(per_segment(SKIN_CONTACT, seg, seg.n_disks) if seg.skin else None)
        force.append(per_segment(SKIN_FORCE, seg, seg.n_disks) if seg.skin else None)
    return RecordedInputs(layout, loop, readings, torques, sensor_time, contact, force)


class PlaybackOptions(BaseModel):
    """``robot_io.options`` of the ``playback`` robot I/O."""

    model_config = ConfigDict(extra="forbid")

    recording: Path  # the .rrd whose raw inputs are served


class PlaybackRobotIO(RobotIO):
    """Serves a recording's raw inputs: each ``poll`` moves to the next recorded cycle. For
    replay only (``crguard replay RUN.rrd``): it sends no commands anywhere (each is counted
    as taken) and its sources' ages are the recorded ones."""

    options_model = PlaybackOptions

    def __init__(self, settings: Any, segments: Sequence[SegmentChannels], *,
                 clock: Clock = time.monotonic) -> None:
        super().__init__(settings, segments, clock=clock)
        self.options: PlaybackOptions = self.parse_options(settings)
        self.inputs: RecordedInputs | None = None
        self.row = -1  # the cycle served (-1: none yet)
        self.commands_sent = 0  # commands the replayed service sent (they go nowhere)
        self._counters: tuple[DriverCounters, ...] = ()

    def open(self) -> None:
        try:
            inputs = read_inputs(self.options.recording)
        except InputsError as exc:
            raise DriverConfigError(f"robot_io.options.recording: {exc}") from None
        recorded = [(s.name, s.n_readings, s.n_disks) for s in inputs.layout.segments]
        wanted = [(c.name, c.n_readings, c.n_disks) for c in self.segments]
        if recorded != wanted:
            raise DriverConfigError(
                f"robot_io.options.recording: the recording holds segments (name, readings, "
                f"disks) {recorded}; this configuration watches {wanted}: give the service "
                "config the recorded run used (its segments and robot file)")
        self.inputs = inputs
        self._counters = tuple(DriverCounters() for _ in inputs.layout.sources)

    def close(self) -> None:
        self.inputs = None

    @property
    def source_names(self) -> tuple[str, ...]:
        return self._loaded().layout.sources

    def _loaded(self) -> RecordedInputs:
        if self.inputs is None:
            raise DriverConfigError("the playback robot I/O is not open")
        return self.inputs

    def poll(self, now: float) -> None:
        if self.row + 1 < len(self._loaded()):
            self.row += 1

    def ages(self, now: float, out: npt.NDArray[np.float64]) -> float:
        inputs = self._loaded()
        if self.row < 0:
            out[:] = math.inf
            return math.inf
        row = inputs.loop[self.row]
        out[:] = row[len(LOOP_COLUMNS):]
        return float(row[2])

    def read(self, readings: npt.NDArray[np.float64], torques: npt.NDArray[np.float64]) -> None:
        inputs, j = self._loaded(), max(self.row, 0)
        for i in range(len(self.segments)):
            readings[i] = inputs.readings[i][j]
            torques[i] = inputs.torques[i][j]

    def all_seen(self) -> bool:
        return self.row >= 0

    def sensor_time_s(self, segment: int) -> float:
        return float(self._loaded().sensor_time[segment][max(self.row, 0)])

    def source_counters(self) -> Sequence[DriverCounters]:
        return self._counters

    def has_skin(self, segment: int) -> bool:
        return self._loaded().layout.segments[segment].skin

    def read_skin(self, segment: int, contact: npt.NDArray[np.bool_],
                  force_n: npt.NDArray[np.float64]) -> None:
        inputs, j = self._loaded(), max(self.row, 0)
        recorded_contact, recorded_force = inputs.skin_contact[segment], inputs.skin_force[segment]
        if recorded_contact is None or recorded_force is None:
            super().read_skin(segment, contact, force_n)
            return
        contact[...] = recorded_contact[j] > 0.5
        force_n[...] = recorded_force[j]

    def send(self, command: Command) -> tuple[int, int]:
        self.commands_sent += 1
        return 1, 0
