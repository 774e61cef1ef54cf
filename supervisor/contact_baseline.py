"""The contact stage's pre-contact residual (``estimators.wrench.baseline_lookback_s``).

A robot that differs from its model shows a residual without any contact: ``δ·Kq + δ·G +
Q_f error``, which changes with the pose, slowly against the loop. A contact adds ``J(s)ᵀ w``
on top. Fitting the residual as it is lets the bias pull the fit toward the disk whose
Jacobian resembles it (most wrong-disk reports of the detection record). Fitting its change
since before the contact removes what the bias was then and leaves only what it has drifted
since.

:class:`ResidualBaseline` keeps the last ``L + 1`` contact-free residuals of one row in a ring
(allocated once). On the first cycle over threshold it holds the residual ``L`` cycles back
(before the rise that crossed the threshold) and keeps it through the contact. It lets go
only after ``2L`` contact-free cycles: the first ``L`` of them still hold the observer's
decay, and they must leave the ring before a new contact takes its reference from it.

Units are the residual's (N·m²).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class ResidualBaseline:
    """One row's pre-contact residual over ``n`` coordinates, ``lookback`` cycles back."""

    def __init__(self, n: int, lookback: int) -> None:
        if lookback < 1:
            raise ValueError(f"the baseline looks back at least one cycle, not {lookback}")
        self.lookback = lookback
        self._ring: FloatArray = np.zeros((lookback + 1, n))
        self._next = 0  # ring slot the next contact-free residual goes to
        self._count = 0  # contact-free residuals in the ring (≤ lookback + 1)
        self._quiet = 0  # consecutive contact-free cycles
        #: the held reference (valid while :attr:`held`)
        self.value: FloatArray = np.zeros(n)
        self.held = False

    def quiet(self, r: FloatArray) -> None:
        """A contact-free cycle with residual ``r`` (n,): into the ring."""
        self._ring[self._next] = r
        self._next = (self._next + 1) % len(self._ring)
        self._count = min(self._count + 1, len(self._ring))
        self._quiet += 1
        if self.held and self._quiet >= 2 * self.lookback:
            self.held = False

    def contact(self) -> bool:
        """A cycle over threshold: hold the reference if none is held. Returns whether one is
        (none before the first contact-free cycle)."""
        self._quiet = 0
        if not self.held and self._count:
            # the oldest residual in the ring: ``lookback`` cycles back once the ring is full
            oldest = self._next if self._count == len(self._ring) else 0
            np.copyto(self.value, self._ring[oldest])
            self.held = True
        return self.held

    def reset(self) -> None:
        """Forget the ring and the reference (non-finite residuals, a restart)."""
        self._next = self._count = self._quiet = 0
        self.held = False
