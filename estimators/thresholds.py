"""Dynamic detection thresholds from state uncertainty, and the detection logic (docs/model.md §11).

The observers' steady-state residual is the model's inverse-dynamics deviation at the state
``x = [q; q̇; q̈]`` (1/m, 1/(m·s), 1/(m·s²)):

    r(x) = M q̈ + C q̇ + G + K q + D q̇ + Q_f − J_θᵀ τ        (N·m²)

A constant unmodelled state error ``Δx`` moves it by ``Δr ≈ (∂r/∂x) Δx``. The sensitivity
``∂r/∂x`` (P, n, 3n): its ``q̈`` block is ``M`` itself (``r`` is linear in ``q̈``), the ``q`` and
``q̇`` blocks come from forward-mode autograd, those 2n directions in one batched call (``C q̇``
in the rigid-body form of :mod:`crguard.segments.rigid_body`: one complex-step direction, where
the Lagrangian form takes n + 1), or by central differences through a compiled model, which
has no forward mode (:func:`residual_sensitivity_fd`, the replay's compiled path). With
``|Δx| = fraction·|x| + floor`` per block, the per-coordinate threshold is

    r_th,i = Σ_j |∂r_i/∂x_j| |Δx_j| + r_noise,i.

Contact is declared when some ``|r_i| > r_th,i`` for ``consecutive`` cycles and released after
``release`` cycles with none over (a GMO ``reset`` window dips to zero every ``n_w`` cycles:
make ``release`` longer than its re-convergence to the threshold). The margin is
``max_i |r_i|/r_th,i − 1`` (> 0: over threshold).

:func:`model_error_threshold` is the loop's threshold under *parameter* uncertainty: the
residual of a contact-free robot whose stiffness, masses and friction are off by the given
fractions is about ``ΔK q + ΔG + ΔQ_f``, bounded per coordinate by
``f_K |Kq| + f_G |G| + f_F |Q_f|``, which is added to the noise floor; a robot that accelerates
adds the inertia error's ``f_M |m|`` (:class:`InertiaResponse`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch.func import jvp

from crguard.segments import SegmentParams
from crguard.segments import dynamics as dyn
from crguard.segments.rigid_body import RigidBodyTerms, rigid_body_terms

from .base import EstimatorConfigError
from .config import ModelUncertainty, ThresholdConfig


def steady_residual(params: SegmentParams, q: torch.Tensor, qd: torch.Tensor,
                    qdd: torch.Tensor, tau: torch.Tensor, include_friction: bool = True
                    ) -> torch.Tensor:
    """``M q̈ + C q̇ + G + K q + D q̇ + Q_f − J_θᵀτ`` (B, n), N·m²."""
    m, h = _mass_and_bias(params, q, qd, tau, include_friction)
    return (m @ qdd.unsqueeze(-1)).squeeze(-1) + h


def _mass_and_bias(params: SegmentParams, q: torch.Tensor, qd: torch.Tensor,
                   tau: torch.Tensor, include_friction: bool, derivative: str = "complex"
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """``M`` (B, n, n) and the rest of the steady residual, ``C q̇ + G + K q + D q̇ + Q_f −
    J_θᵀτ`` (B, n), from one kinematics evaluation (the rigid-body form; ``derivative`` as in
    :func:`~crguard.segments.rigid_body.rigid_body_terms`: "forward" is the one that compiles)."""
    t = rigid_body_terms(params, q, qd, tau, None, include_friction, derivative)
    return t.mass, _bias(params, t, q, qd, tau, include_friction)


def _bias(params: SegmentParams, t: RigidBodyTerms, q: torch.Tensor, qd: torch.Tensor,
          tau: torch.Tensor, include_friction: bool) -> torch.Tensor:
    """``C q̇ + G + K q + D q̇ + Q_f − J_θᵀτ`` (B, n) from a rigid-body evaluation ``t``."""
    h = t.coriolis + t.gravity + dyn.stiffness_force(params, q)
    h = h + params.damping.unsqueeze(-1) * qd
    if include_friction:
        h = h + t.friction.generalized
    act = (params.capstan_jac.transpose(-1, -2) @ tau.unsqueeze(-1)).squeeze(-1)
    return h - act


def residual_sensitivity(params: SegmentParams, q: torch.Tensor, qd: torch.Tensor,
                         qdd: torch.Tensor, tau: torch.Tensor, include_friction: bool = True,
                         derivative: str = "complex") -> torch.Tensor:
    """``∂r/∂x`` (B, n, 3n): the ``q̈`` block is ``M``; the ``q`` and ``q̇`` blocks by
    forward-mode autograd, their 2n tangents batched in one call.

    ``params`` has P = 1 or P = B rows; B states are evaluated together. ``derivative``: how
    ``C q̇`` differentiates along ``q̇`` inside (``"complex"`` eager, ``"forward"`` to compile).
    """
    b, n = q.shape
    nx = 2 * n
    x = torch.cat([q, qd], -1)  # (B, 2n)
    xr = x.unsqueeze(0).expand(nx, b, nx).reshape(nx * b, nx).clone()
    tangents = torch.eye(nx, dtype=q.dtype, device=q.device).unsqueeze(1).expand(nx, b, nx)
    tangents = tangents.reshape(nx * b, nx).clone()
    tau_r = tau.unsqueeze(0).expand(nx, b, -1).reshape(nx * b, -1)
    qdd_r = qdd.unsqueeze(0).expand(nx, b, n).reshape(nx * b, n)
    p_r = params if params.stiffness.shape[0] == 1 else params.select(
        torch.arange(b, device=q.device).repeat(nx))

    def f(xx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m, h = _mass_and_bias(p_r, xx[:, :n], xx[:, n:], tau_r, include_friction,
                              derivative)
        return (m @ qdd_r.unsqueeze(-1)).squeeze(-1) + h, m

    primal, tangent = jvp(f, (xr,), (tangents,))[:2]
    mass, cols = primal[1], tangent[0]  # cols (2n·B, n): column j of every sample
    grad_x = cols.view(nx, b, n).permute(1, 2, 0)
    return torch.cat([grad_x, mass.view(nx, b, n, n)[0]], -1)


#: relative step of :func:`residual_sensitivity_fd`: each state component moves by
#: ``FD_STEP·(1 + |x_j|)``; at random states of the reference distal segment the central
#: differences stay within 5e-9 of forward mode, relative to the largest entry (rounding
#: ~ε/step; truncation ~step²: the terms are smooth)
FD_STEP = 1e-6

#: a rigid-body model over any number of rows: ``(q, q̇, τ) → RigidBodyTerms``
RigidBodyFunction = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], RigidBodyTerms]


def residual_sensitivity_fd(params: SegmentParams, model: RigidBodyFunction, q: torch.Tensor,
                            qd: torch.Tensor, qdd: torch.Tensor, tau: torch.Tensor,
                            include_friction: bool = True) -> torch.Tensor:
    """``∂r/∂x`` (B, n, 3n) as :func:`residual_sensitivity`, its ``q`` and ``q̇`` blocks by
    central differences through ``model`` (e.g. a compiled
    :class:`~crguard.estimators.jfd.RigidBodyModel`, which has no forward-mode derivative):
    ``1 + 4n`` rows per state in one call. ``params``: one segment (P = 1)."""
    b, n = q.shape
    nx = 2 * n
    x = torch.cat([q, qd], -1)  # (B, 2n)
    h = FD_STEP * (1.0 + x.abs())  # (B, 2n)
    eye = torch.eye(nx, dtype=q.dtype, device=q.device)
    shift = eye.unsqueeze(1) * h.unsqueeze(0)  # (2n, B, 2n): direction j, sample, component
    xs = torch.cat([x.unsqueeze(0), x + shift, x - shift]).reshape(-1, nx)  # (1 + 4n)·B rows
    reps = 1 + 2 * nx
    tau_r = tau.repeat(reps, 1)
    t = model(xs[:, :n], xs[:, n:], tau_r)
    res = _bias(params, t, xs[:, :n], xs[:, n:], tau_r, include_friction)
    res = res + (t.mass @ qdd.repeat(reps, 1).unsqueeze(-1)).squeeze(-1)
    res = res.view(reps, b, n)
    plus, minus = res[1:1 + nx], res[1 + nx:]
    grad_x = ((plus - minus) / (2.0 * h.T.unsqueeze(-1))).permute(1, 2, 0)  # (B, n, 2n)
    return torch.cat([grad_x, t.mass.view(reps, b, n, n)[0]], -1)


@dataclass
class Detection:
    """Per-segment detection state after one cycle."""

    detected: torch.Tensor  # (P,) bool
    over: torch.Tensor  # (P, n) bool: |r_i| > r_th,i this cycle
    margin: torch.Tensor  # (P,) max_i |r_i|/r_th,i − 1
    count: torch.Tensor  # (P,) consecutive cycles over (or under, while detected)


class ThresholdDetector:
    """Per-coordinate dynamic thresholds and k-consecutive-cycle detection for P segments."""

    def __init__(self, params: SegmentParams,
                 config: ThresholdConfig | Mapping[str, Any] | None = None,
                 include_friction: bool = True, names: Sequence[str] | None = None) -> None:
        """``names``: the segments' names, P of them (needed where ``residual_noise`` gives
        floors by segment)."""
        if config is None:
            config = ThresholdConfig()
        elif not isinstance(config, ThresholdConfig):
            try:
                config = ThresholdConfig.model_validate(dict(config))
            except Exception as exc:
                raise EstimatorConfigError(f"threshold config: {exc}") from exc
        self.config = config
        self.params = params
        self.include_friction = include_friction
        p, n = int(params.stiffness.shape[0]), params.n_coords
        self.n_segments, self.n_coords = p, n
        dtype, device = params.stiffness.dtype, params.stiffness.device
        by_segment = isinstance(config.residual_noise, dict)
        if by_segment and (names is None or len(names) != p):
            raise EstimatorConfigError("residual_noise gives floors by segment: this detector "
                                       "needs the names of its segments")
        try:
            floors = config.floors(names if names is not None else ["all"] * p, n)
        except ValueError as exc:
            raise EstimatorConfigError(str(exc)) from exc
        #: the floor per coordinate (n,), or per segment and coordinate (P, n), N·m²
        self.noise = torch.tensor(floors if by_segment else floors[0], dtype=dtype,
                                  device=device)
        self._frac = torch.tensor(config.state_error_fraction, dtype=dtype,
                                  device=device).repeat_interleave(n)
        self._floor = torch.tensor(config.state_error_floor, dtype=dtype,
                                   device=device).repeat_interleave(n)
        # the k-consecutive logic's state per segment (host arrays: a few booleans and counts)
        self._detected = np.zeros(p, dtype=bool)
        self._over_count = np.zeros(p, dtype=np.int64)
        self._under_count = np.zeros(p, dtype=np.int64)

    def reset(self) -> None:
        self._detected[:] = False
        self._over_count[:] = 0
        self._under_count[:] = 0

    def state_error(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor
                    ) -> torch.Tensor:
        """Characterized ``|Δx|`` (B, 3n) = fraction·|x| + floor."""
        x = torch.cat([q, qd, qdd], -1)
        return self._frac * x.abs() + self._floor

    def thresholds(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor,
                   tau: torch.Tensor, model: RigidBodyFunction | None = None) -> torch.Tensor:
        """``r_th`` (B, n), N·m², at states (B, n) and torques (B, 2); ``model``: the
        sensitivity by central differences through it (:func:`residual_sensitivity_fd`),
        else by forward-mode autograd over the eager model."""
        with torch.no_grad():
            sens = (residual_sensitivity(self.params, q, qd, qdd, tau, self.include_friction)
                    if model is None else residual_sensitivity_fd(
                        self.params, model, q, qd, qdd, tau, self.include_friction))
        dx = self.state_error(q, qd, qdd)
        return (sens.abs() @ dx.unsqueeze(-1)).squeeze(-1) + self.noise

    def update(self, residual: torch.Tensor, threshold: torch.Tensor,
               valid: torch.Tensor | None = None) -> Detection:
        """One cycle of the k-consecutive logic for residuals (P, n) against thresholds."""
        ratio = residual.abs() / threshold
        over = ratio > 1.0
        if valid is not None:
            over &= valid.unsqueeze(-1)
        detected, count = self._advance(over.any(-1).cpu().numpy()[None])
        device = residual.device
        return Detection(torch.from_numpy(detected[0]).to(device), over,
                         ratio.max(-1).values - 1.0, torch.from_numpy(count[0]).to(device))

    def update_series(self, residual: np.ndarray, threshold: np.ndarray,
                      valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`update` over a whole series, from the current state: residuals and
        thresholds (T, P, n), ``valid`` (T, P); returns ``detected`` (T, P) and the margin
        (T, P). The comparisons in one vectorized pass, the counting per sample."""
        ratio = np.abs(residual) / threshold
        detected, _ = self._advance(((ratio > 1.0) & valid[..., None]).any(-1))
        return detected, ratio.max(-1) - 1.0

    def _advance(self, over_any: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance the counts over cycles whose segments had some coordinate over threshold,
        ``over_any`` (T, P); returns ``detected`` (T, P) and the consecutive cycles over (or
        under, while detected) after each."""
        detected = np.empty(over_any.shape, dtype=bool)
        count = np.empty(over_any.shape, dtype=np.int64)
        det, over_n, under_n = self._detected, self._over_count, self._under_count
        consecutive, release = self.config.consecutive, self.config.release
        for k, hit in enumerate(over_any):
            over_n = np.where(hit, over_n + 1, 0)
            under_n = np.where(hit, 0, under_n + 1)
            det = np.where(det, under_n < release, over_n >= consecutive)
            detected[k] = det
            count[k] = np.where(det, under_n, over_n)
        self._detected, self._over_count, self._under_count = det, over_n, under_n
        return detected, count


def model_error_threshold(noise: npt.NDArray[np.float64], uncertainty: ModelUncertainty,
                          stiffness: npt.NDArray[np.float64], gravity: npt.NDArray[np.float64],
                          friction: npt.NDArray[np.float64],
                          out: npt.NDArray[np.float64] | None = None,
                          scratch: npt.NDArray[np.float64] | None = None,
                          inertia: npt.NDArray[np.float64] | None = None
                          ) -> npt.NDArray[np.float64]:
    """``r_th = noise + f_K|Kq| + f_G|G| + f_F|Q_f| + f_M|m|`` (…, n), N·m², from the model's
    terms at this cycle's state (…, n), the inertia response ``m`` (:class:`InertiaResponse`;
    None: no inertia term) and the noise floor (n,) or (…, n); into ``out`` if given, with
    ``scratch`` (same shape) as the one temporary (a per-cycle caller allocates nothing)."""
    shape = np.broadcast_shapes(stiffness.shape, np.shape(noise))
    out = np.empty(shape) if out is None else out
    tmp = np.empty(shape) if scratch is None else scratch
    np.abs(stiffness, out=out)
    out *= uncertainty.stiffness
    terms = [(gravity, uncertainty.gravity), (friction, uncertainty.friction)]
    if inertia is not None and uncertainty.inertia:
        terms.append((inertia, uncertainty.inertia))
    for term, fraction in terms:
        np.abs(term, out=tmp)
        tmp *= fraction
        out += tmp
    out += noise
    return out


def filter_sections(x: npt.NDArray[np.float64], stages: npt.NDArray[np.float64],
                    a: float, tmp: npt.NDArray[np.float64],
                    zero_where: npt.NDArray[np.bool_] | None = None
                    ) -> npt.NDArray[np.float64]:
    """The GMO's residual filter in place: ``x`` through the first-order sections ``stages``
    (order, rows, n), ``y += a (x − y)`` each (rows in ``zero_where``, (rows, 1), restart at
    0); returns the last section (``x`` itself with no section). ``tmp``: (rows, n) scratch."""
    for stage in stages:
        np.subtract(x, stage, out=tmp)
        tmp *= a
        stage += tmp
        if zero_where is not None:
            np.copyto(stage, 0.0, where=zero_where)
        x = stage
    return x


class ResidualLag:
    """The momentum observer's response to a generalized force, applied to a bound.

    The observer's residual follows an error ``e`` of the generalized forces (N·m²) through
    ``H``: the first-order lag ``ṙ = K_o(e − r)`` (discretized as the observer does, the
    trapezoidal rule) and its residual filter sections. ``H``'s impulse response is
    nonnegative with unit DC gain, so for any error with ``|e| ≤ b`` per coordinate
    ``|H{e}| ≤ H{|e|} ≤ H{b}``: a bound on the model's terms passed through ``H`` bounds the
    residual they leave, also when the terms change faster than the observer (a move that
    stops: the terms fall at once, the residual only with ``1/K_o`` and the filter). Apply it
    to each nonnegative term (``|Kq|``, ``|G|``, ``|Q_f|``); ``H`` is linear, so the
    threshold's fractions may be applied after it. The first update starts every row at its
    input. Preallocated: :meth:`update` allocates nothing.
    """

    def __init__(self, gain: npt.NDArray[np.float64], dt: float, rows: int,
                 filter_order: int = 0, filter_a: float = 1.0) -> None:
        n = int(np.shape(gain)[-1])
        self.kdt = np.array(gain, dtype=float) * float(dt)
        self.filter_a = float(filter_a)
        self._y = np.zeros((rows, n))
        self._stages = np.zeros((filter_order, rows, n))
        self._prev = np.zeros((rows, n))
        self._tmp = np.zeros((rows, n))
        self._started = False
        #: the lagged bound (rows, n), N·m²
        self.out = self._stages[-1] if filter_order else self._y

    def reset(self) -> None:
        self._started = False

    def update(self, x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """One cycle's nonnegative term (rows, n); returns :attr:`out`."""
        if not self._started:
            for a in (self._y, *self._stages, self._prev):
                np.copyto(a, x)
            self._started = True
            return self.out
        tmp, y = self._tmp, self._y
        np.add(x, self._prev, out=tmp)  # y += K dt (½(x_k + x_{k−1}) − y)
        tmp *= 0.5
        tmp -= y
        tmp *= self.kdt
        y += tmp
        filter_sections(y, self._stages, self.filter_a, tmp)
        np.copyto(self._prev, x)
        return self.out


class InertiaResponse:
    """The residual a momentum observer shows when its inertia is off by 100 %, per row.

    A model whose mass matrix is ``M`` where the robot's is ``(1 + f) M`` has ``p`` and the
    ``Cᵀq̇`` in ``β`` off by ``f p`` and ``f Cᵀq̇`` (both are linear in ``M``). Through the
    observer's own recursion (:mod:`crguard.estimators.gmo`, the plain window) that error
    leaves ``−f·m`` in the residual (the model's momentum falls short of the robot's), with

        m_k = m_{k−1} + K_o [(p_k − p_{k−1}) − dt (½(c_k + c_{k−1}) + m_{k−1})],  c = Cᵀq̇

    i.e. ``ṁ = K_o((Mq̈ + Cq̇) − m)``: the lagged ``Mq̈ + Cq̇`` of the moving robot (N·m²).
    ``m`` goes through the same residual filter sections as the observer's report. Exact for a
    uniform scale of ``M``; for other inertia errors ``f |m|`` is the first-order estimate the
    threshold uses (docs/model.md §11). Rows that did not start this cycle hold zero.
    Preallocated: :meth:`update` allocates nothing.
    """

    def __init__(self, gain: npt.NDArray[np.float64], dt: float, rows: int,
                 filter_order: int = 0, filter_a: float = 1.0) -> None:
        n = int(np.shape(gain)[-1])
        self.gain = np.array(gain, dtype=float)
        self.dt = float(dt)
        self.filter_a = float(filter_a)
        self.m: npt.NDArray[np.float64] = np.zeros((rows, n))
        self._stages = np.zeros((filter_order, rows, n))
        self._p_prev = np.zeros((rows, n))
        self._c_prev = np.zeros((rows, n))
        self._tmp = np.zeros((rows, n))
        self._not_started = np.zeros((rows, 1), dtype=bool)
        #: the reported response (rows, n), N·m² (the last filter section, or ``m``)
        self.response = self._stages[-1] if filter_order else self.m

    def reset(self) -> None:
        for a in (self.m, self._stages, self._p_prev, self._c_prev):
            a[...] = 0.0

    def update(self, momentum: npt.NDArray[np.float64],
               coriolis_t_qdot: npt.NDArray[np.float64] | None,
               started: npt.NDArray[np.bool_]) -> npt.NDArray[np.float64]:
        """One cycle: this cycle's ``p`` and ``Cᵀq̇`` (rows, n) and which rows the observer
        counted as started (rows,); returns :attr:`response`."""
        tmp, m = self._tmp, self.m
        ns = self._not_started
        np.logical_not(started[:, None], out=ns)
        np.subtract(momentum, self._p_prev, out=tmp)  # p_k − p_{k−1}
        if coriolis_t_qdot is not None:
            self._c_prev += coriolis_t_qdot
            self._c_prev *= 0.5
            self._c_prev += m
        else:
            np.copyto(self._c_prev, m)
        self._c_prev *= self.dt
        tmp -= self._c_prev
        tmp *= self.gain
        m += tmp
        np.copyto(m, 0.0, where=ns)
        filter_sections(m, self._stages, self.filter_a, tmp, ns)
        np.copyto(self._p_prev, momentum)
        if coriolis_t_qdot is not None:
            np.copyto(self._c_prev, coriolis_t_qdot)
        else:
            self._c_prev[...] = 0.0
        return self.response
