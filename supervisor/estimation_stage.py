"""The loop's estimation stage: velocity, the contact estimators, their model terms.

Built once from the service config: one estimator instance per estimator name, batched over
the segments (rows) that use it, or one observer on the coupled chain ``[q_parent; q_child]``
(``estimators.coupling: coupled``, docs/model.md §12), or per-segment observers with the
coupling terms (``per_segment``, segments/coupling.py); a GMO whose ``velocity.source`` is
``kalman`` gets the loop's Kalman filter on the raw readings. Per cycle `EstimationStage.step`
writes q̇ (backward difference or the state estimator's) and every row's residual (N·m² per
modal coordinate) and validity into preallocated buffers; an estimator that raises marks only
its own rows faulty (`estimator_error`), never the loop. `model_terms_to_contact` hands the
contact stage the estimators' model terms (Kq, G, Q_f, inertia) for thresholds that follow
the state and the fit's model-error weighting.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from crguard.drivers.robot_io import RobotIO, SegmentChannels
from crguard.estimators.base import Estimator
from crguard.estimators.capabilities import (
    LagsResidual,
    ProvidesModelTerms,
    ReadsSkin,
    ReportsInertiaResponse,
    velocity_constructor,
)
from crguard.estimators.registry import resolve_estimator
from crguard.estimators.state_estimation import KalmanStateEstimator
from crguard.segments import SegmentParams
from crguard.segments.chain import ChainRows
from crguard.segments.coupling import SegmentCoupling
from crguard.segments.robot import Robot
from crguard.supervisor.config import ServiceConfig
from crguard.supervisor.contact import ContactStage
from crguard.supervisor.errors import ServiceError
from crguard.supervisor.estimation import (
    EstimatorGroup,
    SensorVelocity,
    build_chain_estimator,
    chain_sensing_matrix,
    velocity_source,
)
from crguard.supervisor.loop import LoopCounters

FloatArray = npt.NDArray[np.float64]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopState:
    """The loop's state buffers (per segment row), owned by the service: the sensed ``q`` and
    its previous cycle's, q̇, the capstan torques (N·m), torch views of the same memory, and
    the loop's period (s)."""

    q: FloatArray
    q_prev: FloatArray
    qd: FloatArray
    tau: FloatArray
    q_t: torch.Tensor
    tau_t: torch.Tensor
    period: float


class EstimationStage:
    """The estimator groups and their output buffers (see the module docstring)."""

    def __init__(self, robot: Robot, config: ServiceConfig, channels: Sequence[SegmentChannels],
                 params: SegmentParams, state: LoopState, io: RobotIO, counters: LoopCounters,
                 estimator_classes: Mapping[str, type[Estimator]]) -> None:
        self.config = config
        self.names: tuple[str, ...] = tuple(c.name for c in channels)
        self.channels = tuple(channels)
        self.params = params
        self.state = state
        self.io = io
        self.counters = counters
        names = list(self.names)
        self.n_coords = state.q.shape[1]
        p, n = len(names), self.n_coords
        #: the readings, one row per segment: [string lengths (m) …, capstan angles (rad)]
        self.z: FloatArray = np.zeros((p, self.channels[0].n_readings))
        self.z_t = torch.from_numpy(self.z)
        # Estimators: one instance per estimator name, batched over its segments; a GMO with
        # velocity.source kalman gets the state estimator on the raw sensor readings.
        groups: dict[str, list[int]] = {}
        for i, name in enumerate(names):
            groups.setdefault(config.segments[name].estimator, []).append(i)
        observer_params = self._wire_coupling(robot, names, groups)
        self.groups: list[EstimatorGroup] = []
        if self.chain_rows is not None:
            self.groups.append(self._chain_group(robot, estimator_classes))
            groups = {}
        for est_name, rows in groups.items():
            cls = estimator_classes.get(est_name) or resolve_estimator(est_name)
            self.groups.append(self._segment_group(robot, cls, est_name, rows, observer_params))
        self.residual: FloatArray = np.zeros((p, n))
        self.residual_valid = np.zeros(p, dtype=bool)
        self._rows_force: FloatArray = np.zeros((p, n))  # a chain's outputs, per segment
        self._rows_qd: FloatArray = np.zeros((p, n))
        self._bind_model_terms(p, n)
        self.estimator_error: list[str | None] = [None] * p
        # the child's contact force as its observer residual sees it, for the per-segment
        # coupling (rows of skin-fusing estimators; NaN: the contact stage's own fit)
        self.observed_force: FloatArray = np.full((p, 3), math.nan)

    def _wire_coupling(self, robot: Robot, names: list[str], groups: dict[str, list[int]]
                       ) -> SegmentParams:
        """Two-segment robots: one observer on the coupled chain (default), or per-segment
        observers with the coupling terms (segments/coupling.py). The observers' params."""
        cp = robot.config.coupling
        est = self.config.estimators
        self.coupling: SegmentCoupling | None = None
        self.chain_rows: ChainRows | None = None
        two_segment = cp is not None and cp.parent in names and cp.child in names
        try:
            if two_segment and est.coupling == "per_segment":
                self.coupling = SegmentCoupling(robot, names)
                return robot.observer_params(names)
            if two_segment and est.coupling == "coupled":
                if len(names) != 2 or len(groups) != 1:
                    raise ValueError("the coupled chain is watched by one estimator: give both "
                                     "segments the same `estimator`")
                assert cp is not None
                self.chain_rows = ChainRows(robot.chain(), names.index(cp.parent),
                                            names.index(cp.child))
        except ValueError as exc:
            raise ServiceError(f"estimators.coupling: {exc}; or set estimators.coupling: "
                               "independent") from exc
        return self.params

    def _bind_model_terms(self, p: int, n: int) -> None:
        """The buffers and sources of the estimators' model terms per segment row, for
        thresholds that follow the state and the contact fit's model-error weighting."""
        self._terms_k: FloatArray = np.zeros((p, n))
        self._terms_g: FloatArray = np.zeros((p, n))
        self._terms_f: FloatArray = np.zeros((p, n))
        self._terms_m: FloatArray = np.zeros((p, n))  # inertia response (rows without: 0)
        # signed lagged Kq and G per row, for a contact fit weighted by the model error's
        # covariance (estimators.wrench.weighting: model_error)
        self._dirs_k: FloatArray = np.zeros((p, n))
        self._dirs_g: FloatArray = np.zeros((p, n))
        #: (group, its estimator's model_terms, its segment rows, the lags of |Kq|, |G|, |Q_f|
        #: where the estimator reports its residual's lag): bound once, read per cycle
        #: and a scratch buffer in the estimator's own layout for the magnitudes, and the lags
        #: of the signed Kq and G (the directions of weighting: model_error)
        self._terms_sources = [
            (g, g.estimator.model_terms, np.array(g.rows, dtype=np.int64),
             [g.estimator.residual_lag() for _ in range(3)]
             if isinstance(g.estimator, LagsResidual) else None,
             np.zeros((g.estimator.n_segments, g.estimator.n_coords)),
             [g.estimator.residual_lag() for _ in range(2)]
             if isinstance(g.estimator, LagsResidual) else None)
            for g in self.groups if isinstance(g.estimator, ProvidesModelTerms)]
        #: the estimators asked for their inertia response (thresholds.model_uncertainty.inertia)
        self._inertia_sources: list[tuple[EstimatorGroup, ReportsInertiaResponse, Any]] = []
        if self.config.estimators.thresholds.model_uncertainty.inertia:
            for g in self.groups:
                if isinstance(g.estimator, ReportsInertiaResponse):
                    g.estimator.track_inertia()
                    self._inertia_sources.append(
                        (g, g.estimator, np.array(g.rows, dtype=np.int64)))

    def _segment_group(self, robot: Robot, cls: type[Estimator], est_name: str, rows: list[int],
                       observer_params: SegmentParams) -> EstimatorGroup:
        """The estimator ``est_name`` batched over the segment ``rows``, with the loop's Kalman
        filter on the raw sensors as its velocity source where its config asks for one."""
        names = list(self.names)
        est = self.config.estimators
        seg_names = [names[i] for i in rows]
        if self.coupling is not None and not cls.accepts_known_force:
            raise ServiceError(
                f"estimator {est_name!r} does not take the two-segment coupling forces "
                "(accepts_known_force); use gmo, jfd or skin_fusion for these segments, or "
                "set estimators.coupling: independent")
        params = observer_params.select(torch.tensor(rows))
        config = self.config.estimator_config(est_name)  # at the loop's period
        sensing = torch.from_numpy(
            np.stack([robot.segments[s].sensor.matrix for s in seg_names])
        )
        velocity: SensorVelocity | None = None
        standalone: KalmanStateEstimator | None = None
        source = velocity_source(config)
        # the loop's Kalman filter on the raw sensors, for an estimator that takes a
        # velocity source (one that does not builds its own from its config)
        with_velocity = velocity_constructor(cls)
        if (est.state_estimator is not None and source == "kalman"
                and with_velocity is not None):
            kf = KalmanStateEstimator(params, est.state_estimator, sensing_matrix=sensing)
            velocity = SensorVelocity(kf, self.z_t, rows, len(names))
            instance = with_velocity(params, config, segment_names=seg_names,
                                     velocity=velocity)
        else:
            if est.state_estimator is not None and source == "given":
                standalone = KalmanStateEstimator(params, est.state_estimator,
                                                  sensing_matrix=sensing)
            instance = cls(params, config, segment_names=seg_names)
        group = EstimatorGroup(est_name, instance, rows, len(names), velocity, standalone)
        if issubclass(cls, ReadsSkin):
            self._wire_skin(group, est_name)
        return group

    def _wire_skin(self, group: EstimatorGroup, est_name: str) -> None:
        """Map the skin sample's disks to the rows of an estimator that reads the skin."""
        missing = [self.names[i] for i in group.rows if not self.io.has_skin(i)]
        if missing:
            raise ServiceError(
                f"estimator {est_name!r} reads the sensory skin: configure sensors.skin and "
                f"segments.<name>.skin_disks for {missing} (or use gmo or jfd there)")
        shape = (len(group.rows), self.channels[group.rows[0]].n_disks)
        group.skin_contact = np.zeros(shape, dtype=bool)
        group.skin_force = np.zeros(shape)

    def _chain_group(self, robot: Robot,
                     estimator_classes: Mapping[str, type[Estimator]]) -> EstimatorGroup:
        """The one estimator on the coupled chain ``[q_parent; q_child]`` (4 capstans), its
        state estimator measuring both segments' strings and capstan angles."""
        chain = self.chain_rows
        assert chain is not None
        est = self.config.estimators
        names = list(self.names)
        est_name = self.config.segments[names[0]].estimator
        cls = estimator_classes.get(est_name) or resolve_estimator(est_name)
        if issubclass(cls, ReadsSkin):
            raise ServiceError(
                f"estimator {est_name!r} fuses the skin per segment and does not run on the "
                "coupled chain: set estimators.coupling: per_segment")
        config = self.config.estimator_config(est_name)  # at the loop's period
        p, c = chain.rows
        sp, sc = (robot.segments[names[i]].sensor for i in (p, c))
        ns = sp.n_strings
        try:
            z = chain_sensing_matrix(sp, sc, self.n_coords)
        except ValueError as exc:
            raise ServiceError(str(exc)) from exc
        self.z_chain_t = torch.zeros(1, z.shape[0], dtype=torch.float64)
        instance, velocity, standalone = build_chain_estimator(
            cls, chain.chain, est, config, "+".join(names), z, 2 * ns, self.z_chain_t)
        return EstimatorGroup(est_name, instance, [0, 1], 2, velocity, standalone, chain, ns)

    def step(self, t: float) -> None:
        """q̇ (state estimator or backward difference) and every estimator once, on the rows
        (segments) it watches. An exception is a fault of those segments, never of the loop."""
        st = self.state
        np.subtract(st.q, st.q_prev, out=st.qd)
        np.divide(st.qd, st.period, out=st.qd)  # replaced below where a state estimator gives q̇
        st.q_prev[:] = st.q
        errors = self.estimator_error
        for i in range(len(errors)):
            errors[i] = None
        known_all = None
        if self.coupling is not None:
            self.coupling.compute(st.tau)
            known_all = self.coupling.known_t
        for g in self.groups:
            try:
                q, tau, z = g.take(st.q_t), g.take(st.tau_t), self.readings(g)
                known = None if known_all is None else g.take(known_all)
                qd_given = None
                if g.standalone is not None:
                    qd_given = g.standalone.step(z, tau).qd
                if g.skin_contact is not None:
                    g.read_skin(self.io)
                result = g.estimator.step(t, q, tau, qd_given, known)
                if g.velocity is not None and g.velocity.last_qd is not None:
                    qd_given = g.velocity.last_qd
                force = g.per_row(result.force.numpy(), self._rows_force)
                valid = result.valid.numpy()
                qd = (g.per_row(qd_given.numpy(), self._rows_qd) if qd_given is not None
                      else None)
                if g.skin_contact is not None and g.residual_reporter is not None:
                    observed = g.residual_reporter.residual_force_local
                    for j, i in enumerate(g.rows):
                        self.observed_force[i] = observed[j]
                for j, i in enumerate(g.rows):
                    self.residual[i] = force[j]
                    self.residual_valid[i] = bool(valid[0 if g.chain is not None else j])
                    if qd is not None:
                        st.qd[i] = qd[j]
            except Exception as exc:
                self.counters.estimator_exceptions += 1
                message = f"{g.name}: {type(exc).__name__}: {exc}"
                if self.counters.estimator_exceptions % 1000 == 1:
                    log.exception("estimator %s raised (%d so far)", g.name,
                                  self.counters.estimator_exceptions)
                for i in g.rows:
                    errors[i] = message
                    self.residual[i] = math.nan
                    self.residual_valid[i] = False

    def model_terms_to_contact(self, contact: ContactStage) -> None:
        """The estimators' model terms (Kq, G, Q_f) per segment row → the contact stage's
        thresholds (`thresholds.model_uncertainty`); rows without them keep the floor. Their
        magnitudes go through the estimator's own residual lag where it reports one (the
        residual follows a model error with that lag, so its bound must too)."""
        k, g_, f = self._terms_k, self._terms_g, self._terms_f
        directions = contact.uses_model_directions
        for grp, get, rows, lags, scratch, signed_lags in self._terms_sources:
            terms = get()
            if terms is None:
                continue
            parts: tuple[FloatArray, ...] = (terms.stiffness.numpy(), terms.gravity.numpy(),
                                             terms.friction.generalized.numpy())
            if directions:  # signed, through the same lag (linear): δ·H{Kq}, δ_G·H{G}
                signed = parts[:2] if signed_lags is None else tuple(
                    lag.update(y) for lag, y in zip(signed_lags, parts[:2], strict=True))
                for y, out in zip(signed, (self._dirs_k, self._dirs_g), strict=True):
                    if grp.chain is not None:
                        grp.per_row(y, out)
                    else:
                        out[rows] = y
            if lags is not None:  # the bounds as the residual follows them
                parts = tuple(lag.update(np.abs(y, out=scratch))
                              for lag, y in zip(lags, parts, strict=True))
            for y, out in zip(parts, (k, g_, f), strict=True):
                if grp.chain is not None:
                    grp.per_row(y, out)
                else:
                    out[rows] = y
        inertia = None
        if self._inertia_sources:
            inertia = self._terms_m
            for grp, est, rows in self._inertia_sources:
                m = est.inertia_response()
                if m is None:
                    continue
                if grp.chain is not None:
                    grp.per_row(m, inertia)
                else:
                    inertia[rows] = m
        contact.set_model_terms(k, g_, f, inertia)
        if directions:
            contact.set_model_directions(self._dirs_k, self._dirs_g)

    def readings(self, g: EstimatorGroup) -> torch.Tensor:
        """The group's sensor readings (a chain's in its own buffer, which its state
        estimator holds)."""
        if g.chain is None:
            return g.take(self.z_t)
        return g.take_readings(self.z_t, self.z_chain_t)

    # -- geometry and the snapshot -----------------------------------------------------------
