"""One estimator setting of the service, watching every row of the detection study.

:class:`ChainObserver` builds what the service's loop builds for a coupled two-segment robot's
estimation — the chain estimator with its velocity source (:func:`crguard.supervisor.
estimation.build_chain_estimator`), batched over the study's rows; a :class:`Watcher` adds
one :class:`~crguard.supervisor.contact.ContactStage` and :class:`~crguard.supervisor.policy.
Policy` per row and steps them in the loop's order: estimator (the settle window masks the
residual), disk Jacobians from the estimator's own model call, contact stage, policy levels
and faults. Settings that differ only in what follows the observer (thresholds, the contact
stage, the policy) share one observer: one model call per cycle for all of them.

Two shortcuts keep the suite fast and change no result (both are checked against the plain
calls in tests/supervisor/test_detection.py): a row whose residual stays inside the noise
floor is not handed to its contact stage again once that stage has been cleared (its outputs
stay "no contact", level 0 N; only a pre-contact baseline, ``estimators.wrench.
baseline_lookback_s``, is given the residual); and a policy that is quiet (RUN, counters
settled, no fault) is not stepped on a zero level, which would leave it as it is.

What each row reports is kept in :class:`Outcome` arrays: times s on the loop clock, disks
1…D per segment, forces N in the disk's local frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import torch

from crguard.estimators.capabilities import (
    LagsResidual,
    ProvidesModelTerms,
    ReportsInertiaResponse,
    TakesGravity,
)
from crguard.estimators.registry import resolve_estimator
from crguard.estimators.thresholds import model_error_threshold
from crguard.segments.chain import ChainRows
from crguard.segments.evaluator import Evaluator
from crguard.segments.robot import Robot
from crguard.supervisor.config import LoadedConfig
from crguard.supervisor.contact import ContactStage
from crguard.supervisor.estimation import build_chain_estimator, chain_sensing_matrix
from crguard.supervisor.events import Fault, SegmentState
from crguard.supervisor.policy import Policy, Transition

FloatArray = npt.NDArray[np.float64]

_RUN = int(SegmentState.RUN)
_ONSET = int(Transition.CONTACT_ONSET)
_STOP = int(Transition.STOP)
_COMPLIANCE = int(Transition.COMPLIANCE)
_F_SLACK = int(Fault.TENDON_SLACK)
_F_NON_FINITE = int(Fault.NON_FINITE_STATE)


@dataclass
class Outcome:
    """Per row: the first alarms and what the stages reported at the isolation time."""

    rows: int
    #: loop time of the first CONTACT onset / STOP (s, inf: none), and the segment row of it
    first_contact_t: np.ndarray = field(init=False)
    first_stop_t: np.ndarray = field(init=False)
    stop_faults: np.ndarray = field(init=False)  # fault bits latched with the first STOP
    #: alarms before the row's contact onset (all of a contact-free run): counts
    early_contacts: np.ndarray = field(init=False)
    early_stops: np.ndarray = field(init=False)
    #: first CONTACT / STOP at or after the onset (s)
    late_contact_t: np.ndarray = field(init=False)
    late_stop_t: np.ndarray = field(init=False)
    #: at the isolation time: the segment row (−1: none detected), disk, local force (N)
    iso_row: np.ndarray = field(init=False)
    iso_disk: np.ndarray = field(init=False)
    iso_force: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        b = self.rows
        self.first_contact_t = np.full(b, math.inf)
        self.first_stop_t = np.full(b, math.inf)
        self.stop_faults = np.zeros(b, dtype=np.int64)
        self.early_contacts = np.zeros(b, dtype=np.int64)
        self.early_stops = np.zeros(b, dtype=np.int64)
        self.late_contact_t = np.full(b, math.inf)
        self.late_stop_t = np.full(b, math.inf)
        self.iso_row = np.full(b, -1, dtype=np.int64)
        self.iso_disk = np.zeros(b, dtype=np.int64)
        self.iso_force = np.zeros((b, 2))


class ChainObserver:
    """The service's chain estimator with its velocity source over ``batch`` rows: what every
    setting that differs only after the observer (thresholds, contact stage, policy) shares.

    :meth:`step` leaves this cycle's outputs in attributes that the :class:`Watcher` of each
    such setting reads: ``force`` (B, 2n) N·m², ``valid`` (B,), ``finite`` (B,), the model's
    terms ``stiffness``/``gravity``/``friction`` (B, 2n) N·m² (None: the estimator gives
    none; as the service's loop does, their magnitudes through the observer's own lag where
    it reports one, :class:`~crguard.estimators.thresholds.ResidualLag`), the inertia
    response ``inertia`` (B, 2n) (None: not tracked) and ``slack`` (B,).
    """

    def __init__(self, loaded: LoadedConfig, robot: Robot, batch: int,
                 gravity_base: torch.Tensor, track_inertia: bool = False) -> None:
        cfg = loaded.service
        self.batch = batch
        names = list(cfg.segments)
        self.names = names
        cp = robot.config.coupling
        if cp is None or len(names) != 2 or {cp.parent, cp.child} != set(names):
            raise ValueError("the detection study runs a coupled two-segment robot: the "
                             "service config must watch both segments of the robot's coupling")
        if cfg.estimators.coupling != "coupled":
            raise ValueError("the detection study runs the coupled chain: set "
                             "estimators.coupling: coupled")
        est_names = {cfg.segments[n].estimator for n in names}
        if len(est_names) != 1:
            raise ValueError("the coupled chain is watched by one estimator: give both "
                             "segments the same `estimator`")
        est_name = est_names.pop()
        cls = resolve_estimator(est_name)
        chain = robot.chain()
        self.chain_rows = ChainRows(chain, names.index(cp.parent), names.index(cp.child))
        p, c = self.chain_rows.rows
        sp, sc = robot.segments[names[p]].sensor, robot.segments[names[c]].sensor
        n = robot.segments[names[0]].n_coords
        self.n = n
        sensing = chain_sensing_matrix(sp, sc, n)
        self.z = torch.zeros(batch, sensing.shape[0], dtype=torch.float64)
        config = cfg.estimator_config(est_name)  # at the loop's period
        self.estimator, self.velocity, self.standalone = build_chain_estimator(
            cls, chain, cfg.estimators, config, "+".join(names), sensing,
            sp.n_strings + sc.n_strings, self.z, batch)
        # disk Jacobians for estimators whose model call gives none (the JFD)
        self._kinematics = Evaluator(chain, batch)
        if isinstance(self.estimator, TakesGravity):
            self.estimator.set_gravity(gravity_base)
        self._model_terms = (self.estimator.model_terms
                             if isinstance(self.estimator, ProvidesModelTerms) else None)
        #: the observer's lag applied to |Kq|, |G|, |Q_f| (estimators that report one)
        self._lags = ([self.estimator.residual_lag() for _ in range(3)]
                      if isinstance(self.estimator, LagsResidual) else None)
        #: the same lag applied to the signed Kq and G: the directions of a contact fit
        #: weighted by the model error's covariance (estimators.wrench.weighting)
        self._signed_lags = ([self.estimator.residual_lag() for _ in range(2)]
                             if isinstance(self.estimator, LagsResidual) else None)
        self._abs = np.zeros((batch, 2 * n))
        self._inertia: Callable[[], FloatArray | None] | None = None
        if track_inertia and isinstance(self.estimator, ReportsInertiaResponse):
            self.estimator.track_inertia()
            self._inertia = self.estimator.inertia_response
        pretension = np.array([robot.segments[s].config.tendons.pretension_n for s in names])
        radius = np.array([robot.segments[s].config.tendons.capstan_radius_m for s in names])
        self._slack_torque = np.repeat(2.0 * radius * pretension, 2)  # per capstan, N·m
        self.force: FloatArray = np.zeros((batch, 2 * n))
        self.valid = np.zeros(batch, dtype=bool)
        self.finite = np.ones(batch, dtype=bool)
        self.slack = np.zeros(batch, dtype=bool)
        self.stiffness: FloatArray | None = None
        self.gravity: FloatArray | None = None
        self.friction: FloatArray | None = None
        self.inertia: FloatArray | None = None
        self.stiffness_signed: FloatArray | None = None
        self.gravity_signed: FloatArray | None = None
        self._q = torch.zeros(batch, 2 * n, dtype=torch.float64)
        self._jac: FloatArray | None = None
        self._jac_done = False

    def step(self, t: float, q: torch.Tensor, tau: torch.Tensor) -> None:
        """One loop cycle at loop time ``t`` (s): ``q`` (B, 2n) sensed chain coordinates,
        ``tau`` (B, 4) measured torques; the readings are already in :attr:`z`."""
        qd = None if self.standalone is None else self.standalone.step(self.z, tau).qd
        res = self.estimator.step(t, q, tau, qd)
        self.force = res.force.numpy()
        self.valid = res.valid.numpy()
        self.finite = np.asarray(np.isfinite(self.force).all(-1))
        terms = self._model_terms() if self._model_terms is not None else None
        if terms is not None:
            self.stiffness, self.gravity = terms.stiffness.numpy(), terms.gravity.numpy()
            self.friction = terms.friction.generalized.numpy()
            self.stiffness_signed, self.gravity_signed = self.stiffness, self.gravity
            if self._signed_lags is not None:
                self.stiffness_signed, self.gravity_signed = (
                    lag.update(x) for lag, x in zip(
                        self._signed_lags, (self.stiffness, self.gravity), strict=True))
            if self._lags is not None:  # the bounds as the residual follows them
                self.stiffness, self.gravity, self.friction = (
                    lag.update(np.abs(x, out=self._abs)) for lag, x in zip(
                        self._lags, (self.stiffness, self.gravity, self.friction), strict=True))
        else:
            self.stiffness = self.gravity = self.friction = None
            self.stiffness_signed = self.gravity_signed = None
        self.inertia = self._inertia() if self._inertia is not None else None
        self.slack = (np.abs(tau.numpy()) >= self._slack_torque).any(-1)
        self._q = q
        self._jac, self._jac_done = None, False

    def disk_jacobians(self) -> FloatArray:
        """Body Jacobians (B, D, 6, 2n) at every disk this cycle: from the estimator's own
        model call, or (an estimator without geometry: the JFD) once per cycle at the sensed
        state."""
        if not self._jac_done:
            geo = self.estimator.geometry()
            self._jac = (geo.disk_jacobians.numpy() if geo is not None
                         else self._kinematics.disk_jacobians(self._q).numpy())
            self._jac_done = True
        assert self._jac is not None
        return self._jac


class Watcher:
    """One estimator setting over ``batch`` rows: a :class:`ChainObserver` (its own, or one
    shared with settings that differ only after it) and one contact stage and policy per row."""

    def __init__(self, name: str, loaded: LoadedConfig, robot: Robot, batch: int,
                 gravity_base: torch.Tensor, onset_s: np.ndarray, isolation_s: float,
                 shortcuts: bool = True, observer: ChainObserver | None = None) -> None:
        cfg = loaded.service
        self.name = name
        self.batch = batch
        self._uncertainty = cfg.estimators.thresholds.model_uncertainty
        self.observer = observer or ChainObserver(loaded, robot, batch, gravity_base,
                                                  bool(self._uncertainty.inertia))
        obs = self.observer
        names = obs.names
        self.names = names
        self.period = cfg.loop.period_s
        self.settle_s = cfg.loop.settle_s
        self.chain_rows = obs.chain_rows
        p, c = self.chain_rows.rows
        n = obs.n
        self.n = n
        self.contact = [ContactStage(robot, names, cfg.estimators, cfg.policy.unit,
                                     self.period, None, self.chain_rows) for _ in range(batch)]
        self.policy = [Policy(cfg.policy, names) for _ in range(batch)]
        self.unit = cfg.policy.unit
        #: False: every row's contact stage and policy stepped every cycle (the reference the
        #: shortcuts are tested against)
        self.shortcuts = shortcuts
        self.floor = np.concatenate([self.contact[0].threshold[p], self.contact[0].threshold[c]])
        self._cleared = np.ones(batch, dtype=bool)  # the contact stage holds "no contact"
        self._uses_terms = self.contact[0].uses_model_terms
        self._thr = np.zeros((batch, 2 * n))
        self._thr_tmp = np.zeros((batch, 2 * n))
        self._residual = np.zeros((2, n))
        self._valid2 = np.zeros(2, dtype=bool)
        self.onset_s = onset_s
        self.isolation_s = isolation_s
        self._iso_pending = np.isfinite(onset_s)
        self.outcome = Outcome(batch)

    def step(self, t: float, q: torch.Tensor, tau: torch.Tensor) -> None:
        """One loop cycle of a watcher with its own observer: the observer, then
        :meth:`judge` (a shared observer is stepped once by its owner, then each watcher
        judges)."""
        self.observer.step(t, q, tau)
        self.judge(t)

    def judge(self, t: float) -> None:
        """This setting's contact stages and policies on the observer's outputs of cycle ``t``."""
        obs = self.observer
        force, finite = obs.force, obs.finite
        valid = obs.valid & (t >= self.settle_s)
        thr = self.floor
        k, g, fr, m = obs.stiffness, obs.gravity, obs.friction, obs.inertia
        terms = self._uses_terms and k is not None and g is not None and fr is not None
        if terms:  # the contact stage's threshold follows the model's terms
            assert k is not None and g is not None and fr is not None
            thr = model_error_threshold(self.floor, self._uncertainty, k, g, fr,
                                        out=self._thr, scratch=self._thr_tmp, inertia=m)
        present = valid & (np.abs(force) > thr).any(-1) & finite
        p, c = self.chain_rows.rows
        n = self.n
        out = self.outcome
        iso_now = self._iso_pending & (t >= self.onset_s + self.isolation_s)
        for b in range(self.batch):
            stage = self.contact[b]
            if (present[b] or not self._cleared[b] or not finite[b] or self.unit != "N"
                    or not self.shortcuts):
                if present[b] or not self.shortcuts:
                    jac = obs.disk_jacobians()
                    stage.set_disk_jacobians(jac[b:b + 1])
                if terms:
                    assert k is not None and g is not None and fr is not None
                    rows = (k[b], g[b], fr[b]) + (() if m is None else (m[b],))
                    stage.set_model_terms(*(np.stack([x[:n], x[n:]] if p == 0 else
                                                     [x[n:], x[:n]]) for x in rows))
                    ks, gs = obs.stiffness_signed, obs.gravity_signed
                    if stage.uses_model_directions and ks is not None and gs is not None:
                        stage.set_model_directions(*(np.stack([x[b, :n], x[b, n:]] if p == 0
                                                              else [x[b, n:], x[b, :n]])
                                                     for x in (ks, gs)))
                r = self._residual
                r[p], r[c] = force[b, :n], force[b, n:]
                self._valid2[:] = valid[b]
                stage.update(r, self._valid2)
                self._cleared[b] = not present[b] and finite[b] and self.unit == "N"
                l0, l1 = float(stage.level[0]), float(stage.level[1])
                stop = stage.stop_level
            else:
                l0 = l1 = 0.0
                stop = None
                if stage.uses_baseline:  # its reference and its lead see every cycle
                    r = self._residual
                    r[p], r[c] = force[b, :n], force[b, n:]
                    self._valid2[:] = valid[b]
                    stage.contact_free(r, self._valid2)
            f = (_F_SLACK if obs.slack[b] else 0) | (0 if finite[b] else _F_NON_FINITE)
            pol = self.policy[b]
            if f or l0 or l1 or not self.shortcuts or not _quiet(pol):
                pol.step([l0, l1], [f, f], stop_levels=stop)
                self._record(b, t, pol)
            if iso_now[b]:
                self._iso_pending[b] = False
                det = stage.detected
                if det[p] or det[c]:
                    row = p if det[p] else c
                    out.iso_row[b] = row
                    out.iso_disk[b] = int(stage.disk[row])
                    out.iso_force[b] = stage.force_local[row, :2]

    def _record(self, b: int, t: float, pol: Policy) -> None:
        out = self.outcome
        before = t < self.onset_s[b]
        for code, seg in zip(pol.transitions, pol.segments, strict=True):
            if code == _ONSET:
                out.first_contact_t[b] = min(out.first_contact_t[b], t)
                if before:
                    out.early_contacts[b] += 1
                else:
                    out.late_contact_t[b] = min(out.late_contact_t[b], t)
            elif code in (_STOP, _COMPLIANCE):
                if out.first_stop_t[b] == math.inf:
                    out.first_stop_t[b] = t
                    out.stop_faults[b] = seg.latched_faults
                # a STOP without a CONTACT before it is also the first contact report
                out.first_contact_t[b] = min(out.first_contact_t[b], t)
                if before:
                    out.early_stops[b] += 1
                else:
                    out.late_stop_t[b] = min(out.late_stop_t[b], t)
                    out.late_contact_t[b] = min(out.late_contact_t[b], t)


def _quiet(pol: Policy) -> bool:
    """Whether stepping ``pol`` on a zero level without faults would leave it unchanged."""
    for s in pol.segments:
        if (s.state != _RUN or s.contact or s.low_count or s.high_count or s.active_faults
                or s.release_count != s.release_cycles
                or s.fault_clear_count != s.release_cycles or s.level != 0.0):
            return False
    return pol.overrun_count == 0
