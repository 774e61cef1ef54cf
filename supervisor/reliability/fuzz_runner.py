"""The fuzz runner: one decoder under fuzz (:class:`FuzzTarget`), the counts of its run
(:class:`FuzzTally`) and :func:`fuzz`, which feeds it hypothesis inputs and counts each
outcome (refused with the documented error, accepted, uncaught, miscounted)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

#: uncaught exceptions kept per target as examples (type, message, input excerpt)
KEPT_EXAMPLES = 5
#: characters of an input shown beside an uncaught exception
SHOWN_INPUT = 200


# -- tallies and the runner -----------------------------------------------------------------
@dataclass
class FuzzTally:
    """Counts of one target's run: inputs fed, refused with the documented error, accepted,
    uncaught (any other exception) and miscounted (a driver's counters that do not add up)."""

    target: str
    inputs: int = 0
    refused: int = 0
    accepted: int = 0
    uncaught: int = 0
    miscounted: int = 0
    seconds: float = 0.0
    examples: list[str] = field(default_factory=list)
    driver_counters: dict[str, int] = field(default_factory=dict)

    def keep(self, what: str) -> None:
        """Keep the description of a failure (the first few only)."""
        if len(self.examples) < KEPT_EXAMPLES:
            self.examples.append(what)

    def as_dict(self) -> dict[str, Any]:
        """Plain copy for JSON output."""
        return {"inputs": self.inputs, "refused": self.refused, "accepted": self.accepted,
                "uncaught": self.uncaught, "miscounted": self.miscounted,
                "seconds": round(self.seconds, 2), "examples": list(self.examples),
                **({"driver_counters": dict(self.driver_counters)} if self.driver_counters
                   else {})}


@dataclass(frozen=True)
class FuzzTarget:
    """One decoder under fuzz: its inputs (`strategy`), how one input is fed (`feed`, which
    returns False when a driver's counters do not add up), and its documented refusal."""

    name: str
    strategy: st.SearchStrategy[Any]
    feed: Callable[[Any], object]
    refusal: tuple[type[BaseException], ...] = ()
    counters: Callable[[], dict[str, int]] | None = None
    """A driver target's counters after the run (its malformed inputs are counted there)."""


def fuzz(target: FuzzTarget, max_examples: int, *, derandomize: bool = False) -> FuzzTally:
    """Feed `target` with up to `max_examples` hypothesis inputs; no exception escapes, each
    outcome is counted in the returned tally (hypothesis may stop early on a small space)."""
    tally = FuzzTally(target.name)

    @settings(max_examples=max_examples, database=None, deadline=None,
              derandomize=derandomize, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(target.strategy)
    def run(value: Any) -> None:
        tally.inputs += 1
        try:
            counted = target.feed(value)
        except target.refusal:
            tally.refused += 1
            return
        except Exception as exc:  # the finding: anything else is a bug
            tally.uncaught += 1
            tally.keep(f"{type(exc).__name__}: {str(exc)[:200]} <- {repr(value)[:SHOWN_INPUT]}")
            return
        tally.accepted += 1
        if counted is False:
            tally.miscounted += 1
            tally.keep(f"counters do not add up <- {repr(value)[:SHOWN_INPUT]}")

    t0 = time.perf_counter()
    run()
    tally.seconds = time.perf_counter() - t0
    if target.counters is not None:
        tally.driver_counters = target.counters()
    return tally
