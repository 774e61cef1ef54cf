"""``crguard study detection --tune``: thresholds chosen on a training seed, judged on another.

The candidates differ only in what follows the observer — the threshold's model-uncertainty
fractions (inertia, friction), the policy's contact level and its debounce — so one observer
(one model call per cycle) serves all of them (:class:`~.watch.ChainObserver`). On the
training suite each candidate's record is measured; the chosen one is the candidate with no
false STOP and at most ``max_false_contact_per_hour`` false CONTACTs per hour that detects
the most contacts of ≥ 10 N on the target disks (ties: more right disks, then the shorter
median STOP delay). Where no candidate meets the false-alarm limit, the one with the fewest
false alarms is chosen and the result says so. The chosen overrides are then run on the
held-out seed beside the config as given, which is the record to report.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .run import Setting

#: the grid: service-config keys (``--set`` syntax) and the values tried for each
GRID: dict[str, tuple[float, ...]] = {
    "estimators.thresholds.model_uncertainty.inertia": (0.0, 0.1),
    "estimators.thresholds.model_uncertainty.friction": (0.7, 1.0),
    "policy.default_thresholds.low": (4.0, 5.0),  # N: the CONTACT level
    "policy.debounce_cycles": (3, 10),  # cycles over a level before it counts
}
#: the false-alarm target: 1 false CONTACT per 10 minutes of contact-free motion
MAX_FALSE_CONTACT_PER_HOUR = 6.0


@dataclass(frozen=True)
class Choice:
    """The tuner's pick: the setting, whether it met the false-alarm limit, and why."""

    setting: Setting
    values: dict[str, float]
    feasible: bool
    reason: str


def candidates(grid: Mapping[str, Sequence[float]] = GRID) -> list[tuple[Setting, dict[str,
                                                                                    float]]]:
    """Every combination of the grid's values as a named setting (``tune00`` …)."""
    keys = list(grid)
    out = []
    for i, combo in enumerate(itertools.product(*(grid[k] for k in keys))):
        values = dict(zip(keys, combo, strict=True))
        overrides = tuple(f"{k}={_text(v)}" for k, v in values.items())
        out.append((Setting(f"tune{i:02d}", overrides), values))
    return out


def _text(v: float) -> str:
    return str(v) if isinstance(v, int) else f"{v:g}"


def parse_grid(items: Sequence[str]) -> dict[str, tuple[float, ...]]:
    """``KEY=V1,V2,…`` items (``--grid``) over :data:`GRID`: a key given replaces its values;
    integers stay integers (cycle counts)."""
    grid = dict(GRID)
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip() or not text.strip():
            raise ValueError(f"--grid {item!r}: give KEY=V1,V2,… (e.g. "
                             "policy.debounce_cycles=3,5)")
        try:
            values = tuple(int(x) if x.strip().lstrip("-").isdigit() else float(x)
                           for x in text.split(","))
        except ValueError:
            raise ValueError(f"--grid {item!r}: the values must be numbers") from None
        grid[key.strip()] = values
    return grid


def _num(x: Any, default: float) -> float:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else default


def choose(records: Mapping[str, Mapping[str, Any]],
           settings: Sequence[tuple[Setting, dict[str, float]]],
           max_false_contact_per_hour: float = MAX_FALSE_CONTACT_PER_HOUR) -> Choice:
    """The candidate to ship, from each candidate's training record (see the module text)."""
    def alarms(r: Mapping[str, Any]) -> tuple[float, float]:
        return (_num(r["false_stop_per_hour"], math.inf),
                _num(r["false_contact_per_hour"], math.inf))

    def merit(r: Mapping[str, Any]) -> tuple[float, float, float]:
        return (_num(r["detect_rate_10n"], 0.0), _num(r["right_disk_rate"], 0.0),
                -_num(r["stop_delay_p50_ms_25n"], math.inf))

    feasible = [(s, v) for s, v in settings
                if alarms(records[s.name])[0] == 0.0
                and alarms(records[s.name])[1] <= max_false_contact_per_hour]
    if feasible:  # equal merit: the fewer false CONTACTs
        s, v = max(feasible, key=lambda sv: (*merit(records[sv[0].name]),
                                             -alarms(records[sv[0].name])[1]))
        r = records[s.name]
        return Choice(s, v, True, (
            f"{len(feasible)} of {len(settings)} candidates met 0 false STOP and ≤ "
            f"{max_false_contact_per_hour:g} false CONTACT per hour on the training seed; "
            f"this one detected the most (≥ 10 N: {_num(r['detect_rate_10n'], 0.0):.1%})"))
    s, v = min(settings, key=lambda sv: (alarms(records[sv[0].name]),
                                         tuple(-x for x in merit(records[sv[0].name]))))
    fs, fc = alarms(records[s.name])
    return Choice(s, v, False, (
        f"no candidate met the false-alarm limit on the training seed; the fewest false alarms: "
        f"{fs:.1f} false STOP and {fc:.1f} false CONTACT per hour"))
