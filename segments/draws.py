"""Model draws: a robot's parameters perturbed per row, stacked for one batched plant.

A real robot never matches its robot file. A study of the supervisor's detection record
simulates plants that differ from the estimators' model: each batch row is the reference robot
with its bending stiffness, tendon friction, disk masses, distal actuation unit and pretension
scaled by factors drawn per row (:class:`ModelError`, uniform within ± the given fractions,
seeded). :func:`perturb_config` applies one row's factors to a :class:`RobotConfig` (the result
validates like any robot file); :func:`stack_chains` stacks the coupled chains of several
draws along the parameter dimension (P = rows).

:class:`ChainDynamics` steps such a stack through one traced and compiled model function
whose *varying* parameters are inputs rather than constants
(:data:`VARYING_CHAIN`, :data:`VARYING_SEGMENT`): one package then serves every draw, in chunks
of a fixed size, instead of one compile per draw. Units as in :mod:`.params` (SI).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
import torch

from . import dynamics as dyn
from .aot import LazyCompiled, options_for_batch
from .chain import ChainParams, chain_params
from .config import RobotConfig
from .evaluator import _chunked, _chunks
from .params import stack_params

#: chain fields a draw changes (stiffness: EI; node inertia, mass, first moment: disk and
#: actuation-unit masses), each with the parameter dimension first
VARYING_CHAIN = ("stiffness", "node_inertia", "node_mass", "node_mass_com")
#: segment fields a draw changes (tendon friction and pretension), per segment of the chain
VARYING_SEGMENT = ("friction_mu", "pretension")


@dataclass(frozen=True)
class ModelError:
    """Relative half-widths of the uniform parameter draws (0.1 = ±10 %)."""

    bending_stiffness: float = 0.10
    friction_mu: float = 0.50
    disk_mass: float = 0.05
    actuation_unit_mass: float = 0.05
    pretension: float = 0.10

    def draw(self, rows: int, generator: np.random.Generator) -> list[dict[str, float]]:
        """``rows`` sets of scale factors (1 ± u·half-width, u uniform in [−1, 1])."""
        out = []
        for _ in range(rows):
            out.append({name: 1.0 + float(getattr(self, name)) * float(generator.uniform(-1, 1))
                        for name in FACTORS})
        return out


#: the factor names of a draw (the fields of :class:`ModelError`)
FACTORS = tuple(f.name for f in fields(ModelError))
EXACT = {name: 1.0 for name in FACTORS}


def perturb_config(cfg: RobotConfig, factors: dict[str, float]) -> RobotConfig:
    """``cfg`` with every segment's EI, friction μ, disk masses and pretension and the
    coupling's actuation unit (and lumped child) mass scaled by ``factors``."""
    unknown = set(factors) - set(FACTORS)
    if unknown:
        raise ValueError(f"unknown model-error factors {sorted(unknown)}; known: {FACTORS}")
    f = {**EXACT, **factors}
    data = cfg.model_dump()
    for seg in data["segments"].values():
        seg["backbone"]["bending_stiffness_nm2"] = [
            v * f["bending_stiffness"] for v in seg["backbone"]["bending_stiffness_nm2"]]
        seg["tendons"]["friction_mu"] = [v * f["friction_mu"]
                                         for v in seg["tendons"]["friction_mu"]]
        seg["tendons"]["pretension_n"] *= f["pretension"]
        for disk in seg["disks"]:
            disk["mass_kg"] *= f["disk_mass"]
    coupling = data.get("coupling")
    if coupling is not None:
        coupling["actuation_unit"]["mass_kg"] *= f["actuation_unit_mass"]
        coupling["lumped_child"]["mass_kg"] *= f["actuation_unit_mass"]
    return RobotConfig.model_validate(data)


def stack_chains(items: Sequence[ChainParams]) -> ChainParams:
    """Chains of equal shape stacked along the parameter dimension (P = len(items)).

    The shared geometry (node arc lengths, basis, elbow) is taken from the first; only the
    fields a draw may change are stacked, and every other field must agree."""
    first = items[0]
    out: dict[str, Any] = {}
    for f in fields(first):
        v = getattr(first, f.name)
        if f.name in ("proximal", "distal"):
            segs = [getattr(i, f.name) for i in items]
            stacked = stack_params(segs)
            out[f.name] = replace(segs[0], **{k: getattr(stacked, k) for k in VARYING_SEGMENT})
        elif f.name in VARYING_CHAIN:
            out[f.name] = torch.cat([getattr(i, f.name) for i in items], 0)
        elif isinstance(v, torch.Tensor):
            for other in items[1:]:
                if not torch.equal(getattr(other, f.name), v):
                    raise ValueError(f"stack_chains: field {f.name} differs between draws; "
                                     "only the fields in VARYING_CHAIN may")
            out[f.name] = v
        else:
            out[f.name] = v
    return replace(first, **out)


def draw_chains(cfg: RobotConfig, factors: Sequence[dict[str, float]],
                dtype: torch.dtype = torch.float64) -> ChainParams:
    """The coupled chain of ``cfg`` under each row's factors, stacked (P = len(factors))."""
    return stack_chains([chain_params(perturb_config(cfg, f), dtype) for f in factors])


def highest_mode_rad_s(reference: ChainParams, stacked: ChainParams, q: torch.Tensor) -> float:
    """ω_max (rad/s) of the linearized chain ``M⁻¹K`` at the state ``q`` (1, n), over every row
    of ``stacked``: the reference chain's mass matrix with each row's stiffness, scaled for the
    lightest row against the heaviest (drawn masses stay within a few percent of each other)."""
    m = dyn.mass_matrix(reference, q[:1])[0]
    worst = 0.0
    for i in range(stacked.stiffness.shape[0]):
        ev = torch.linalg.eigvals(torch.linalg.solve(m, stacked.stiffness[i])).real.max()
        worst = max(worst, float(ev))
    masses = stacked.node_mass.sum(-1)
    lightest = float((masses / masses.max()).min())
    return math.sqrt(worst / lightest)


def _leaves(p: ChainParams) -> list[torch.Tensor]:
    out = [getattr(p, k) for k in VARYING_CHAIN]
    for seg in (p.proximal, p.distal):
        out += [getattr(seg, k) for k in VARYING_SEGMENT]
    return out


def _rebuild(template: ChainParams, leaves: Sequence[torch.Tensor]) -> ChainParams:
    k = len(VARYING_CHAIN)
    s = len(VARYING_SEGMENT)
    chain: dict[str, Any] = dict(zip(VARYING_CHAIN, leaves[:k], strict=True))
    prox: dict[str, Any] = dict(zip(VARYING_SEGMENT, leaves[k:k + s], strict=True))
    dist: dict[str, Any] = dict(zip(VARYING_SEGMENT, leaves[k + s:k + 2 * s], strict=True))
    return replace(template, proximal=replace(template.proximal, **prox),
                   distal=replace(template.distal, **dist), **chain)


class ChainDynamics:
    """One semi-implicit step of a stacked chain (one parameter row per batch row), in the
    momentum form of the equations of motion (no ``Ṁ``; :class:`.simulate.MomentumPlant`)::

        q_{k+1} = q_k + h q̇_k
        p_{k+1} = M(q_k) q̇_k + h (J_θᵀτ + Cᵀq̇ − G − Kq − Dq̇ − Q_f + κ)(q_{k+1}, q̇_k)
        q̇_{k+1} = M(q_{k+1})⁻¹ p_{k+1}

    — one evaluation of the observers' own cycle terms per step, traced once with the varying
    parameters as inputs (``compile=True``: an AOTInductor package, cached on disk like the
    service's, run in chunks of ``chunk`` rows; ``compile=False``: the same function eager).
    :meth:`step` takes (B, n) states, (B, 4) capstan torques, (B, 3) gravity in the proximal
    base and (B, n) external generalized forces (contacts, N·m²).
    """

    def __init__(self, params: ChainParams, compile: bool = True, chunk: int = 128,
                 with_friction: bool = True) -> None:
        self.params = params
        self.batch = int(params.node_mass.shape[0])
        self.compiled = compile
        template = params
        derivatives = "autograd" if compile else "complex"
        if not compile and self.batch > 1:
            derivatives = "autograd"  # complex steps do not broadcast over stacked chains

        def fn(q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, g: torch.Tensor,
               *lv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            p = _rebuild(template, lv)
            c = dyn.cycle_terms(p, q, qd, tau, g, with_friction, derivatives)
            force = (c.actuation + c.coriolis_t_qdot - c.gravity - c.stiffness - c.damping)
            if with_friction:
                force = force - c.friction.generalized
            return c.mass, force

        self._leaves = [x.contiguous() for x in _leaves(params)]
        run: Callable[..., Any] = fn
        if compile:
            spans = _chunks(self.batch, chunk)
            size = spans[0][1] - spans[0][0]
            run = _chunked(LazyCompiled(fn, "chain_draws_cycle", options_for_batch(size)),
                           spans)
        self._run = run
        self._mass: torch.Tensor | None = None

    def terms(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, g: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(M, f)`` at one state: mass matrices (B, n, n) and the generalized forces
        (B, n) of the momentum equation without contacts."""
        with torch.no_grad():
            return self._run(q, qd, tau, g, *self._leaves)

    def set_params(self, params: ChainParams) -> None:
        """Run later steps with ``params`` (the same number of rows): the varying parameters
        are the compiled function's inputs, so new values need no new compile."""
        leaves = _leaves(params)
        for old, new in zip(self._leaves, leaves, strict=True):
            if old.shape != new.shape:
                raise ValueError(f"set_params: a parameter of shape {tuple(new.shape)} where the "
                                 f"dynamics were built for {tuple(old.shape)}")
        self._leaves = [x.contiguous() for x in leaves]
        self.params = params
        self._mass = None

    def step(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, g: torch.Tensor,
             kappa: torch.Tensor, h: float) -> tuple[torch.Tensor, torch.Tensor]:
        """``(q, q̇)`` one step ``h`` (s) later."""
        if self._mass is None:
            self._mass = self.terms(q, qd, tau, g)[0]
        q_new = q + h * qd
        mass, force = self.terms(q_new, qd, tau, g)
        momentum = (self._mass @ qd.unsqueeze(-1)).squeeze(-1) + h * (force + kappa)
        qd_new = torch.linalg.solve(mass, momentum)
        self._mass = mass
        return q_new, qd_new
