"""``crguard floors RUN.rrd … --config SERVICE.yaml``: residual floors from contact-free runs.

The contact stage sees a contact where a coordinate of a segment's residual ``r`` leaves its
threshold: the floor ``f`` (``estimators.thresholds.residual_noise``, N·m²) plus the cycle's
model-error terms ``b`` (docs/model.md §11). On a robot nothing touches, ``r`` is sensor noise
and model error, and the floor must hold it with headroom. This replays service recordings of
such runs through the service's own stages (crguard.supervisor.replay_recording: the loop's
code), takes ``b = threshold − f`` at the config's floors (the threshold is additive in the
floor) and, per coordinate of each segment, the smallest floor with

    max over cycles of |r| / (b + f) ≤ margin,  i.e.  f ≥ max over cycles of (|r| / margin − b),

rounded up to ``--step`` and never below it. The cycles of the loop's settle time
(``loop.settle_s``) are left out, as the service leaves them out of detection.

The recordings must be of the robot moving as it will in use (the calibration chirp, point to
point moves at speed, both segments, the base as mounted) and holding still at a few poses
(where the model-error terms are smallest and the floor alone holds the noise; a coordinate
whose model-error terms held it on every cycle gets the step, and a note says so), with its
raw inputs (not
``--no-raw``), at the loop rate the floors are for (200 Hz reads 1.3–2× louder than 1 kHz on
the simulated robot), and with nothing touching it: a contact in a recording raises the floors
by its size. The CONTACT and STOP events the replay reports at the config's own floors are
printed as a check.

Writes the floors as a config overlay (``--write OVERLAY.yaml``; ``crguard run --config
SERVICE.yaml --config OVERLAY.yaml``); the last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from crguard.supervisor.replay_recording import ReplayResult, load_replay_config

FloatArray = npt.NDArray[np.float64]

#: the largest share of its threshold (floor plus model-error terms) the contact-free
#: residual may reach on the measured runs: headroom for runs longer than those measured
MARGIN = 0.6
#: floors are rounded up to this, N·m², and never lower (a residual of exactly zero is not
#: a floor: the sensors' noise is never zero)
STEP = 0.005


def required_floors(magnitude: FloatArray, bound: FloatArray, margin: float = MARGIN
                    ) -> FloatArray:
    """Per coordinate, the smallest floor ``f`` (N·m²) with ``|r| ≤ margin · (b + f)`` on
    every cycle: ``max(|r| / margin − b)`` over cycles (axis 0) of ``magnitude`` ``|r|`` and
    ``bound`` ``b`` (cycles, n), N·m². Negative where the model-error terms alone hold it."""
    if not 0.0 < margin <= 1.0:
        raise ValueError(f"margin {margin} must be in (0, 1]")
    return np.max(magnitude / margin - bound, axis=0)


def rounded_floors(required: FloatArray, step: float = STEP) -> FloatArray:
    """``required`` rounded up to a multiple of ``step`` (N·m²), at least ``step``."""
    if not step > 0.0:
        raise ValueError(f"step {step} must be positive")
    # the small tolerance keeps a value that is a multiple of step (to rounding) on it
    steps = np.ceil(np.asarray(required) / step - 1e-9)
    return np.maximum(steps, 1.0) * step


@dataclass
class SegmentFloors:
    """One segment's measured contact-free residual and the floors it allows, N·m²."""

    name: str
    cycles: int
    config_floor: FloatArray  # (n,) the floors the recordings were replayed at
    std: FloatArray  # (n,) standard deviation of r
    max_abs: FloatArray  # (n,) the largest |r|
    ratio_at_config: FloatArray  # (n,) the largest |r| / threshold at the config's floors
    required: FloatArray  # (n,) required_floors
    floors: FloatArray  # (n,) rounded_floors: the suggestion

    def as_dict(self) -> dict[str, Any]:
        def r(x: FloatArray, digits: int) -> list[float]:
            return [round(float(v), digits) for v in x]

        return {"cycles": self.cycles, "config_floor": r(self.config_floor, 6),
                "std": r(self.std, 6), "max_abs": r(self.max_abs, 6),
                "ratio_at_config": r(self.ratio_at_config, 4),
                "required": r(self.required, 6), "floors": r(self.floors, 6)}


@dataclass
class FloorRecord:
    """What ``crguard floors`` measured over its recordings."""

    recordings: list[str]
    rate_hz: float
    margin: float
    step: float
    segments: list[SegmentFloors]
    contact_events: int  # CONTACT onsets the replays reported at the config's floors
    stop_events: int  # STOP events (faults included) the replays reported
    wall_s: float
    notes: list[str] = field(default_factory=list)

    def floors(self) -> dict[str, list[float]]:
        """``estimators.thresholds.residual_noise``: segment name → one floor a coordinate."""
        return {s.name: [round(float(v), 6) for v in s.floors] for s in self.segments}

    def as_dict(self) -> dict[str, Any]:
        return {"recordings": self.recordings, "rate_hz": self.rate_hz, "margin": self.margin,
                "step": self.step, "contact_events": self.contact_events,
                "stop_events": self.stop_events, "floors": self.floors(),
                "segments": {s.name: s.as_dict() for s in self.segments},
                "notes": self.notes, "wall_s": round(self.wall_s, 2)}


class FloorsError(ValueError):
    """The recordings or the configuration cannot give floors."""


def _check_estimators(loaded: Any) -> None:
    other = sorted(name for name, seg in loaded.service.segments.items()
                   if seg.estimator != "gmo")
    if other:
        raise FloorsError(
            f"segments {other} do not run the GMO: the floors are of the GMO's residual "
            "(N·m² per modal coordinate); set their estimator: gmo for the measurement "
            "(--set segments.<name>.estimator=gmo)")


def measure_floors(recordings: Sequence[Path], configs: Sequence[Path],
                   overrides: Sequence[str], margin: float = MARGIN, step: float = STEP,
                   progress: bool = False) -> FloorRecord:
    """Replay every recording with the configuration and measure the floors (the module)."""
    from crguard.supervisor.events import EventKind
    from crguard.supervisor.replay_recording import replay_recording

    if not recordings:
        raise FloorsError("give at least one contact-free service recording (.rrd)")
    start = time.monotonic()
    mags: dict[str, list[FloatArray]] = {}
    bounds: dict[str, list[FloatArray]] = {}
    ratios: dict[str, list[FloatArray]] = {}
    floors: dict[str, FloatArray] = {}
    contacts = stops = 0
    rate = math.nan
    with tempfile.TemporaryDirectory(prefix="crguard-floors-") as tmp:
        for k, rrd in enumerate(recordings):
            events = Path(tmp) / f"replay{k}.events.sqlite3"
            loaded = load_replay_config(rrd, configs, overrides, events)
            _check_estimators(loaded)
            result: ReplayResult = replay_recording(rrd, configs, overrides, events, progress)
            rate = float(loaded.service.loop.rate_hz)
            names = [s.name for s in result.segments]
            n = result.segments[0].residual.shape[1]
            config_floor = loaded.service.estimators.thresholds.floors(names, n)
            keep = (result.t - result.t[0]) >= loaded.service.loop.settle_s
            for s, floor in zip(result.segments, config_floor, strict=True):
                ok = keep & np.isfinite(s.residual).all(1) & np.isfinite(s.threshold).all(1)
                r, thr = np.abs(s.residual[ok]), s.threshold[ok]
                mags.setdefault(s.name, []).append(r)
                bounds.setdefault(s.name, []).append(np.maximum(thr - np.asarray(floor), 0.0))
                ratios.setdefault(s.name, []).append(r / thr)
                if s.name in floors and not np.allclose(floors[s.name], floor):
                    raise FloorsError(f"{s.name}: the configuration's floors changed between "
                                      "recordings")
                floors[s.name] = np.asarray(floor, dtype=float)
            contacts += sum(e.kind == EventKind.CONTACT_ONSET for e in result.events)
            stops += sum(e.kind == EventKind.STOP for e in result.events)
    segments = []
    for name in mags:
        r = np.concatenate(mags[name])
        if len(r) == 0:
            raise FloorsError(f"{name}: no cycle after the settle time in the recordings")
        b = np.concatenate(bounds[name])
        need = required_floors(r, b, margin)
        segments.append(SegmentFloors(name, len(r), floors[name], r.std(0), r.max(0),
                                      np.concatenate(ratios[name]).max(0), need,
                                      rounded_floors(need, step)))
    notes = []
    for seg in segments:
        held = np.flatnonzero(seg.required <= 0.0)
        if len(held):
            notes.append(f"{seg.name}: the model-error terms alone held coordinates "
                         f"{held.tolist()} on every cycle, so their floor is the step "
                         f"({step:g} N·m²): record the robot holding still as well")
    if contacts or stops:
        notes.append(f"at the configuration's floors the replays report {contacts} CONTACT "
                     f"and {stops} STOP events: if something touched the robot in a "
                     "recording, leave that recording out (a contact raises the floors by "
                     "its size)")
    return FloorRecord([str(p) for p in recordings], rate, margin, step, segments, contacts,
                       stops, time.monotonic() - start, notes)


def overlay_text(record: FloorRecord) -> str:
    """The floors as a config overlay (crguard.supervisor.config.overlay_overrides), with the
    measurement under ``floors:`` (kept for the reader, not applied)."""
    body = {"overlay": {"service": {"estimators": {"thresholds": {
        "residual_noise": record.floors()}}}}}
    measured = {"floors": {k: v for k, v in record.as_dict().items() if k != "floors"}}
    head = ("# Residual floors, N·m² per coordinate [x modes 1-3, y modes 1-3] of each "
            "segment,\n# measured by `crguard floors` on contact-free recordings at "
            f"{record.rate_hz:g} Hz (margin {record.margin:g}).\n"
            "# Apply on top of the service config: --config SERVICE.yaml --config THIS.yaml\n")
    return (head + yaml.safe_dump(body, sort_keys=False, default_flow_style=None)
            + yaml.safe_dump(measured, sort_keys=False, default_flow_style=None))


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="crguard floors", description=__doc__.split("\n")[0])
    ap.add_argument("recordings", type=Path, nargs="+",
                    help="service recordings (.rrd, with raw inputs) of contact-free motion")
    ap.add_argument("--config", type=Path, action="append", required=True,
                    help="the service config (repeat: a base, then overlays)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="override a setting (repeatable)")
    ap.add_argument("--margin", type=float, default=MARGIN,
                    help=f"largest share of the threshold the residual may reach "
                         f"(default {MARGIN})")
    ap.add_argument("--step", type=float, default=STEP,
                    help=f"floors rounded up to this, N·m² (default {STEP})")
    ap.add_argument("--write", type=Path, default=None, metavar="OVERLAY.yaml",
                    help="write the floors as a config overlay")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """``crguard floors RUN.rrd … --config SERVICE.yaml [--write OVERLAY.yaml]``."""
    from crguard.drivers.base import DriverConfigError
    from crguard.supervisor.errors import ServiceError

    args = _parser().parse_args(argv)
    try:
        record = measure_floors(args.recordings, args.config, args.overrides, args.margin,
                                args.step, progress=not args.no_progress and sys.stderr.isatty())
    except (ValueError, ServiceError, DriverConfigError) as exc:  # ConfigError included
        print(f"crguard floors: {exc}", file=sys.stderr)
        return 2
    for s in record.segments:
        print(f"{s.name}: max |r| {np.round(s.max_abs, 4).tolist()}, ratio at the config's "
              f"floors {np.round(s.ratio_at_config, 3).tolist()}, floors "
              f"{np.round(s.floors, 4).tolist()} N·m²")
    for note in record.notes:
        print(f"note: {note}")
    out = record.as_dict()
    if args.write is not None:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(overlay_text(record), encoding="utf-8")
        out["overlay"] = str(args.write)
    print(json.dumps(out))
    return 0
