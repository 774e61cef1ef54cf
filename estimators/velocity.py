"""Velocity sources for the momentum observer: where ``q̇`` (P, n), 1/(m·s), comes from.

A source sees each sample's sensed ``q`` (1/m) and ``τ`` (N·m) and returns the state the
observer evaluates its model at, ``(q_used, q̇)``, plus a per-segment ``ready`` mask. Sources
are stateful and restartable per segment. Model-based sources may reuse the observer's model
terms of the previous cycle through :meth:`VelocitySource.observe_terms` (so the whole cycle
costs one model call).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch

from .base import EstimatorConfigError


class VelocitySource(ABC):
    """Stateful ``q̇`` estimator over P segments."""

    @abstractmethod
    def restart(self, mask: torch.Tensor) -> None:
        """Forget the history of the segments in the bool mask (P,)."""

    @abstractmethod
    def estimate(self, q: torch.Tensor, tau: torch.Tensor, qd_given: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Return ``(q_used (P, n), q̇ (P, n), ready (P,) bool)`` for this sample."""

    def observe_terms(self, mass: torch.Tensor, beta: torch.Tensor) -> None:  # noqa: B027
        """Model terms ``M``, ``β`` the observer computed at this cycle's state (optional)."""


class GivenVelocity(VelocitySource):
    """``q̇`` supplied by the caller each cycle (e.g. an external state estimator)."""

    def __init__(self, n_segments: int, device: torch.device) -> None:
        self._ready = torch.ones(n_segments, dtype=torch.bool, device=device)

    def restart(self, mask: torch.Tensor) -> None:
        pass

    def estimate(self, q: torch.Tensor, tau: torch.Tensor, qd_given: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if qd_given is None:
            raise EstimatorConfigError(
                "velocity.source = 'given' but step() got no qd; pass the estimated q̇ or "
                "configure velocity.source = 'backward' or 'kalman'")
        return q, qd_given, self._ready


class BackwardDifference(VelocitySource):
    """Plain backward difference ``(q_k − q_{k−1})/dt`` — the comparison baseline.

    Noise ``σ_q`` on ``q`` becomes ``√2 σ_q/dt`` on ``q̇``, which the observer multiplies by
    ``K_o M`` (docs/model.md §8): at 1 kHz this ruins the estimate; prefer a model-based source.
    """

    def __init__(self, n_segments: int, n_coords: int, dt: float, dtype: torch.dtype,
                 device: torch.device) -> None:
        self.dt = dt
        self._prev = torch.zeros(n_segments, n_coords, dtype=dtype, device=device)
        self._qd = torch.zeros_like(self._prev)
        self._has = torch.zeros(n_segments, dtype=torch.bool, device=device)
        self._ready = torch.zeros_like(self._has)
        # on the CPU the same operations on numpy views (a fraction of torch's per-call cost
        # on arrays this small): previous q, q̇, has-previous, ready, and ¬has
        self._views = None if self._prev.device.type != "cpu" else (
            self._prev.numpy(), self._qd.numpy(), self._has.numpy(), self._ready.numpy(),
            np.zeros((n_segments, 1), dtype=bool))

    def restart(self, mask: torch.Tensor) -> None:
        self._has[mask] = False

    def estimate(self, q: torch.Tensor, tau: torch.Tensor, qd_given: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if self._views is not None and q.device.type == "cpu":
            prev, qd, has, ready, fresh = self._views
            qn = q.detach().numpy() if q.requires_grad else q.numpy()
            np.subtract(qn, prev, out=qd)
            qd *= 1.0 / self.dt
            np.logical_not(has[:, None], out=fresh)
            np.copyto(qd, 0.0, where=fresh)
            ready[...] = has
            prev[...] = qn
            has[...] = True
            return q, self._qd, self._ready
        torch.sub(q, self._prev, out=self._qd)
        self._qd.mul_(1.0 / self.dt)
        self._qd.masked_fill_(~self._has.unsqueeze(-1), 0.0)
        self._ready.copy_(self._has)
        self._prev.copy_(q)
        self._has.fill_(True)
        return q, self._qd, self._ready
