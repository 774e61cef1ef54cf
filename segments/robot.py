"""Robot and segment objects: a config turned into built tensors plus convenient methods.

``load_robot(path)`` validates the YAML, builds every segment's constant tensors once, and
returns a :class:`Robot` whose ``segments["distal"]`` exposes the model as batched methods
(leading batch dimension; a 1-D input is treated as a batch of one and returned as such).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from . import dynamics as dyn
from .chain import ChainParams, chain_params, per_segment_params
from .config import RobotConfig, SegmentConfig, load_robot_config
from .friction import FrictionResult, tendon_friction
from .kinematics import Frames, points_kinematics
from .params import SegmentParams, build_params, stack_params
from .sensing import ShapeSensor

_DTYPES = {"float64": torch.float64, "float32": torch.float32}


def _batch(x: torch.Tensor | np.ndarray | list[float], like: SegmentParams) -> torch.Tensor:
    t = torch.as_tensor(x, dtype=like.stiffness.dtype, device=like.stiffness.device)
    return t.unsqueeze(0) if t.dim() == 1 else t


class Segment:
    """One continuum segment: its config, built parameter tensors and shape sensor."""

    def __init__(self, name: str, cfg: SegmentConfig, params: SegmentParams) -> None:
        self.name = name
        self.config = cfg
        self.params = params
        dtype, device = params.stiffness.dtype, params.stiffness.device
        self.sensor = ShapeSensor(cfg, dtype=dtype, device=device)

    # --- geometry -------------------------------------------------------------------------
    @property
    def n_coords(self) -> int:
        return self.params.n_coords

    @property
    def length(self) -> float:
        return self.config.length_m

    @property
    def disk_positions(self) -> np.ndarray:
        """Disk arc lengths, m (disk 1 nearest the base, end disk last)."""
        return np.array([d.s_m for d in self.config.disks])

    def frames(self, q: torch.Tensor) -> Frames:
        """Backbone frames at the nodes: R (B, K, 3, 3), p (B, K, 3) in the segment base."""
        kin = dyn.kinematics(self.params, _batch(q, self.params))
        return Frames(kin.rotation, kin.position)

    def frames_at(self, q: torch.Tensor, s: torch.Tensor | float) -> Frames:
        qb = _batch(q, self.params)
        sb = self._points(s, qb.shape[0])
        rot, pos, _ = points_kinematics(dyn.kinematics(self.params, qb), self.params.nodes,
                                        self.params.psi_mid, self.params.gauss, sb)
        return Frames(rot, pos)

    def body_jacobian(self, q: torch.Tensor, s: torch.Tensor | float) -> torch.Tensor:
        """Body Jacobian ``J(s)`` (B, C, 6, n) at arc lengths ``s`` (scalar, (C,) or (B, C))."""
        qb = _batch(q, self.params)
        sb = self._points(s, qb.shape[0])
        _, _, jac = points_kinematics(dyn.kinematics(self.params, qb), self.params.nodes,
                                      self.params.psi_mid, self.params.gauss, sb)
        return jac

    def _points(self, s: torch.Tensor | float, batch: int) -> torch.Tensor:
        st = torch.as_tensor(s, dtype=self.params.nodes.dtype, device=self.params.nodes.device)
        if st.dim() == 0:
            st = st.view(1, 1)
        if st.dim() == 1:
            st = st.unsqueeze(0)
        if (st < 0).any() or (st > self.length + 1e-12).any():
            raise ValueError(f"arc length outside [0, {self.length}] m on segment {self.name}")
        return st.expand(batch, -1)

    # --- dynamics -------------------------------------------------------------------------
    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        return dyn.mass_matrix(self.params, _batch(q, self.params))

    def stiffness_matrix(self) -> torch.Tensor:
        return self.params.stiffness[0]

    def gravity(self, q: torch.Tensor, gravity_base: torch.Tensor | None = None) -> torch.Tensor:
        qb = _batch(q, self.params)
        return dyn.gravity_from_kinematics(self.params, dyn.kinematics(self.params, qb),
                                           gravity_base)

    def coriolis_t_qdot(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        return dyn.coriolis_t_qdot(self.params, _batch(q, self.params), _batch(qd, self.params))

    def coriolis_qdot(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        return dyn.coriolis_qdot(self.params, _batch(q, self.params), _batch(qd, self.params))

    def friction(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor) -> FrictionResult:
        qb = _batch(q, self.params)
        return tendon_friction(self.params, dyn.kinematics(self.params, qb),
                               _batch(qd, self.params), _batch(tau, self.params))

    def forward_dynamics(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                         wrenches: dyn.Contacts | None = None,
                         gravity_base: torch.Tensor | None = None) -> torch.Tensor:
        return dyn.forward_dynamics(self.params, _batch(q, self.params),
                                    _batch(qd, self.params), _batch(tau, self.params),
                                    wrenches, gravity_base)

    def energy(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        return dyn.total_energy(self.params, _batch(q, self.params), _batch(qd, self.params))

    # --- sensing --------------------------------------------------------------------------
    def sensor_readings(self, q: torch.Tensor) -> torch.Tensor:
        """Ideal [string lengths (m) …, capstan angles (rad) …] for ``q``."""
        return self.sensor.readings(_batch(q, self.params))

    def shape_from_sensors(self, readings: torch.Tensor) -> torch.Tensor:
        return self.sensor.solve(_batch(readings, self.params))


class Robot:
    """All segments of a robot, built from one validated :class:`RobotConfig`."""

    def __init__(self, cfg: RobotConfig, device: torch.device | str = "cpu",
                 dtype: torch.dtype | None = None) -> None:
        self.config = cfg
        self.dtype = dtype or _DTYPES[cfg.dtype]
        self.device = torch.device(device)
        self.segments: dict[str, Segment] = {}
        for name, seg in cfg.segments.items():
            params = build_params(seg, cfg.gravity_world_m_per_s2, self.dtype, self.device)
            self.segments[name] = Segment(name, seg, params)

    def chain(self) -> ChainParams:
        """The coupled proximal–distal chain of ``config.coupling`` (docs/model.md §12)."""
        return chain_params(self.config, self.dtype, self.device)

    def per_segment(self) -> dict[str, SegmentParams]:
        """The paper's per-segment models: the child lumped into the parent's end disk."""
        return per_segment_params(self.config, self.dtype, self.device)

    def observer_params(self, names: list[str] | None = None) -> SegmentParams:
        """Parameters of the per-segment observers, stacked: as :meth:`stacked_params`, except
        that a coupling parent observed together with its child carries the child lumped into
        its end disk (docs/model.md §12; the coupling forces come from the caller)."""
        names = list(self.segments) if names is None else names
        cp = self.config.coupling
        if cp is None or cp.parent not in names or cp.child not in names:
            return self.stacked_params(names)
        lumped = self.per_segment()
        return stack_params([lumped[n] if n == cp.parent else self.segments[n].params
                             for n in names])

    def stacked_params(self, names: list[str] | None = None) -> SegmentParams:
        """Parameters of several segments stacked for one batched evaluation."""
        names = list(self.segments) if names is None else names
        return stack_params([self.segments[n].params for n in names])


def load_robot(path: str | Path, overrides: list[str] | None = None,
               device: torch.device | str = "cpu", dtype: torch.dtype | None = None) -> Robot:
    """Load, validate and build a robot from a YAML description."""
    return Robot(load_robot_config(path, overrides), device=device, dtype=dtype)
