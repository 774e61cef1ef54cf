"""The loop's estimation stage for a coupled two-segment chain: what the service builds, and
what the offline detection study builds with more rows.

- :class:`SensorVelocity`: the momentum observer's ``q̇`` from the Kalman filter on the raw
  sensor readings (string lengths m, capstan angles rad), reusing the observer's model terms
  for the filter's prediction;
- :func:`chain_sensing_matrix`: the chain state estimator's measurement matrix, rows
  ``[strings of the parent; strings of the child; capstans of the parent; of the child]``;
- :func:`build_chain_estimator`: one estimator on the chain ``[q_parent; q_child]`` (4
  capstans), with its velocity source as configured, over ``batch`` rows (1 in the service);
- :class:`EstimatorGroup`: one estimator instance in the loop and the segment rows it watches,
  with the preallocated row selections (:class:`Selection`) that feed it every cycle.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from crguard.drivers.robot_io import RobotIO
from crguard.estimators.base import Estimator
from crguard.estimators.capabilities import (
    ReadsSkin,
    ReportsResidualForce,
    velocity_constructor,
)
from crguard.estimators.state_estimation import KalmanStateEstimator
from crguard.estimators.velocity import VelocitySource
from crguard.segments.chain import ChainParams, ChainRows
from crguard.segments.sensing import ShapeSensor
from crguard.supervisor.config import EstimatorSettings

FloatArray = npt.NDArray[np.float64]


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
    with_velocity = velocity_constructor(cls)
    if est.state_estimator is not None and source == "kalman" and with_velocity is not None:
        kf = KalmanStateEstimator(params, est.state_estimator,  # type: ignore[arg-type]
                                  sensing_matrix=sensing_t, n_strings=n_strings,
                                  batch=batch if batch > 1 else None)
        velocity = SensorVelocity(kf, z, list(range(batch)), batch)
        instance = with_velocity(params, config, segment_names=labels, velocity=velocity,
                                 **rows, **extra)
    else:
        if est.state_estimator is not None and source == "given":
            standalone = KalmanStateEstimator(params, est.state_estimator,  # type: ignore[arg-type]
                                              sensing_matrix=sensing_t, n_strings=n_strings,
                                              batch=batch if batch > 1 else None)
        instance = cls(params, config, segment_names=labels,  # type: ignore[arg-type]
                       **rows, **extra)
    return instance, velocity, standalone


class Selection:
    """Entries ``idx`` of a flat source tensor gathered into ``out``, every cycle: on the CPU
    one ``np.take`` on numpy views of both (a torch ``index_select`` costs several times as
    much on arrays this small), elsewhere ``index_select``."""

    def __init__(self, source: torch.Tensor, idx: torch.Tensor, out: torch.Tensor) -> None:
        self.idx, self.out = idx, out
        cpu = source.device.type == "cpu" and out.is_contiguous()
        self._np = (source.view(-1).numpy(), idx.numpy(), out.view(-1).numpy()) if cpu else None
        self._ptrs = (source.data_ptr(), out.data_ptr())

    def take(self, source: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """``out`` (default: the one built with) ← ``source.view(-1)[idx]``; the numpy path
        for the source and output it was built on."""
        out = self.out if out is None else out
        if self._np is not None and (source.data_ptr(), out.data_ptr()) == self._ptrs:
            src, idx, dst = self._np
            np.take(src, idx, out=dst)
        else:
            torch.index_select(source.view(-1), 0, self.idx, out=out.view(-1))
        return out


class EstimatorGroup:
    """One estimator instance and the segment rows it watches: a stack of segments, or the
    coupled chain of a two-segment robot (`chain`: one estimator row over both segments)."""

    def __init__(self, name: str, estimator: Estimator, rows: list[int], n_segments: int,
                 velocity: SensorVelocity | None,
                 standalone: KalmanStateEstimator | None,
                 chain: ChainRows | None = None, n_strings: int = 4) -> None:
        self.name = name
        self.estimator = estimator
        #: the estimator's declared extras (crguard.estimators.capabilities); None: absent
        self.skin_reader = estimator if isinstance(estimator, ReadsSkin) else None
        self.residual_reporter = (estimator if isinstance(estimator, ReportsResidualForce)
                                  else None)
        self.rows = rows
        self._all_rows = len(rows) == n_segments
        self.velocity = velocity
        self.standalone = standalone
        self.chain = chain
        self._ns = n_strings
        # (source tensor) → (flat index, output buffer): built at the first (warm-up) cycle,
        # then every cycle selects into the same buffer (no allocation on the loop's path)
        self._selections: dict[tuple[int, tuple[int, ...]], Selection] = {}
        self._reading_idx: Selection | None = None
        #: an estimator that reads the skin: the contact flags and forces (N) of each row's
        #: disks (rows, D), handed to it every cycle
        self.skin_contact: npt.NDArray[np.bool_] | None = None
        self.skin_force: FloatArray | None = None

    def read_skin(self, io: RobotIO) -> None:
        """The robot I/O's newest skin state of this group's rows → its estimator."""
        contact, force = self.skin_contact, self.skin_force
        reader = self.skin_reader
        if contact is None or force is None or reader is None:
            return
        for j, i in enumerate(self.rows):
            io.read_skin(i, contact[j], force[j])
        reader.set_skin(contact, force)

    def take(self, x: torch.Tensor) -> torch.Tensor:
        """Per-segment rows (P, w) → this estimator's input rows: ``x`` itself when the group
        watches every segment, else the rows (a chain: (1, 2w), parent's first) in a buffer of
        this group's, rewritten each call. ``x`` is one of the loop's preallocated tensors."""
        if self._all_rows and self.chain is None:
            return x
        key = (x.data_ptr(), tuple(x.shape))
        sel = self._selections.get(key)
        if sel is None:
            w = x.shape[1]
            rows = self.chain.rows if self.chain is not None else self.rows
            idx = torch.cat([torch.arange(r * w, (r + 1) * w) for r in rows]).to(x.device)
            shape = (1, len(rows) * w) if self.chain is not None else (len(rows), w)
            sel = self._selections[key] = Selection(x, idx, torch.empty(
                shape, dtype=x.dtype, device=x.device))
        return sel.take(x)

    def take_readings(self, z: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """A chain's sensor readings: per segment (2, w) → the chain state estimator's
        measurement row [strings of both segments; capstan angles of both], into ``out``."""
        if self.chain is None:
            raise TypeError("take_readings maps a coupled chain's readings; use take")
        if self._reading_idx is None:
            p, c = self.chain.rows
            ns, w = self._ns, z.shape[1]
            parts = [(p, 0, ns), (c, 0, ns), (p, ns, w), (c, ns, w)]
            idx = torch.cat([torch.arange(r * w + a, r * w + b) for r, a, b in parts])
            self._reading_idx = Selection(z, idx.to(z.device), out)
        return self._reading_idx.take(z, out)

    def per_row(self, y: FloatArray, out: FloatArray) -> FloatArray:
        """This estimator's output rows → one row per watched segment (in `rows` order),
        written into the caller's buffer ``out`` (2, w) for a chain."""
        if self.chain is None:
            return y
        w = y.shape[1] // 2
        p, c = self.chain.rows
        out[p], out[c] = y[0, :w], y[0, w:]
        return out
