"""A rerun recording that shows a replay beside the run it replayed.

The original run's chunks are copied as they are (its entity paths, its ``loop_time``); the
replay's residuals, thresholds, force levels and events go under ``replay/`` with the same
entity layout (crguard.supervisor.recording_layout), so one blueprint shows each segment's
recorded and replayed residuals one above the other. Written in this process: a replay is
offline, nothing waits for it. Also `recorded_scalars`, the reader a comparison needs.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from crguard.drivers.playback import recording_parts, scalar_rows
from crguard.supervisor.recording_layout import (
    CONTACT_COLOUR,
    EVENTS,
    FORCE_HIGH,
    FORCE_LEVEL,
    FORCE_LOW,
    RESIDUAL,
    RESIDUALS,
    ROBOT,
    SEGMENT_COLOURS,
    THRESHOLD,
    TIMELINE,
)

if TYPE_CHECKING:
    from crguard.supervisor.replay_recording import ReplayResult

#: the entity root of the replay's estimates
REPLAY_ROOT = "replay"


def recorded_scalars(path: Path, entity: str) -> tuple[npt.NDArray[np.float64],
                                                       npt.NDArray[np.float64]]:
    """(loop time s, values) of one ``Scalars`` entity of a recording and its parts (a
    one-value entity: values (N,)), sorted by time."""
    from rerun.chunk import RrdReader

    batches: list[Any] = []
    for part in recording_parts(path):
        for chunk in RrdReader(part).store().stream():
            if chunk.entity_path.lstrip("/") == entity:
                batches.append(chunk.to_record_batch())
    t_ns, values = scalar_rows(batches, 1, entity)
    return t_ns.astype(np.float64) * 1e-9, values[:, 0]


def comparison_blueprint(names: list[str], unit: str) -> rrb.Blueprint:
    """The robot | per segment the recorded and the replayed residuals | force levels | both
    event logs."""
    series: list[Any] = []
    for s in names:
        series.append(rrb.TimeSeriesView(origin=RESIDUALS.format(segment=s),
                                         name=f"{s} residuals (recorded)"))
        series.append(rrb.TimeSeriesView(origin=f"{REPLAY_ROOT}/" + RESIDUALS.format(segment=s),
                                         name=f"{s} residuals (replayed)"))
    series.append(rrb.TimeSeriesView(origin="force", name=f"force level, recorded ({unit})"))
    series.append(rrb.TimeSeriesView(origin=f"{REPLAY_ROOT}/force",
                                     name=f"force level, replayed ({unit})"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=ROBOT, name="robot (recorded)"),
            rrb.Vertical(*series),
            rrb.Vertical(rrb.TextLogView(origin=EVENTS, name="events (recorded)"),
                         rrb.TextLogView(origin=f"{REPLAY_ROOT}/{EVENTS}",
                                         name="events (replayed)")),
            column_shares=[3, 3, 2],
        ),
        collapse_panels=True,
    )


def write_comparison(out: Path, original: Path, result: ReplayResult) -> None:
    """``out``: the chunks of ``original`` (and its parts) and ``result`` under ``replay/``."""
    from rerun.chunk import RrdReader

    names = [s.name for s in result.segments]
    rec = rr.RecordingStream("crguard-replay")
    out.parent.mkdir(parents=True, exist_ok=True)
    rec.set_sinks(rr.FileSink(str(out)), default_blueprint=comparison_blueprint(names,
                                                                                  result.unit))
    for part in recording_parts(original):
        rec.send_chunks(RrdReader(part).store())
    times = [rr.TimeColumn(TIMELINE, duration=result.t)]
    root = REPLAY_ROOT + "/"
    for k, seg in enumerate(result.segments):
        colour = SEGMENT_COLOURS[k % len(SEGMENT_COLOURS)]
        for i in range(seg.residual.shape[1]):
            for template, values, style in (
                    (RESIDUAL, seg.residual[:, i], rr.SeriesLines(colors=[colour],
                                                                  names=[f"r{i} replayed"])),
                    (THRESHOLD, seg.threshold[:, i],
                     rr.SeriesLines(colors=[(150, 150, 150)], names=[f"threshold{i} replayed"]))):
                path = root + template.format(segment=seg.name, i=i)
                rec.log(path, style, static=True)
                rec.send_columns(path, indexes=times,
                                 columns=rr.Scalars.columns(scalars=np.ascontiguousarray(values)))
        for col, (template, colour_of) in enumerate(((FORCE_LEVEL, colour), (FORCE_LOW,
                                                    (240, 200, 0)), (FORCE_HIGH, CONTACT_COLOUR))):
            path = root + template.format(segment=seg.name)
            rec.log(path, rr.SeriesLines(colors=[colour_of],
                                         names=[f"{seg.name} {template.rsplit('/', 1)[-1]} "
                                                "replayed"]), static=True)
            rec.send_columns(path, indexes=times, columns=rr.Scalars.columns(
                scalars=np.ascontiguousarray(seg.level[:, col])))
    for e in result.events:
        rec.set_time(TIMELINE, duration=e.t)
        rec.log(root + EVENTS, rr.TextLog(
            f"#{e.id} {f'[{e.segment}] ' if e.segment else ''}{e.message}",
            level="ERROR" if e.latching else "INFO"))
    rec.flush(timeout_sec=30.0)
    rec.disconnect()
