"""Batched dynamics evaluator: the model terms of several segments in one (compiled) call.

Build phase: stack the segments' parameters, fix the batch size, optionally compile the cycle
function (inductor, whole graph, static shapes) and warm it up. Compiled evaluators run an
AOTInductor package per function by default (``backend="aot"``, see :mod:`.aot`: traced once,
cached on disk, called without dynamo's guards); ``backend="dynamo"`` is ``torch.compile`` with
inductor's C++ wrapper. Run phase: :meth:`Evaluator.cycle` and :meth:`Evaluator.forward_dynamics`
take tensors of the built batch size and allocate nothing on the Python side beyond the call
itself.

On CPU torch spends microseconds per operator call, and the model has a few hundred small
operators per state, so eager evaluation is bound by call overhead; the compiled graph runs the
same arithmetic in a handful of fused loops, an order of magnitude cheaper a cycle
(docs/performance.md, "Model evaluation", has the figures).
``compile=False`` keeps the eager path (tests, one-off scripts, devices without a compiler).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, NamedTuple

import torch

from . import dynamics as dyn
from .aot import LazyCompiled, options_for_batch
from .dynamics import CycleTerms
from .friction import FrictionResult
from .tensorops import mv, tmv

#: inductor options: C++ wrapper; one planned arena instead of an allocation per buffer a call;
#: inline pointwise producers with up to 64 reads into their consumers (the default is 12 on
#: CPU; chosen when the mass matrix was a fused reduction, whose 6×n×n×K products 12 stored as a
#: buffer; since it is one GEMM, 12 and 64 perform alike on the chain's cycle package)
_COMPILE_OPTIONS: dict[str, str | int | bool | Callable[..., Any]] = {
    "cpp_wrapper": True, "memory_planning": True, "realize_acc_reads_threshold": 64}

#: how a compiled evaluator is built: "aot" traces each function once and runs it as an
#: AOTInductor package (see ``aot``: no dynamo guards or Python wrappers per call, packages
#: cached on disk); "dynamo" is ``torch.compile`` (recompiles when shapes or dtypes change)
BACKENDS = ("aot", "dynamo")

#: compiled evaluators run large batches in chunks of at most this many states: the batch-last
#: intermediates of a chunk stay in cache (the per-state cost rises well above it in larger
#: chunks)
CHUNK = 128


def _chunks(batch: int, chunk: int) -> list[tuple[int, int, int]]:
    """(start, stop, keep-from) per chunk of equal size; the last one overlaps its predecessor."""
    if batch <= chunk:
        return [(0, batch, 0)]
    out, start = [], 0
    while start + chunk < batch:
        out.append((start, start + chunk, 0))
        start += chunk
    out.append((batch - chunk, batch, start - (batch - chunk)))
    return out


def _chunked(fn: Callable[..., Any], spans: list[tuple[int, int, int]]) -> Callable[..., Any]:
    """Run ``fn`` on batch slices and concatenate its tensor (or tuple-of-tensor) results."""
    if len(spans) == 1:
        return fn

    def run(*args: torch.Tensor) -> Any:
        parts = [fn(*(a[lo:hi] for a in args)) for lo, hi, _ in spans]
        trims = [k for _, _, k in spans]
        if isinstance(parts[0], torch.Tensor):
            return torch.cat([x[k:] for x, k in zip(parts, trims, strict=True)])
        return tuple(torch.cat([x[i][k:] for x, k in zip(parts, trims, strict=True)])
                     for i in range(len(parts[0])))

    return run


class Geometry(NamedTuple):
    """Backbone frames at the nodes and body Jacobians at the disks, from one state."""

    rotation: torch.Tensor  # (B, K, 3, 3) node frames in the (proximal) base
    position: torch.Tensor  # (B, K, 3), m
    disk_jacobians: torch.Tensor  # (B, D, 6, n) at every disk, base to tip


def _geometry(p: dyn.Model, q: torch.Tensor, kin: dyn.Kinematics | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    kin = dyn.kinematics(p, q) if kin is None else kin
    jac = kin.jacobian  # (B, K, 6, n)
    b, d = q.shape[0], p.disk_nodes.shape[1]
    idx = p.disk_nodes.expand(b, d).reshape(b, d, 1, 1).expand(b, d, 6, jac.shape[-1])
    return kin.rotation, kin.position, torch.gather(jac, 1, idx)


def _cycle_tuple(p: dyn.Model, with_friction: bool, derivatives: str, geometry: bool
                 ) -> Callable[..., tuple[torch.Tensor, ...]]:
    def fn(q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, g: torch.Tensor
           ) -> tuple[torch.Tensor, ...]:
        c, kin = dyn.cycle_terms_and_kinematics(p, q, qd, tau, g, with_friction, derivatives)
        f = c.friction
        out = (c.mass, c.coriolis_t_qdot, c.gravity, c.stiffness, c.damping, c.actuation,
               f.generalized, f.capstan_torque, f.side_tension, f.slack)
        return out + _geometry(p, q, kin) if geometry else out

    return fn


def _disk_jacobians(p: dyn.Model) -> Callable[..., torch.Tensor]:
    def fn(q: torch.Tensor) -> torch.Tensor:
        return _geometry(p, q)[2]

    return fn


def _fd_tuple(p: dyn.Model, with_friction: bool, derivatives: str
              ) -> Callable[..., torch.Tensor]:
    def fn(q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, g: torch.Tensor,
           kappa: torch.Tensor) -> torch.Tensor:
        kin = dyn.kinematics(p, q)
        if derivatives == "complex":
            m, m_dot, ctqd = dyn.mass_matrix_derivatives(p, q, qd)
        else:
            m, m_dot = dyn.mass_matrix_rate(p, q, qd)
            ctqd = dyn.coriolis_t_qdot(p, q, qd)
        rhs = (tmv(p.capstan_jac, tau) + kappa - (mv(m_dot, qd) - ctqd)
               - dyn.gravity_from_kinematics(p, kin, g) - dyn.stiffness_force(p, q)
               - p.damping.unsqueeze(-1) * qd)
        if with_friction:
            rhs = rhs - dyn.friction_terms(p, kin, qd, tau).generalized
        return torch.linalg.solve(m, rhs)

    return fn


class Evaluator:
    """Model terms for ``batch`` states of the stacked segments ``params`` (P = 1 or batch)."""

    def __init__(self, params: dyn.Model, batch: int, compile: bool = False,
                 with_friction: bool = True, forward: bool = False,
                 geometry: bool = False, backend: str = "aot") -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, not {backend!r}")
        if params.node_mass.shape[0] not in (1, batch):
            raise ValueError(
                f"parameter dimension {params.node_mass.shape[0]} does not broadcast to "
                f"batch {batch}"
            )
        self.params = params
        self.batch = batch
        self.compiled = compile
        self.backend = backend if compile else "eager"
        self.with_friction = with_friction
        dtype, device = params.stiffness.dtype, params.stiffness.device
        self._gravity = params.gravity_base.expand(batch, 3).clone()
        self._kappa0 = torch.zeros(batch, params.n_coords, dtype=dtype, device=device)
        # compiled: reverse mode compiles into one graph; eager: complex step is cheaper
        # geometry: the cycle also returns the frames and disk Jacobians of its state (read
        # them as `last_geometry`), from the kinematics the cycle computed, in the same
        # compiled graph (the service's path); eager callers evaluate kinematics themselves
        self.geometry = geometry and compile
        self.last_geometry: Geometry | None = None
        #: the AOTInductor packages of a compiled evaluator, by name, with their chunk rows
        self._lazy: dict[str, tuple[LazyCompiled, int]] = {}
        cyc: Callable[..., Any] = _cycle_tuple(params, with_friction,
                                               "autograd" if compile else "complex",
                                               self.geometry)
        fd: Callable[..., Any] | None = (
            _fd_tuple(params, with_friction, "autograd" if compile else "complex")
            if forward else None)
        dj: Callable[..., Any] = _disk_jacobians(params)
        if compile:
            # every Evaluator compiles the same code objects with its own constants (and the
            # batch fixes the shapes): allow one cache entry per evaluator a process builds
            dynamo_config = torch._dynamo.config
            dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, 64)
            # per-sample parameters (P == batch) would need one compile per chunk: no chunks
            spans = _chunks(batch, CHUNK if params.node_mass.shape[0] == 1 else batch)

            def build(f: Callable[..., Any], name: str) -> Callable[..., Any]:
                if backend == "aot":
                    chunk = spans[0][1] - spans[0][0]
                    lazy = LazyCompiled(f, name, options_for_batch(chunk))
                    self._lazy[name] = (lazy, chunk)
                    return _chunked(lazy, spans)
                return _chunked(torch.compile(f, fullgraph=True, dynamic=False,
                                              options=_COMPILE_OPTIONS), spans)

            cyc, dj = build(cyc, "cycle"), build(dj, "disk_jacobians")
            fd = build(fd, "forward_dynamics") if fd is not None else None
        self._cycle = cyc
        self._fd = fd
        self._disk_jac = dj
        self.warmup_s = 0.0

    def warm_up(self) -> float:
        """Run each function once (compiles when compiled); returns the seconds it took."""
        t0 = time.perf_counter()
        p = self.params
        z = torch.zeros(self.batch, p.n_coords, dtype=p.stiffness.dtype, device=p.stiffness.device)
        tau = torch.zeros(self.batch, int(p.capstan_jac.shape[-2]), dtype=z.dtype,
                          device=z.device)  # 2 capstans per segment, 4 on a chain
        zd = torch.zeros_like(z)  # a tensor of its own: a compiled graph guards on aliasing,
        with torch.no_grad():  # so (z, z) would compile again at the first real call
            self.cycle(z, zd, tau)
            if not self.geometry:  # with geometry the cycle carries the disk Jacobians
                self.disk_jacobians(z)
        if self._fd is not None:
            self.forward_dynamics(z, zd, tau)
        self.warmup_s = time.perf_counter() - t0
        return self.warmup_s

    def cycle_is_cached(self) -> bool:
        """Whether :meth:`warm_up`'s cycle would load its package from the disk cache rather
        than build it (minutes); False for an eager or ``torch.compile`` evaluator."""
        if "cycle" not in self._lazy:
            return False
        lazy, rows = self._lazy["cycle"]
        p = self.params
        z = torch.zeros(rows, p.n_coords, dtype=p.stiffness.dtype, device=p.stiffness.device)
        tau = torch.zeros(rows, int(p.capstan_jac.shape[-2]), dtype=z.dtype, device=z.device)
        return lazy.is_cached(z, z.clone(), tau, self._gravity[:rows])

    def set_gravity(self, gravity_base: torch.Tensor) -> None:
        """Gravity in each row's base frame, (batch, 3) or (3,), m/s², for calls that do not
        pass their own: rows of robots mounted differently. It is an input of the compiled
        functions, so nothing recompiles."""
        self._gravity.copy_(gravity_base.to(self._gravity).expand_as(self._gravity))

    def cycle(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
              gravity_base: torch.Tensor | None = None) -> CycleTerms:
        g = self._gravity if gravity_base is None else gravity_base
        with torch.no_grad():  # one grad mode for every call: a compiled graph guards on it
            out = self._cycle(q, qd, tau, g)
        m, ctqd, grav, kq, dqd, act, qf, tf, st, slack = out[:10]
        if self.geometry:
            self.last_geometry = Geometry(*out[10:])
        return CycleTerms(m, ctqd, grav, kq, dqd, FrictionResult(qf, tf, st, slack), act)

    def disk_jacobians(self, q: torch.Tensor) -> torch.Tensor:
        """Body Jacobians (B, D, 6, n) at every disk (base to tip), for contact forces.

        Compiled with ``geometry=True``, :meth:`warm_up` does not build this function (the
        cycle returns the same Jacobians): its first call compiles it.
        """
        with torch.no_grad():
            return self._disk_jac(q)

    def forward_dynamics(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                         kappa: torch.Tensor | None = None,
                         gravity_base: torch.Tensor | None = None) -> torch.Tensor:
        """``q̈`` with an external generalized force ``kappa`` (B, n) (contacts, reactions)."""
        if self._fd is None:
            raise RuntimeError("build the Evaluator with forward=True to use forward_dynamics")
        g = self._gravity if gravity_base is None else gravity_base
        k = self._kappa0 if kappa is None else kappa
        with torch.no_grad():
            return self._fd(q, qd, tau, g, k)
