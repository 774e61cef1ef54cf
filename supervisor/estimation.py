"""The loop's estimation stage for a coupled two-segment chain: what the service builds, and
what the offline detection study builds with more rows.

- :class:`SensorVelocity`: the momentum observer's ``q̇`` from the Kalman filter on the raw
  sensor readings (string lengths m, capstan angles rad), reusing the observer's model terms
  for the filter's prediction;
- :func:`chain_sensing_matrix`: the chain state estimator's measurement matrix, rows
  ``[strings of the parent; strings of the child; capstans of the parent; of the child]``;
- :func:`build_chain_estimator`: one estimator on the chain ``[q_parent; q_child]`` (4
  capstans), with its velocity source as configured, over ``batch`` rows (1 in the service).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from crguard.estimators.base import Estimator
from crguard.estimators.state_estimation import KalmanStateEstimator
from crguard.estimators.velocity import VelocitySource
from crguard.segments.chain import ChainParams
from crguard.segments.sensing import ShapeSensor
from crguard.supervisor.config import EstimatorSettings


class SensorVelocity(VelocitySource):
    """The momentum observer's q̇: the Kalman filter fed with the raw sensor readings
    (string lengths, capstan angles), reusing the observer's model terms for its prediction."""

    def __init__(self, kf: KalmanStateEstimator, z: torch.Tensor, rows: list[int],
                 n_segments: int) -> None:
        self.kf = kf
        self._z = z
        self._rows = rows
        self._idx = None if len(rows) == n_segments else torch.tensor(rows)
        # a subset's readings and the ready mask, selected into buffers built once
        self._z_rows = None if self._idx is None else z[self._idx].clone()
        self._terms = torch.zeros(len(rows), dtype=torch.bool)
        self._ready = torch.zeros(len(rows), dtype=torch.bool)
        self.last_qd: torch.Tensor | None = None

    def restart(self, mask: torch.Tensor) -> None:
        self.kf.restart(mask)
        self._terms[mask] = False

    def estimate(self, q: torch.Tensor, tau: torch.Tensor, qd_given: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        z = self._z
        if self._idx is not None and self._z_rows is not None:
            z = torch.index_select(self._z, 0, self._idx, out=self._z_rows)
        est = self.kf.update(z, tau)
        self.last_qd = est.qd
        torch.logical_not(est.fault, out=self._ready)
        self._ready &= self._terms
        return est.q, est.qd, self._ready

    def observe_terms(self, mass: torch.Tensor, beta: torch.Tensor) -> None:
        self.kf.observe_terms(mass, beta)
        self._terms[:] = True


def velocity_source(config: Any) -> str | None:
    """``velocity.source`` of an estimator config (a model or a plugin's mapping), if any."""
    velocity = (config.get("velocity") if isinstance(config, Mapping)
                else getattr(config, "velocity", None))
    if isinstance(velocity, Mapping):
        return velocity.get("source")
    return getattr(velocity, "source", None)


def chain_sensing_matrix(parent: ShapeSensor, child: ShapeSensor, n: int) -> np.ndarray:
    """The chain's measurement matrix (m, 2n) from both segments' sensing matrices: string
    rows of the parent, then of the child, then the capstan rows of each (n coordinates per
    segment). Both segments need the same number of string encoders."""
    ns = parent.n_strings
    if child.n_strings != ns:
        raise ValueError("the coupled chain needs both segments with the same encoders")
    z = np.zeros((parent.matrix.shape[0] + child.matrix.shape[0], 2 * n))
    z[:ns, :n], z[ns:2 * ns, n:] = parent.matrix[:ns], child.matrix[:ns]
    z[2 * ns:2 * ns + 2, :n], z[2 * ns + 2:, n:] = parent.matrix[ns:], child.matrix[ns:]
    return z


def build_chain_estimator(cls: type[Estimator], params: ChainParams, est: EstimatorSettings,
                          config: Any, label: str, sensing: np.ndarray, n_strings: int,
                          z: torch.Tensor, batch: int = 1
                          ) -> tuple[Estimator, SensorVelocity | None,
                                     KalmanStateEstimator | None]:
    """The estimator on the chain with its velocity source, over ``batch`` rows.

    ``z`` (batch, m) is the buffer the caller writes each cycle's readings into (the layout
    of :func:`chain_sensing_matrix`); ``n_strings`` counts both segments' strings. With
    ``velocity.source: kalman`` the observer's velocity is the Kalman filter on ``z``; with
    ``given`` a stand-alone filter is returned for the caller to step. An estimator that
    provides geometry is built with it (its model call then gives the disk Jacobians)."""
    sensing_t = torch.from_numpy(sensing).unsqueeze(0)
    labels = [label] if batch == 1 else [f"{label}[{i}]" for i in range(batch)]
    rows = {} if batch == 1 else {"batch": batch}
    extra: dict[str, Any] = {"geometry": True} if cls.provides_geometry else {}
    source = velocity_source(config)
    velocity: SensorVelocity | None = None
    standalone: KalmanStateEstimator | None = None
    if est.state_estimator is not None and source == "kalman":
        kf = KalmanStateEstimator(params, est.state_estimator,  # type: ignore[arg-type]
                                  sensing_matrix=sensing_t, n_strings=n_strings,
                                  batch=batch if batch > 1 else None)
        velocity = SensorVelocity(kf, z, list(range(batch)), batch)
        instance = cls(params, config, segment_names=labels,  # type: ignore[call-arg, arg-type]
                       velocity=velocity, **rows, **extra)
    else:
        if est.state_estimator is not None and source == "given":
            standalone = KalmanStateEstimator(params, est.state_estimator,  # type: ignore[arg-type]
                                              sensing_matrix=sensing_t, n_strings=n_strings,
                                              batch=batch if batch > 1 else None)
        instance = cls(params, config, segment_names=labels,  # type: ignore[arg-type]
                       **rows, **extra)
    return instance, velocity, standalone
