"""Contacts during the reliability load phases: whether each one stopped the robot, and how
late. Used by `reliability.py`.

The phases' simulated robot runs :func:`contact_scenario`: the default robot holding still,
a 25 N step at the distal 4th disk for ``CONTACT_S`` every ``CONTACT_EVERY_S`` (physics
time). An :class:`Acker` thread acknowledges every latch as an operator would, as soon as the
service accepts it (the contact gone), so the next contact can latch a STOP of its own.
:func:`stop_record` then matches the phase's STOP events to the contacts on the robot's clock:
an event's ``sensor_time_s`` is the physics time of the sample its cycle used, so the delay
is measured from the contact's onset to the sample that stopped the robot, on one clock.
"""

from __future__ import annotations

import statistics
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

#: the scripted contacts (physics time, s): the first onset, the onset spacing, the duration
CONTACT_FIRST_S, CONTACT_EVERY_S, CONTACT_S = 3.0, 4.0, 1.0
#: a STOP later than this after a contact's end is not that contact's, s
MATCH_AFTER_END_S = 0.5
#: after a refused acknowledgement (a fault that persists), the next try of it, s
REFUSED_RETRY_S = 0.5


@dataclass(frozen=True)
class Contact:
    start_s: float
    end_s: float


def contact_scenario(repo: Path, folder: Path, total_s: float) -> tuple[Path, list[Contact]]:
    """The default scenario run until stopped with contacts every ``CONTACT_EVERY_S`` for
    ``total_s``; returns its file and the contacts."""
    data = yaml.safe_load((repo / "configs" / "scenarios" / "default.yaml").read_text())
    sc = data["scenario"]
    sc["name"], sc["duration_s"] = "reliability-load-contacts", 0.0
    base = dict(sc["contacts"][0])
    contacts = []
    t = CONTACT_FIRST_S
    while t < total_s:
        contacts.append(Contact(t, t + CONTACT_S))
        t += CONTACT_EVERY_S
    sc["contacts"] = [{**base, "start_s": c.start_s, "end_s": c.end_s} for c in contacts]
    path = folder / "contacts.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path, contacts


class Acker:
    """Acknowledges every latching event of ``service`` once the service accepts it: tried
    while the snapshot shows its segment with no contact detected, and every
    ``REFUSED_RETRY_S`` while the service refuses it for a fault that persists."""

    def __init__(self, service: Any, poll_s: float = 0.05) -> None:
        self.service = service
        self.poll_s = poll_s
        self.acked = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="reliability-acker",
                                        daemon=True)

    def start(self) -> Acker:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        from crguard.supervisor.eventlog import EventLogError, UnknownEvent
        from crguard.supervisor.handle import AckRefused

        handle, since, pending = self.service.handle, 0, []
        next_try: dict[int, float] = {}
        while not self._stop.wait(self.poll_s):
            for e in handle.event_log.since(since, 1000):
                since = e.id
                if e.latching:
                    pending.append((e.id, e.segment))
            snap = handle.snapshot()
            busy = set() if snap is None else {
                seg.name for seg in snap.segments if seg.detected}
            now = time.monotonic()
            for event_id, segment in list(pending):
                if segment in busy or now < next_try.get(event_id, 0.0):
                    continue  # a contact still detected: the service would refuse
                try:
                    handle.ack(event_id, by="reliability")
                except AckRefused:  # a fault persists (refusal logged): again in a while
                    next_try[event_id] = now + REFUSED_RETRY_S
                    continue
                except (UnknownEvent, EventLogError):  # acknowledged already (another
                    pass  # acknowledger, or superseded), or not acknowledgeable
                else:
                    self.acked += 1
                pending.remove((event_id, segment))


def robot_time(service: Any) -> float | None:
    """The robot's clock of the newest snapshot, s."""
    snap = service.handle.snapshot()
    return None if snap is None else float(snap.sensor_time)


def stop_record(service: Any, contacts: list[Contact], t_from: float | None,
                t_to: float | None) -> dict[str, Any]:
    """The contacts wholly inside the phase's robot-time window [t_from, t_to]: how many
    stopped the robot (a STOP of the distal segment without fault names, its sample inside the
    contact or up to ``MATCH_AFTER_END_S`` after), how many came while the segment was latched
    already (a fault's STOP not yet released: the robot was stopped), the rest missed; the
    delays from onset (ms), and every STOP of the window that no contact explains, with its
    cause."""
    if t_from is None or t_to is None:
        return {"contacts": 0, "note": "no robot time"}
    handle = service.handle  # this run's events only: the log file may hold earlier runs'
    stops = [e for e in handle.event_log.since(handle.first_event_id - 1, 100_000)
             if e.kind.value == "stop" and e.data.get("sensor_time_s") is not None
             and t_from <= e.data["sensor_time_s"] <= t_to]
    inside = [c for c in contacts if c.start_s >= t_from and c.end_s + MATCH_AFTER_END_S <= t_to]
    events = handle.event_log.since(handle.first_event_id - 1, 100_000)
    # robot time − loop time, from the events that carry both (constant to within a cycle)
    offsets = [e.data["sensor_time_s"] - e.t for e in events
               if e.data.get("sensor_time_s") is not None]
    offset = statistics.median(offsets) if offsets else 0.0

    def latched_at(robot_t: float) -> bool:
        """Whether the distal segment was latched (an unreleased STOP, FAULT or COMPLIANCE)."""
        state = False
        for e in events:
            if e.t > robot_t - offset:
                break
            if e.segment == "distal" and e.kind.value in ("stop", "fault", "compliance"):
                state = True
            elif e.segment == "distal" and e.kind.value == "released":
                state = False
        return state

    delays, used, already = [], set(), 0
    for c in inside:
        if latched_at(c.start_s):  # stopped already (a fault's latch not yet released)
            already += 1
            continue
        for e in stops:
            st = e.data["sensor_time_s"]
            if (e.segment == "distal" and not e.data.get("faults")
                    and c.start_s <= st <= c.end_s + MATCH_AFTER_END_S):
                delays.append(1e3 * (st - c.start_s))
                used.add(e.id)
                break
    def scripted(e: Any) -> bool:  # a contact's STOP, of a contact not wholly in the window
        st = e.data["sensor_time_s"]
        return (e.segment == "distal" and not e.data.get("faults") and any(
            c.start_s <= st <= c.end_s + MATCH_AFTER_END_S for c in contacts))

    others = [f"{e.segment}: {'+'.join(e.data.get('faults') or []) or 'force'} at "
              f"{e.data['sensor_time_s']:.2f} s" for e in stops
              if e.id not in used and not scripted(e)]
    return {"contacts": len(inside), "stopped": len(delays), "already_stopped": already,
            "missed": len(inside) - len(delays) - already,
            "stop_delay_ms_p50": round(statistics.median(delays), 1) if delays else None,
            "stop_delay_ms_max": round(max(delays), 1) if delays else None,
            "other_stops": others}
