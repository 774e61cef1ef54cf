"""Estimators over a whole logged series: the model evaluated in batches, each estimator's own
per-sample code over the precomputed terms (``crguard replay``'s path).

A log is known in advance. An estimator whose model inputs do not depend on its own outputs
(the momentum observer on a backward-difference or given velocity, the JFD always) asks its
model for states that can be found before it runs. Per window of samples:

1. a *recording* copy of the estimator steps through the window with a stand-in model that
   notes each call's inputs and answers zeros of the right shapes;
2. the noted states are evaluated in a few batched model calls per segment (an AOTInductor
   package from the service's cache when compiled, the eager model otherwise);
3. the *playing* copy steps through the window with a model that answers call ``k`` from
   those results, after checking that the call asks for the noted state (bitwise); a call
   that asks for any other state is evaluated by the model itself.

So the estimates are those of the estimator run sample by sample, whatever it does; only the
model calls are batched. A Kalman velocity feeds the model its own estimate: such an observer
steps sample by sample (with its compiled per-cycle call when compiled), as does any estimator
without a batched model here.

Where the estimator has a *series form* and the log is clean (every value finite, no gap in
time: nothing the stepped estimator would restart on), steps 1 and 3 give way to it: the
states come from the log directly, and the recursion (the GMO's plain or reset window,
:mod:`..gmo_series`) or the FIR (the JFD, :mod:`..jfd_series`) runs along time at once, the
same sums in another order (equal to rounding). A log with faults takes the stepped path.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch

from crguard.segments import SegmentParams
from crguard.segments.evaluator import Evaluator

from ..base import Estimator
from ..config import EstimatorConfig
from ..gmo import MomentumObserver
from ..gmo_series import SeriesRecursion
from ..jfd import JointForceDeviation, RigidBodyModel
from ..jfd_series import JfdSeries
from ..model_terms import combine_terms

#: samples per window: the recorded calls and their answers of one window are held at once
#: (about 1 KB a sample and segment)
WINDOW = 4096
#: states per compiled model call (the evaluator's own chunk: cache-resident intermediates)
COMPILED_BATCH = 128
#: states per eager model call (bounds the eager model's intermediates, ~0.3 MB a state)
EAGER_BATCH = 256


@dataclass(frozen=True)
class Inputs:
    """A logged series for P stacked segments: times (T,) s, ``q`` (T, P, n) 1/m, ``tau``
    (T, P, 2) N·m."""

    t: np.ndarray
    q: torch.Tensor
    tau: torch.Tensor

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class Estimates:
    """An estimator's output per sample: ``force`` (T, P, n) N·m², ``valid`` (T, P), fault
    ``code`` (T, P)."""

    force: np.ndarray
    valid: np.ndarray
    code: np.ndarray
    #: how they were computed beyond the plan ("series form": :func:`_run_series`)
    path: str = ""

    @classmethod
    def empty(cls, t: int, p: int, n: int) -> Estimates:
        return cls(np.zeros((t, p, n)), np.zeros((t, p), dtype=bool),
                   np.zeros((t, p), dtype=np.int32))

    def store(self, k: int, force: torch.Tensor, valid: torch.Tensor, code: torch.Tensor
              ) -> None:
        self.force[k] = force.detach().cpu().numpy()
        self.valid[k] = valid.cpu().numpy()
        self.code[k] = code.cpu().numpy()


class Progress(Protocol):
    def update(self, n: int = 1) -> Any: ...


def run_stepped(est: Estimator, inputs: Inputs, progress: Progress | None = None,
                span: range | None = None, out: Estimates | None = None) -> Estimates:
    """Step ``est`` through the samples of ``span`` (default: all), one call each."""
    span = range(len(inputs)) if span is None else span
    if out is None:
        out = Estimates.empty(len(inputs), est.n_segments, est.n_coords)
    t, q, tau = inputs.t, inputs.q, inputs.tau
    for k in span:
        res = est.step(float(t[k]), q[k], tau[k])
        out.store(k, res.force, res.valid, res.fault_code)
        if progress is not None:
            progress.update(1)
    return out


# --- recording and playing a model function ---------------------------------------------------
def _map(fn: Callable[[torch.Tensor], torch.Tensor], x: Any) -> Any:
    """``fn`` on every tensor of a (nested) NamedTuple of tensors (None stays None)."""
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        return fn(x)
    return type(x)(*(_map(fn, v) for v in x))


def _stack(parts: Sequence[Any], dim: int) -> Any:
    """Stack NamedTuples of tensors field by field (``torch.stack`` along ``dim``)."""
    first = parts[0]
    if first is None:
        return None
    if isinstance(first, torch.Tensor):
        return torch.stack(list(parts), dim)
    return type(first)(*(_stack([p[i] for p in parts], dim) for i in range(len(first))))


def _cat(parts: Sequence[Any]) -> Any:
    first = parts[0]
    if first is None:
        return None
    if isinstance(first, torch.Tensor):
        return torch.cat(list(parts))
    return type(first)(*(_cat([p[i] for p in parts]) for i in range(len(first))))


def _first(n: int) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda x: x[:n]


class _Calls:
    """The model calls of one window: noted inputs, then their answers (K calls of P rows)."""

    def __init__(self, own: Callable[..., Any]) -> None:
        self.own = own  # the model itself, for a call no answer was computed for
        self.inputs: list[tuple[torch.Tensor, ...]] = []
        self._blank: Any = None
        self.answers: Any = None  # fields (K, P, …)
        self.next = 0
        self.misses = 0

    def note(self, *args: torch.Tensor) -> Any:
        """The recording model: note the call, answer zeros (of the first answer's shapes)."""
        self.inputs.append(tuple(a.clone() for a in args))
        if self._blank is None:
            self._blank = _map(torch.zeros_like, self.own(*args))
        return self._blank

    def play(self, *args: torch.Tensor) -> Any:
        """The playing model: the computed answer of this call if it asks for the noted state."""
        k = self.next
        self.next += 1
        if k < len(self.inputs) and all(
                torch.equal(a, b) for a, b in zip(args, self.inputs[k], strict=True)):
            return _map(lambda x: x[k], self.answers)
        self.misses += 1
        return self.own(*args)

    def clear(self) -> None:
        self.inputs.clear()
        self.answers = None
        self.next = 0


class SeriesForm(Protocol):
    """An estimator's computation over a whole series, given its model answers
    (:class:`~..gmo_series.SeriesRecursion`, :class:`~..jfd_series.JfdSeries`)."""

    def applies(self, config: Any, t: Any, *inputs: Any) -> bool: ...

    def states(self, q: torch.Tensor, tau: torch.Tensor) -> list[torch.Tensor]: ...

    def take(self, answer: Any, args: list[torch.Tensor]) -> tuple[np.ndarray, ...]: ...

    @property
    def run(self) -> Callable[..., tuple[np.ndarray, np.ndarray]]:
        """The estimates (T, P, n) and their validity (T, P) from what :meth:`take` gave,
        each array concatenated over the windows (T, P, n)."""


class _Batched:
    """One batchable estimator kind: how to build it around a model function, and how to
    evaluate many of its model calls per segment at once; ``series``: its computation over a
    whole series of answers, where it has one (:class:`SeriesForm`), and the config that
    decides whether it applies to a series."""

    def __init__(self, build: Callable[[Callable[..., Any] | None],
                                       MomentumObserver | JointForceDeviation],
                 evaluators: list[Callable[..., Any]], batch: int,
                 series: tuple[SeriesForm, EstimatorConfig] | None = None) -> None:
        self.build = build
        self.evaluators = evaluators  # per segment: (q, q̇, τ) of `batch` rows → answer
        self.batch = batch
        self.series = series

    def answer(self, calls: list[tuple[torch.Tensor, ...]]) -> Any:
        """Every call's answer, fields (K, P, …): per segment, chunks of ``batch`` states."""
        return self.answer_stacked([torch.stack([c[j] for c in calls])
                                    for j in range(len(calls[0]))])

    def answer_stacked(self, args: list[torch.Tensor]) -> Any:
        """The answers, fields (K, P, …), to K calls whose arguments are stacked (K, P, …)."""
        return _stack([in_batches(fn, [a[:, i] for a in args], self.batch)
                       for i, fn in enumerate(self.evaluators)], 1)


def in_batches(fn: Callable[..., Any], rows: Sequence[torch.Tensor], batch: int) -> Any:
    """``fn`` (a model function of a fixed ``batch`` of rows, e.g. a compiled package)
    over any number K of rows (K, …): chunks of ``batch``, the last padded with its own last
    row, the answers (a tensor or NamedTuple of tensors) concatenated and cut to K."""
    parts = []
    for lo in range(0, rows[0].shape[0], batch):
        chunk = [r[lo:lo + batch] for r in rows]
        n = chunk[0].shape[0]
        if n < batch:  # the package's fixed batch: pad with the chunk's last row
            chunk = [torch.cat([c, c[-1:].expand(batch - n, *c.shape[1:])]) for c in chunk]
        parts.append(_map(_first(n), fn(*chunk)))
    return _cat(parts)


def _gmo_batched(params: SegmentParams, config: dict[str, Any], names: Sequence[str],
                 compile: bool) -> _Batched:
    # the estimators built here never evaluate the model themselves (but for a call without
    # an answer): their own evaluator stays eager
    cfg = MomentumObserver.validate_config(config).model_copy(update={"compile": False})
    batch = COMPILED_BATCH if compile else EAGER_BATCH
    evaluators = []
    for i in range(len(names)):
        ev = Evaluator(params.select(torch.tensor([i])), batch, compile=compile,
                       with_friction=cfg.include_friction)
        if compile:  # build or load the package now (the cycle only; warm_up would also
            _warm_cycle(ev)  # build the disk-Jacobian package, which is not used here)

        def terms(q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, ev: Evaluator = ev
                  ) -> Any:
            # β, p and M only: the observer reads no other term of a played-back call
            return combine_terms(ev.cycle(q, qd, tau), qd, cfg.include_friction,
                                 cfg.include_damping)._replace(terms=None)

        evaluators.append(terms)

    def build(terms: Callable[..., Any] | None) -> MomentumObserver:
        return MomentumObserver(params, cfg, segment_names=names, terms=terms)

    return _Batched(build, evaluators, batch,
                    (SeriesRecursion.from_config(cfg, params.n_coords), cfg))


def _jfd_batched(params: SegmentParams, config: dict[str, Any], names: Sequence[str],
                 compile: bool) -> _Batched:
    cfg = JointForceDeviation.validate_config(config).model_copy(update={"compile": False})
    batch = COMPILED_BATCH if compile else EAGER_BATCH
    evaluators: list[Callable[..., Any]] = []
    for i in range(len(names)):
        model = RigidBodyModel(params.select(torch.tensor([i])), batch, compile=compile,
                               with_friction=cfg.include_friction, backend="aot")
        if compile:
            model.warm_up()  # build or load the package now
        evaluators.append(model)

    def build(model: Callable[..., Any] | None) -> JointForceDeviation:
        return JointForceDeviation(params, cfg, segment_names=names, model=model)

    return _Batched(build, evaluators, batch, (JfdSeries(params, cfg), cfg))


def _warm_cycle(ev: Evaluator) -> None:
    p = ev.params
    z = torch.zeros(ev.batch, p.n_coords, dtype=p.stiffness.dtype)
    ev.cycle(z, z.clone(), torch.zeros(ev.batch, int(p.capstan_jac.shape[-2]), dtype=z.dtype))


class SeriesPlan(NamedTuple):
    """How one estimator runs over a series: ``batched`` (None: stepped) and the estimator."""

    batched: _Batched | None
    stepped: Estimator | None

    @property
    def how(self) -> str:
        return "batched model calls" if self.batched is not None else "per-sample model calls"


def plan(cls: type[Estimator], params: SegmentParams, config: dict[str, Any],
         names: Sequence[str], compile: bool,
         make_stepped: Callable[[], Estimator]) -> SeriesPlan:
    """The batched path for the kinds that have one (a GMO on a backward or given velocity
    without an injected velocity source, the JFD), else the estimator ``make_stepped``
    builds, to be stepped."""
    if cls is MomentumObserver:
        source = MomentumObserver.validate_config(config).velocity.source
        if source in ("backward", "given"):
            return SeriesPlan(_gmo_batched(params, config, names, compile), None)
    if cls is JointForceDeviation:
        return SeriesPlan(_jfd_batched(params, config, names, compile), None)
    return SeriesPlan(None, make_stepped())


def run(plan_: SeriesPlan, inputs: Inputs, progress: Progress | None = None,
        window: int = WINDOW) -> tuple[Estimates, int]:
    """Run an estimator over the whole series; returns its estimates and the number of model
    calls that were not answered from a batch (0 unless the estimator asked for a state other
    than the one it asked for while recording)."""
    if plan_.batched is None:
        assert plan_.stepped is not None
        return run_stepped(plan_.stepped, inputs, progress), 0
    b = plan_.batched
    if b.series is not None and b.series[0].applies(b.series[1], inputs.t, inputs.q.numpy(),
                                                    inputs.tau.numpy()):
        out = _run_series(b, b.series[0], inputs, window)
        if out is not None:
            if progress is not None:
                progress.update(len(inputs))
            return out, 0
    own = b.build(None)  # the model as the estimator builds it, for unanswered calls
    calls = _Calls(own.model_function)
    recording, playing = b.build(calls.note), b.build(calls.play)
    out = Estimates.empty(len(inputs), own.n_segments, own.n_coords)
    t, q, tau = inputs.t, inputs.q, inputs.tau
    misses = 0
    for lo, hi in _windows(len(inputs), window):
        calls.clear()
        for k in range(lo, hi):
            recording.step(float(t[k]), q[k], tau[k])
        calls.answers = b.answer(calls.inputs)
        run_stepped(playing, inputs, progress, range(lo, hi), out)
        misses += calls.misses
        calls.misses = 0
    return out, misses


def _run_series(b: _Batched, form: SeriesForm, inputs: Inputs, window: int
                ) -> Estimates | None:
    """The estimator over the whole series in its series form: the states of every sample,
    their model terms in batched calls per window of samples, then the form's computation
    along time at once. None where an estimate is not finite (the stepped estimator's output
    check then decides)."""
    args = form.states(inputs.q, inputs.tau)
    t_len, p = inputs.q.shape[:2]
    parts: list[tuple[np.ndarray, ...]] = []
    for lo, hi in _windows(t_len, window):
        window_args = [a[lo:hi] for a in args]
        parts.append(form.take(b.answer_stacked(window_args[:3]), window_args))
    force, valid = form.run(*(np.concatenate(x) for x in zip(*parts, strict=True)))
    if not np.isfinite(force).all():
        return None
    return Estimates(force, valid, np.zeros((t_len, p), dtype=np.int32), "series form")


def _windows(total: int, window: int) -> Iterator[tuple[int, int]]:
    for lo in range(0, total, window):
        yield lo, min(lo + window, total)
