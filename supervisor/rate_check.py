"""The start-up rate check: time the numeric cycle at build and refuse a rate it cannot hold.

After a warm-up (first-call costs inside torch fall in the build, not the first cycles) the
estimators and the contact stage run a few more cycles at the straight pose; their median is
the numeric cycle's cost. A `loop.rate_hz` whose period leaves that cycle more than
`loop.max_cycle_share` of it is refused in one line naming the cost and the highest rate that
fits: the rest of the period is for driver I/O, the policy, the recorder and the jitter of a
shared machine.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from crguard.supervisor.config import LoopSettings
from crguard.supervisor.contact import ContactStage
from crguard.supervisor.errors import RateError
from crguard.supervisor.estimation_stage import EstimationStage

#: cycles timed at build for the rate check (after the warm-up's 3): their median is the
#: numeric cycle's cost that loop.max_cycle_share compares with the period
RATE_CHECK_CYCLES = 5
WARM_UP_CYCLES = 3


def time_numeric_cycle(estimation: EstimationStage, contact: ContactStage, period_s: float,
                       clock: Callable[[], float], cycles: int = WARM_UP_CYCLES,
                       timed: int = RATE_CHECK_CYCLES) -> float:
    """The median time (s) of ``timed`` numeric cycles after ``cycles`` warm-up ones, on the
    loop's state buffers as they are (the straight pose at build); every estimator and the
    contact stage are reset afterwards. NaN when nothing was timed."""
    times = []
    state = estimation.state
    with torch.no_grad():
        for k in range(cycles + timed):
            start = clock()
            for g in estimation.groups:
                q, tau, z = g.take(state.q_t), g.take(state.tau_t), estimation.readings(g)
                qd = None
                if g.standalone is not None:
                    qd = g.standalone.step(z, tau).qd
                g.estimator.step(k * period_s, q, tau, qd)
            contact.update(estimation.residual, estimation.residual_valid,
                           estimation.observed_force)
            if k >= cycles:
                times.append(clock() - start)
    for g in estimation.groups:
        g.estimator.reset()
        if g.standalone is not None:
            g.standalone.restart()
    contact.reset()
    return float(np.median(times)) if times else math.nan


def check_rate(loop: LoopSettings, cost_s: float) -> None:
    """RateError when a numeric cycle of ``cost_s`` (s) takes more than the loop's share of
    its period (loop.max_cycle_share; None: no check)."""
    share, period = loop.max_cycle_share, loop.period_s
    if share is None or not math.isfinite(cost_s) or cost_s <= share * period:
        return
    highest = share / cost_s
    raise RateError(
        f"loop.rate_hz={loop.rate_hz:g} cannot be held here: the numeric "
        f"cycle (estimators and contact stage) takes {cost_s * 1e3:.2f} ms (median of "
        f"{RATE_CHECK_CYCLES} cycles at build), more than {share:.0%} of the "
        f"{period * 1e3:.3g} ms period (loop.max_cycle_share); the highest rate that "
        f"fits is {highest:.0f} Hz: set loop.rate_hz at or below it, or make the cycle "
        "cheaper (estimators.<name>.compile=true)", cost_s, highest)
