"""Abstract estimator: the invariants every contact estimator shares (docs/model.md §§8–9).

An estimator turns sensed modal coefficients ``q`` (P, n) in 1/m and capstan torques ``tau``
(P, 2) in N·m, sampled every ``dt_s`` seconds, into an estimate of the generalized contact force
``κ̂`` (P, n) in N·m² for P segments at once (one batched model call per cycle).

The base class owns what a plugin must not get wrong:

- **build, then run**: the constructor validates the config and preallocates every buffer;
  :meth:`step` writes into them (the returned tensors are views — copy what you keep);
- **sample timing**: a sample spaced more than ``timing_tolerance·dt_s`` off ``dt_s`` is a
  timing fault; every segment is flagged and the estimator restarts at that sample;
- **fail-safe**: a segment whose inputs (or outputs) are not finite is flagged ``fault``, its
  state restarts, and :meth:`step` never raises into the control loop for bad numbers;
- **reset** of all or some segments.

Rows: one per stacked segment (``params`` with P rows), or ``batch`` rows sharing one
parameter row (P = 1) — e.g. many simulated conditions of the same segment in a study.

**Known generalized forces.** :meth:`step` optionally takes ``known`` (P, n), N·m²: forces on
the right-hand side of the equations of motion that the segment model alone does not hold but
the caller knows — the coupling terms of a two-segment robot (the child's motor reactions on
the parent's end disk, the change of the child's gravity with the parent's pose, docs/model.md
§12). An estimator that uses them sets ``accepts_known_force = True`` and reads
:attr:`known` (zeros when none was given); passing ``known`` to one that does not is a
configuration error, never silently ignored.

Plugins implement :meth:`_restart` and :meth:`_update` only.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from crguard.segments import SegmentParams
from crguard.segments.evaluator import Geometry

from .config import EstimatorConfig


class EstimatorError(Exception):
    """Base of the estimators' errors."""


class EstimatorConfigError(EstimatorError, ValueError):
    """An estimator was configured or wired wrongly; the message says how to fix it."""


#: fault reasons, as bit flags in :attr:`EstimatorResult.fault_code`
FAULT_INPUT = 1  # non-finite q, q̇ or τ
FAULT_TIMING = 2  # sample spacing off dt_s
FAULT_OUTPUT = 4  # the model produced a non-finite estimate (e.g. singular mass matrix)


@dataclass
class EstimatorResult:
    """One cycle's estimate for P segments (views into the estimator's buffers).

    ``force`` is the generalized contact force estimate κ̂ (P, n), N·m², at time ``t_estimate``
    (s; one sample behind ``t`` for time-aligned central differences). ``valid`` is False until
    the estimator has warmed up (enough samples) and for faulted segments; ``fault`` marks
    segments whose input or output was unusable this cycle (``fault_code`` says why, bit flags
    ``FAULT_INPUT | FAULT_TIMING | FAULT_OUTPUT``).
    """

    t: float
    t_estimate: float
    force: torch.Tensor
    valid: torch.Tensor
    fault: torch.Tensor
    fault_code: torch.Tensor

    @property
    def any_fault(self) -> bool:
        return bool(self.fault.any())


class Estimator(ABC):
    """Base class of the contact estimators; see the module docstring for the contract."""

    #: registry name
    name: ClassVar[str] = ""
    #: pydantic model validating this estimator's settings
    config_model: ClassVar[type[EstimatorConfig]] = EstimatorConfig
    #: whether :meth:`step` may be given known generalized forces (see the module docstring)
    accepts_known_force: ClassVar[bool] = False
    #: whether the constructor takes ``geometry=True`` and :meth:`geometry` then returns the
    #: frames and disk Jacobians its own model evaluation computed (saves the caller one)
    provides_geometry: ClassVar[bool] = False
    # Other extras (a velocity source, skin input, diagnostics, the residual's own force, model
    # terms) are declared by inheriting the mixins of `crguard.estimators.capabilities`.

    def __init__(self, params: SegmentParams,
                 config: EstimatorConfig | Mapping[str, Any] | None = None,
                 segment_names: Sequence[str] | None = None, batch: int | None = None
                 ) -> None:
        self.config = self.validate_config(config)
        self.params = params
        self.dt = float(self.config.dt_s)
        n_params = int(params.stiffness.shape[0])
        self.n_segments = n_params if batch is None else int(batch)
        if n_params not in (1, self.n_segments):
            raise EstimatorConfigError(
                f"{n_params} stacked segments cannot serve a batch of {self.n_segments} rows; "
                "stack one parameter row per row, or a single row for all")
        self.n_coords = params.n_coords
        #: actuator torques per row: 2 capstans per segment; a coupled chain has 4 (+ elbow)
        self.n_actuators = int(params.capstan_jac.shape[-2])
        if segment_names is not None and len(segment_names) != self.n_segments:
            raise EstimatorConfigError(
                f"{len(segment_names)} segment names for {self.n_segments} stacked segments")
        self.segment_names = (list(segment_names) if segment_names is not None
                              else [f"segment{i}" for i in range(self.n_segments)])
        self.dtype = params.stiffness.dtype
        self.device = params.stiffness.device
        p, n = self.n_segments, self.n_coords
        self._force = torch.zeros(p, n, dtype=self.dtype, device=self.device)
        self._valid = torch.zeros(p, dtype=torch.bool, device=self.device)
        self._fault = torch.zeros(p, dtype=torch.bool, device=self.device)
        self._code = torch.zeros(p, dtype=torch.int32, device=self.device)
        self._all = torch.ones(p, dtype=torch.bool, device=self.device)
        #: known generalized forces of this cycle (P, n), N·m²; zeros unless given to step
        self.known = torch.zeros(p, n, dtype=self.dtype, device=self.device)
        self._known_set = False
        self._t_prev: float | None = None
        self._t_estimate = math.nan
        #: ``ok`` handed to :meth:`_update`: rows without a fault this cycle
        self._ok = torch.zeros(p, dtype=torch.bool, device=self.device)
        self._flags = _FlagViews(self) if self.device.type == "cpu" else None
        self._build()
        self.reset()

    # --- construction ---------------------------------------------------------------------
    @classmethod
    def validate_config(cls, config: EstimatorConfig | Mapping[str, Any] | None
                        ) -> Any:
        """Return ``config`` as this estimator's config model (raises EstimatorConfigError)."""
        if config is None:
            return cls.config_model()
        if isinstance(config, cls.config_model):
            return config
        if isinstance(config, EstimatorConfig):
            config = config.model_dump()
        try:
            return cls.config_model.model_validate(dict(config))
        except Exception as exc:  # pydantic.ValidationError, with every field named
            raise EstimatorConfigError(f"{cls.__name__} config: {exc}") from exc

    @classmethod
    def for_robot(cls, robot: Any, segments: Sequence[str] | None = None,
                  config: EstimatorConfig | Mapping[str, Any] | None = None) -> Estimator:
        """Build one instance over several segments of a :class:`crguard.segments.Robot`."""
        names = list(robot.segments) if segments is None else list(segments)
        return cls(robot.stacked_params(names), config, segment_names=names)

    def _build(self) -> None:  # noqa: B027 - optional hook
        """Preallocate plugin buffers (called once by the constructor, before reset)."""

    # --- the cycle ------------------------------------------------------------------------
    def reset(self, segments: torch.Tensor | None = None) -> None:
        """Restart all segments, or those where the bool mask ``segments`` (P,) is True."""
        mask = self._all if segments is None else segments.to(torch.bool)
        if segments is None:
            self._t_prev = None
        self._force[mask] = 0.0
        self._valid[mask] = False
        self._restart(mask)

    def step(self, t: float, q: torch.Tensor, tau: torch.Tensor,
             qd: torch.Tensor | None = None, known: torch.Tensor | None = None
             ) -> EstimatorResult:
        """Process one sample: time ``t`` s, ``q`` (P, n) 1/m, ``tau`` (P, 2) N·m.

        ``qd`` (P, n), 1/(m·s), is an externally estimated velocity (used by estimators
        configured with ``velocity.source = given``; others ignore it). ``known`` (P, n),
        N·m², are known generalized forces (module docstring), for estimators that accept them.
        """
        q = self._as_input(q, self.n_coords, "q")
        tau = self._as_input(tau, self.n_actuators, "tau")
        qd_t = None if qd is None else self._as_input(qd, self.n_coords, "qd")
        if known is not None:
            if not self.accepts_known_force:
                raise self._known_refused()
            self.known.copy_(self._as_input(known, self.n_coords, "known"))
            self._known_set = True
        elif self._known_set:
            self.known.zero_()
            self._known_set = False
        flags = self._flags
        code = self._code
        if flags is not None:  # CPU: the flag checks on numpy views (see _FlagViews)
            flags.code[...] = 0
        else:
            code.zero_()
        timing = self._t_prev is not None and (
            not math.isfinite(t) or
            abs(t - self._t_prev - self.dt) > self.config.timing_tolerance * self.dt)
        if timing:
            code.fill_(FAULT_TIMING)
            self.reset()
        # a sum is finite only if every entry is: one reduction per input on the usual path,
        # the per-row masks only when something is not finite
        if flags is not None:
            total = flags.total(q, tau, qd_t, self.known if self._known_set else None)
        else:
            total = float(q.sum()) + float(tau.sum())
            if qd_t is not None:
                total += float(qd_t.sum())
            if self._known_set:
                total += float(self.known.sum())
        if not math.isfinite(total):
            q, tau, qd_t = self._input_fault(q, tau, qd_t)
        ok = self._ok
        if flags is not None:
            np.equal(flags.code, 0, out=flags.ok)
        else:
            torch.eq(code, 0, out=ok)
        with torch.no_grad():
            self._t_estimate = self._update(float(t), q, tau, qd_t, ok)
        # the same sum test on the output; the per-row mask only when it fails
        out_total = float(flags.force.sum()) if flags is not None else float(self._force.sum())
        if not math.isfinite(out_total):
            self._output_fault()
        if flags is not None:
            np.not_equal(flags.code, 0, out=flags.fault)
            np.greater(flags.valid, flags.fault, out=flags.valid)  # valid ∧ ¬fault
        else:
            torch.ne(code, 0, out=self._fault)
            self._valid &= ~self._fault
        self._t_prev = float(t) if math.isfinite(t) else None
        return EstimatorResult(float(t), self._t_estimate, self._force, self._valid,
                               self._fault, self._code)

    def _known_refused(self) -> EstimatorConfigError:
        """The error of :meth:`step` given known forces by an estimator that takes none."""
        return EstimatorConfigError(
            f"{type(self).__name__} does not take known generalized forces (the "
            "coupling terms of a two-segment robot); use an estimator that does "
            "(gmo, jfd, skin_fusion) or run the segments uncoupled")

    def _input_fault(self, q: torch.Tensor, tau: torch.Tensor, qd: torch.Tensor | None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Flag and restart the rows of :meth:`step` whose inputs are not finite; return the
        inputs with those rows neutral (zeros), so the batched model call stays finite."""
        bad = ~(torch.isfinite(q).all(-1) & torch.isfinite(tau).all(-1))
        if qd is not None:
            bad |= ~torch.isfinite(qd).all(-1)
        if self._known_set:
            bad |= ~torch.isfinite(self.known).all(-1)
        self._code[bad] |= FAULT_INPUT
        self.reset(bad)
        good = ~bad
        q = torch.where(good.unsqueeze(-1), q, torch.zeros_like(q))
        tau = torch.where(good.unsqueeze(-1), tau, torch.zeros_like(tau))
        if qd is not None:
            qd = torch.where(good.unsqueeze(-1), qd, torch.zeros_like(qd))
        if self._known_set:
            self.known.masked_fill_(bad.unsqueeze(-1), 0.0)
        return q, tau, qd

    def _output_fault(self) -> None:
        """Flag and restart the rows of :meth:`step` whose estimate is not finite."""
        out_bad = ~torch.isfinite(self._force).all(-1)
        self._code[out_bad] |= FAULT_OUTPUT
        self.reset(out_bad)

    def _as_input(self, x: torch.Tensor, width: int, what: str) -> torch.Tensor:
        x = torch.as_tensor(x, dtype=self.dtype, device=self.device)
        if x.dim() == 1 and self.n_segments == 1:
            x = x.unsqueeze(0)
        if x.shape != (self.n_segments, width):
            raise EstimatorConfigError(
                f"{type(self).__name__}.step: {what} has shape {tuple(x.shape)}, expected "
                f"({self.n_segments}, {width}) — one row per stacked segment "
                f"({', '.join(self.segment_names)})"
            )
        return x

    def geometry(self) -> Geometry | None:
        """Node frames and disk Jacobians at the state of the last step (None: not provided)."""
        return None

    # --- plugin hooks ---------------------------------------------------------------------
    @abstractmethod
    def _restart(self, mask: torch.Tensor) -> None:
        """Forget the history of the segments in the bool mask (P,)."""

    @abstractmethod
    def _update(self, t: float, q: torch.Tensor, tau: torch.Tensor, qd: torch.Tensor | None,
                ok: torch.Tensor) -> float:
        """Advance one sample, write ``self._force`` and ``self._valid``; return the estimate
        time. Rows where ``ok`` is False were just restarted and hold neutral inputs."""


class _FlagViews:
    """numpy views of an estimator's flag and output buffers on the CPU, for the checks
    :meth:`Estimator.step` makes every cycle: on arrays of a few entries a numpy call costs a
    fraction of a torch operator's dispatch, and the views share the tensors' memory."""

    def __init__(self, est: Estimator) -> None:
        self.code = est._code.numpy()
        self.fault = est._fault.numpy()
        self.valid = est._valid.numpy()
        self.force = est._force.numpy()
        self.ok = est._ok.numpy()

    @staticmethod
    def total(q: torch.Tensor, tau: torch.Tensor, qd: torch.Tensor | None,
              known: torch.Tensor | None) -> float:
        """The sum of every input entry (finite iff each is)."""
        total = float(_array(q).sum()) + float(_array(tau).sum())
        if qd is not None:
            total += float(_array(qd).sum())
        if known is not None:
            total += float(_array(known).sum())
        return total


def _array(x: torch.Tensor) -> np.ndarray:
    """A CPU tensor's numpy view (through ``detach`` where it is part of an autograd graph)."""
    return x.detach().numpy() if x.requires_grad else x.numpy()
