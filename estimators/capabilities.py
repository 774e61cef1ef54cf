"""What an estimator offers beyond the base contract, declared by inheriting these mixins.

The service (and the offline tools) check them with ``isinstance`` / ``issubclass`` on the
estimator, so a plugin states its extras in its class line and the type checker sees them:

- :class:`TakesVelocity`: built with ``velocity=`` a :class:`~.velocity.VelocitySource`; the
  loop then hands it the Kalman filter on the raw sensor readings;
- :class:`ReadsSkin`: takes the newest skin sample before every step (``set_skin``);
- :class:`Diagnoses`: judges its sources against each other and keeps one code per row;
- :class:`ReportsResidualForce`: keeps the contact force as its observer residual alone sees it
  (what another segment's observer sees of the same contact through the coupling);
- :class:`ProvidesModelTerms`: gives the model terms of its last model call, for thresholds
  that follow the state;
- :class:`ReportsInertiaResponse`: once asked, tracks the residual its recursion would show if
  its inertia were off by 100 % (the threshold's inertia term);
- :class:`LagsResidual`: its residual follows a generalized-force error through a known linear
  lag, which the threshold's bound then follows too;
- :class:`TakesGravity`: takes each row's gravity in its base frame (rows watching robots on
  bases mounted differently from the robot file's).

Class flags that change the base contract itself (``accepts_known_force``,
``provides_geometry``) stay on :class:`~.base.Estimator`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar, Protocol, cast

import numpy as np
import numpy.typing as npt
import torch

from crguard.segments.dynamics import CycleTerms

from .base import Estimator
from .thresholds import ResidualLag
from .velocity import VelocitySource


class TakesVelocity:
    """Its constructor takes ``velocity: VelocitySource | None`` (keyword): a source given
    there replaces the one the estimator would build from its ``velocity`` settings."""


class VelocityConstructor(Protocol):
    """The constructor of a :class:`TakesVelocity` estimator, as its callers use it."""

    def __call__(self, params: Any, config: Any, *, segment_names: Sequence[str],
                 velocity: VelocitySource | None, **kwargs: Any) -> Estimator: ...


def velocity_constructor(cls: type[Estimator]) -> VelocityConstructor | None:
    """``cls`` as a constructor that takes ``velocity=``, or None where it does not declare
    :class:`TakesVelocity`."""
    return cast(VelocityConstructor, cls) if issubclass(cls, TakesVelocity) else None


class ReadsSkin(ABC):
    """Reads the sensory skin: the caller hands it the newest sample before every step."""

    @abstractmethod
    def set_skin(self, contact: npt.NDArray[np.bool_] | Sequence[Sequence[bool]],
                 force_n: npt.NDArray[np.float64] | Sequence[Sequence[float]]) -> None:
        """Contact flags (P, D) and force magnitudes (P, D), N, one column per disk."""


class Diagnoses(ABC):
    """Keeps a per-row code in ``diagnostic`` (numpy ints, (P,)), code i named by
    ``diagnostic_names[i]``; the service publishes the name in the snapshot, ``GET
    /v1/contact`` and the events."""

    diagnostic_names: ClassVar[tuple[str, ...]]
    diagnostic: npt.NDArray[np.integer]


class ReportsResidualForce(ABC):
    """Keeps ``residual_force_local`` (P, 3), N, in the contact disk's frame: the contact force
    as the observer residual alone fits it (NaN rows: none fitted)."""

    residual_force_local: npt.NDArray[np.float64]


class ProvidesModelTerms(ABC):
    """Gives the model terms of its last model call."""

    @abstractmethod
    def model_terms(self) -> CycleTerms | None:
        """Stiffness ``Kq``, gravity, friction, … per row (N·m²) of the last step's model call;
        None before the first step or where the estimator did not evaluate the model."""


class ReportsInertiaResponse(ABC):
    """Tracks, once asked, the residual an inertia error would leave in it
    (:class:`~.thresholds.InertiaResponse`)."""

    @abstractmethod
    def track_inertia(self) -> None:
        """Start tracking the inertia response from the next step on (built once, at set-up)."""

    @abstractmethod
    def inertia_response(self) -> npt.NDArray[np.float64] | None:
        """The residual (P, n), N·m², that a 100 % error of ``M`` would leave after the last
        step; None unless :meth:`track_inertia` was called."""


class LagsResidual(ABC):
    """Its residual follows a generalized-force error through a linear lag with a nonnegative
    impulse response (:class:`~.thresholds.ResidualLag`)."""

    @abstractmethod
    def residual_lag(self) -> ResidualLag:
        """A new lag for bounds of this estimator's rows and coordinates (its own gain, period
        and residual filter)."""


class TakesGravity(ABC):
    """Takes each row's gravity in its own base frame."""

    @abstractmethod
    def set_gravity(self, gravity_base: torch.Tensor) -> None:
        """Gravity (rows, 3), m/s², in each row's base frame."""
