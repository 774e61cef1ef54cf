"""Plant steppers of the simulated robot: one fixed time step of the segment dynamics.

A *plant stepper* is any callable ``(q, qd, tau, contacts, dt) -> (q, qd)``:

- ``q``, ``qd``: (B, n) modal coefficients (1/m) and their rates (1/(m·s)), one row per
  segment, float64 torch tensors;
- ``tau``: (B, 2) capstan torques, N·m, held constant over the step;
- ``contacts``: :class:`crguard.segments.Contacts` (arc lengths (B, C) m, local-frame wrenches
  (B, C, 6) ``[f; m]`` N / N·m) held over the step, or None;
- ``dt``: step, s.

:class:`ModelPlant` integrates the full nonlinear model (docs/model.md §7) with semi-implicit
Euler (``q̇ ← q̇ + dt q̈(q, q̇); q ← q + dt q̇``, symplectic, one model evaluation per step) or
classical RK4 (four). Its model evaluation is injectable (``forward=``, any callable with the
signature of ``crguard.segments.dynamics.forward_dynamics``), so a faster evaluator drops in
without touching the simulated robot. All segments go through one batched call.

:class:`LinearizedPlant` is the same model linearized about a rest state (constant mass
matrix, gravity linearized, contact Jacobians and the tendon path of the friction frozen,
Coriolis left out): a small-deflection approximation that steps in tens of microseconds, for
runs that must keep real time on a small machine (the service's simulated robot, wire, timing
and command tests). It says so in its name; use :class:`ModelPlant` for physics.

:func:`static_equilibrium` finds the rest state where actuation, contacts, gravity and
stiffness balance (Newton on the generalized-force residual, finite-difference Jacobian).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, Protocol

import numpy as np
import torch

from crguard.segments import Contacts, SegmentParams
from crguard.segments import dynamics as dyn
from crguard.segments.chain import ChainParams, ChainRows
from crguard.segments.dynamics import Model
from crguard.segments.friction import SQRT_EPS, leg_turn_cosines


class PlantStepper(Protocol):
    """One fixed step of the batched segment dynamics (see the module docstring)."""

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                 contacts: Contacts | None, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        ...


ForwardDynamics = Callable[..., torch.Tensor]
"""``(params, q, qd, tau, contacts, gravity_base, with_friction) -> q̈`` (B, n)."""


class EquilibriumError(RuntimeError):
    """The static equilibrium search did not converge (the message says how far it got)."""


class ModelPlant:
    """Full nonlinear segment dynamics, all segments in one batched model evaluation."""

    def __init__(
        self,
        params: Model,
        integrator: Literal["semi_implicit_euler", "rk4"] = "semi_implicit_euler",
        with_friction: bool = True,
        gravity_base: torch.Tensor | None = None,
        forward: ForwardDynamics | None = None,
    ) -> None:
        if integrator not in ("semi_implicit_euler", "rk4"):
            raise ValueError(f"integrator must be semi_implicit_euler or rk4, got {integrator!r}")
        self.params = params
        self.integrator = integrator
        self.with_friction = with_friction
        self.gravity_base = gravity_base
        self.forward: ForwardDynamics = forward if forward is not None else dyn.forward_dynamics

    def acceleration(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                     contacts: Contacts | None) -> torch.Tensor:
        """q̈ (B, n) of the model at one state."""
        return self.forward(self.params, q, qd, tau, contacts, self.gravity_base,
                            self.with_friction)

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                 contacts: Contacts | None, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            if self.integrator == "semi_implicit_euler":
                qd_new = qd + dt * self.acceleration(q, qd, tau, contacts)
                return q + dt * qd_new, qd_new
            f = self.acceleration
            a1 = f(q, qd, tau, contacts)
            v2 = qd + 0.5 * dt * a1
            a2 = f(q + 0.5 * dt * qd, v2, tau, contacts)
            v3 = qd + 0.5 * dt * a2
            a3 = f(q + 0.5 * dt * v2, v3, tau, contacts)
            v4 = qd + dt * a3
            a4 = f(q + dt * v3, v4, tau, contacts)
            q_new = q + dt / 6.0 * (qd + 2.0 * v2 + 2.0 * v3 + v4)
            qd_new = qd + dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            return q_new, qd_new


class EvaluatorForward:
    """A ``crguard.segments.evaluator.Evaluator`` (built with ``forward=True``) as a
    :data:`ForwardDynamics`, so ``ModelPlant(params, forward=EvaluatorForward(ev))`` steps with
    the compiled model. The evaluator takes the contacts' generalized force ``κ = Σ J_cᵀ w_c``
    rather than wrenches; it is computed here with the eager model when contacts are present.
    """

    def __init__(self, evaluator: Any) -> None:
        self.evaluator = evaluator  # built with forward=True, or its forward_dynamics raises

    def __call__(self, p: SegmentParams, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                 contacts: Contacts | None = None, gravity_base: torch.Tensor | None = None,
                 with_friction: bool = True) -> torch.Tensor:
        if with_friction != self.evaluator.with_friction:
            raise ValueError(f"the evaluator was built with with_friction="
                             f"{self.evaluator.with_friction}, the plant asks {with_friction}")
        kappa = None
        if contacts is not None:
            kappa = dyn.contact_generalized_force(p, q, contacts.s, contacts.wrench)
        return self.evaluator.forward_dynamics(q, qd, tau, kappa, gravity_base)


def _gravity(p: Model, q: torch.Tensor, gravity_base: torch.Tensor | None) -> torch.Tensor:
    return dyn.gravity_from_kinematics(p, dyn.kinematics(p, q), gravity_base)


def _replicate(p: Model, times: int) -> Model:
    """Each parameter row repeated ``times`` times (row-major), for finite differences; a
    single model (P = 1, e.g. a coupled chain) broadcasts over any batch as it is."""
    if p.stiffness.shape[0] == 1:
        return p
    if isinstance(p, ChainParams):
        raise ValueError("stacked chains are not supported; simulate one chain per plant")
    index = torch.arange(p.stiffness.shape[0], device=p.stiffness.device)
    return p.select(index.repeat_interleave(times))


def _disk_jacobians(p: Model, q: torch.Tensor) -> torch.Tensor:
    """Body Jacobians (B, D, 6, n) at the disks (every disk is a node of the grid)."""
    jac = dyn.kinematics(p, q).jacobian
    b, d = q.shape[0], p.disk_nodes.shape[1]
    idx = p.disk_nodes.expand(b, d).reshape(b, d, 1, 1).expand(b, d, 6, jac.shape[-1])
    return torch.gather(jac, 1, idx)


class FrozenPathFriction:
    """Tendon friction ``Q_f(q̇, τ)`` (segments/friction.py) with the wire path frozen at one
    pose ``q_lin``: the legs' turning angles at the disks (pose-dependent only) are taken there,
    the speed and tension dependence is kept. In numpy, for the linearized plant's step (the
    same small-deflection approximation as its frozen mass matrix and contact Jacobians).
    ``params`` is a (stack of) segment(s) or a coupled chain (each segment's friction mapped
    into chain coordinates, none on the elbow)."""

    def __init__(self, params: Model, q_lin: torch.Tensor) -> None:
        with torch.no_grad():
            kin: Any = dyn.kinematics(params, q_lin)  # a chain's: ChainKinematics
            parts: list[tuple[SegmentParams, Any, slice, slice]]
            if isinstance(params, ChainParams):
                parts = [(params.proximal, kin.proximal, slice(0, params.n_prox), slice(0, 2)),
                         (params.distal, kin.distal, params.distal_slice, slice(2, 4))]
            else:
                parts = [(params, kin, slice(None), slice(None))]
            self.n = q_lin.shape[-1]
            self._parts = [self._part(seg, seg_kin, qs, ts) for seg, seg_kin, qs, ts in parts]

    @staticmethod
    def _part(p: SegmentParams, kin: Any, q_slice: slice, tau_slice: slice) -> dict[str, Any]:
        cos_phi, omc = leg_turn_cosines(p, kin)  # (B, 4, D), at the frozen pose
        legs = [(cos_phi, omc) if leg % 2 == 0 else (cos_phi.flip(-1), omc.flip(-1))
                for leg in range(p.legs_per_side)]
        return {
            "q": q_slice, "tau": tau_slice,
            "cos": torch.cat([c for c, _ in legs], -1).numpy(),  # (B, 4, L)
            "omc": torch.cat([o for _, o in legs], -1).numpy(),
            "jac": p.capstan_jac.numpy(),  # (P, 2, n_seg)
            "r_c": p.capstan_radius.unsqueeze(-1).numpy(),  # (P, 1)
            "v_eps": p.friction_v_eps.unsqueeze(-1).numpy(),
            "mu": p.friction_mu.numpy(),  # (P, 2)
            "pre": p.pretension.numpy(),  # (P,)
        }

    def __call__(self, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """``Q_f`` (B, n), N·m², for rates ``qd`` (B, n) and capstan torques ``tau`` (B, A)."""
        out = np.zeros((qd.shape[0], self.n))
        for part in self._parts:
            jac, r_c = part["jac"], part["r_c"]
            theta_dot = np.matmul(jac, qd[:, part["q"], None])[..., 0]  # (B, 2)
            c_cap = part["mu"] * np.tanh(r_c * theta_dot / part["v_eps"])
            c = np.stack([c_cap[:, 0], -c_cap[:, 0], c_cap[:, 1], -c_cap[:, 1]], -1)[..., None]
            c2 = c * c
            cos, omc = part["cos"], part["omc"]
            root = np.sqrt(omc * (2.0 - c2 * (1.0 + cos)) + SQRT_EPS)
            through = (((1.0 - c2 * cos) - c * root) / (1.0 - c2)).prod(-1)  # (B, 4)
            half = tau[:, part["tau"]] / (2.0 * r_c)
            pre = part["pre"]
            t0 = np.stack([pre + half[:, 0], pre - half[:, 0], pre + half[:, 1],
                           pre - half[:, 1]], -1)
            loss = np.maximum(t0, 0.0) * (1.0 - through)
            tau_f = r_c * np.stack([loss[:, 0] - loss[:, 1], loss[:, 2] - loss[:, 3]], -1)
            out[:, part["q"]] = np.matmul(np.swapaxes(jac, -1, -2), tau_f[..., None])[..., 0]
        return out


class LinearizedPlant:
    """The model linearized about a rest state ``q_lin`` (small-deflection approximation).

    ``M(q_lin) q̈ + D q̇ + K q + G(q_lin) + ∂G/∂q (q − q_lin) + Q_f(q̇, τ) = J_θᵀ τ +
    Σ J_c(q_lin)ᵀ w_c``; Coriolis terms are left out, and tendon friction (``with_friction``)
    is taken on the wire path frozen at ``q_lin`` (:class:`FrozenPathFriction`). Contacts must
    sit at one of the disks (``disk_s_m``, (B, D) arc lengths, in the order of
    ``params.disk_nodes``): their Jacobians are built once. ``params`` is a (stack of)
    segment(s) or a coupled chain.
    """

    def __init__(self, params: Model, q_lin: torch.Tensor, disk_s_m: torch.Tensor,
                 gravity_base: torch.Tensor | None = None, fd_step: float = 1e-6,
                 with_friction: bool = False) -> None:
        self.friction = FrozenPathFriction(params, q_lin) if with_friction else None
        with torch.no_grad():
            b, n = q_lin.shape
            self.q_lin = q_lin.clone()
            self.disk_s_m = disk_s_m.clone()
            mass = dyn.mass_matrix(params, q_lin)
            self.mass_inv = torch.linalg.inv(mass)
            self.stiffness = params.stiffness.expand(b, n, n).clone()
            self.damping = params.damping.expand(b).clone()
            self.capstan_jac_t = params.capstan_jac.expand(b, -1, n).transpose(-1, -2).clone()
            self.gravity0 = _gravity(params, q_lin, gravity_base)
            # ∂G/∂q by central differences, all segments and coordinates in one call
            rep = _replicate(params, 2 * n)
            eye = torch.eye(n, dtype=q_lin.dtype, device=q_lin.device)
            offsets = torch.cat([eye, -eye], 0) * fd_step  # (2n, n)
            qs = (q_lin.unsqueeze(1) + offsets.unsqueeze(0)).reshape(b * 2 * n, n)
            g_rep = (rep.gravity_base if gravity_base is None
                     else gravity_base.repeat_interleave(2 * n, 0))
            g = _gravity(rep, qs, g_rep).reshape(b, 2 * n, n)
            self.gravity_jac = ((g[:, :n] - g[:, n:]) / (2 * fd_step)).transpose(1, 2)
            jac = _disk_jacobians(params, q_lin)
            self.contact_jac_t = jac.transpose(-1, -2)  # (B, D, n, 6)
            # the step as one affine map, premultiplied by M⁻¹, in numpy on the CPU: 16 µs a
            # step (27 µs with a contact) against 38 µs (99 µs) in small torch ops, coupled chain
            minv = self.mass_inv
            self._fast = q_lin.device.type == "cpu"
            self._a_q = (-(minv @ (self.stiffness + self.gravity_jac))).numpy()  # (B, n, n)
            self._b_tau = (minv @ self.capstan_jac_t).numpy()  # (B, n, A)
            offset = (self.gravity_jac @ q_lin.unsqueeze(-1)).squeeze(-1) - self.gravity0
            self._c0 = (minv @ offset.unsqueeze(-1)).squeeze(-1).numpy()  # M⁻¹(∂G q_lin − G0)
            self._minv_d = (minv * self.damping.view(b, 1, 1)).numpy()  # (B, n, n)
            self._c_jac = (minv.unsqueeze(1) @ self.contact_jac_t).numpy()  # (B, D, n, 6)
            self._minv = minv.numpy()
            self._disk_s = self.disk_s_m.numpy()

    def _contact_force(self, contacts: Contacts | None) -> torch.Tensor | None:
        if contacts is None:
            return None
        # match each contact to its disk: (B, C, D) distance → index
        dist = (contacts.s.unsqueeze(-1) - self.disk_s_m.unsqueeze(1)).abs()
        best, idx = dist.min(-1)
        if bool((best > 1e-9).any()):
            raise ValueError("LinearizedPlant: contacts must sit exactly at a disk arc length")
        b, c = idx.shape
        n = self.stiffness.shape[-1]
        jt = torch.gather(self.contact_jac_t, 1, idx.view(b, c, 1, 1).expand(b, c, n, 6))
        return (jt @ contacts.wrench.unsqueeze(-1)).squeeze(-1).sum(1)

    def _step_numpy(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                    contacts: Contacts | None, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        qn, qdn = q.numpy(), qd.numpy()
        tau_n = tau.numpy()
        qdd = (np.matmul(self._a_q, qn[:, :, None])
               + np.matmul(self._b_tau, tau_n[:, :, None])
               - np.matmul(self._minv_d, qdn[:, :, None]))[:, :, 0] + self._c0
        if self.friction is not None:
            qdd -= np.matmul(self._minv, self.friction(qdn, tau_n)[:, :, None])[:, :, 0]
        if contacts is not None:
            s, w = contacts.s.numpy(), contacts.wrench.numpy()
            dist = np.abs(s[:, :, None] - self._disk_s[:, None, :])  # (B, C, D)
            idx = dist.argmin(-1)
            if bool((np.take_along_axis(dist, idx[..., None], -1) > 1e-9).any()):
                raise ValueError("LinearizedPlant: contacts must sit exactly at a disk arc length")
            rows = np.arange(idx.shape[0])[:, None]
            qdd += np.matmul(self._c_jac[rows, idx], w[..., None])[..., 0].sum(1)
        qd_new = qdn + dt * qdd
        return torch.from_numpy(qn + dt * qd_new), torch.from_numpy(qd_new)

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                 contacts: Contacts | None, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        if (self._fast and q.dtype == tau.dtype == self.q_lin.dtype and q.device.type == "cpu"
                and not (q.requires_grad or qd.requires_grad or tau.requires_grad)):
            return self._step_numpy(q, qd, tau, contacts, dt)
        with torch.no_grad():
            rhs = (self.capstan_jac_t @ tau.unsqueeze(-1)).squeeze(-1)
            rhs = rhs - (self.stiffness @ q.unsqueeze(-1)).squeeze(-1) - self.gravity0
            rhs = rhs - (self.gravity_jac @ (q - self.q_lin).unsqueeze(-1)).squeeze(-1)
            rhs = rhs - self.damping.unsqueeze(-1) * qd
            if self.friction is not None:
                rhs = rhs - torch.from_numpy(self.friction(qd.numpy(), tau.numpy()))
            kappa = self._contact_force(contacts)
            if kappa is not None:
                rhs = rhs + kappa
            qdd = (self.mass_inv @ rhs.unsqueeze(-1)).squeeze(-1)
            qd_new = qd + dt * qdd
            return q + dt * qd_new, qd_new


class CoupledPlant(ChainRows):
    """A two-segment robot's rows stepped as one coupled chain (docs/model.md §12).

    The simulated robot keeps one row per segment (sensing, motors, contacts, commands); the
    mechanism is one chain: the child's base rides on the parent's end disk, so the parent
    carries the child's weight and inertia and feels its contacts. This adapter maps the rows
    to chain coordinates ``[q_parent; q_child]`` (elbow locked; :class:`ChainRows`), the
    segments' contacts to chain arc lengths, steps ``inner`` (a plant stepper of the chain,
    batch 1; settable after construction, since the chain's start pose comes first) and maps
    the state back.
    """

    def __init__(self, chain: ChainParams, parent_row: int, child_row: int,
                 inner: PlantStepper | None = None) -> None:
        super().__init__(chain, parent_row, child_row)
        self.inner = inner

    @classmethod
    def for_robot(cls, robot: Any, names: list[str]) -> CoupledPlant | None:
        """The adapter for segment rows ``names`` of a ``crguard.segments.Robot`` whose config
        couples exactly these two segments (None otherwise: independent segments)."""
        cp = robot.config.coupling
        if cp is None or len(names) != 2 or {cp.parent, cp.child} != set(names):
            return None
        return cls(robot.chain(), names.index(cp.parent), names.index(cp.child))

    def contacts(self, contacts: Contacts | None) -> Contacts | None:
        """The rows' contacts (arc lengths along each segment) on the chain."""
        if contacts is None:
            return None
        p, c = self.rows
        return Contacts(self.chain_s(contacts.s),
                        torch.cat([contacts.wrench[p], contacts.wrench[c]]).unsqueeze(0))

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                 contacts: Contacts | None, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        if self.inner is None:
            raise RuntimeError("CoupledPlant: no chain plant set (inner)")
        if q.device.type == "cpu" and not (q.requires_grad or qd.requires_grad
                                           or tau.requires_grad):
            # the same maps through numpy views: each small torch op costs several µs, and
            # the simulated robot steps this at its physics rate beside the supervisor
            qc, qdc = self.inner(self._to_chain_np(q), self._to_chain_np(qd),
                                 self._to_chain_np(tau), self.contacts(contacts), dt)
            return self._from_chain_np(qc), self._from_chain_np(qdc)
        qc, qdc = self.inner(self.to_chain(q), self.to_chain(qd), self.to_chain(tau),
                             self.contacts(contacts), dt)
        return self.from_chain(qc), self.from_chain(qdc)

    def _to_chain_np(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`to_chain` of a CPU tensor without autograd, through numpy."""
        a = x.numpy()
        return torch.from_numpy(np.concatenate((a[self.rows[0]], a[self.rows[1]]))[None])

    def _from_chain_np(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`from_chain` of a CPU tensor without autograd, through numpy."""
        a = x.detach().numpy()
        w = a.shape[1] // 2
        out = np.empty((2, w), dtype=a.dtype)
        out[self.rows[0]] = a[0, :w]
        out[self.rows[1]] = a[0, w:]
        return torch.from_numpy(out)


TorqueAtRest = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``(θ (R, A) rad, model row (R,) int) → τ (R, A) N·m``: the controller at rest (A capstan
angles per model row: 2 for a segment, 4 for a two-segment chain)."""


def rest_pose(params: SegmentParams, torque_at_rest: TorqueAtRest,
              contacts: Contacts | None = None, gravity_base: torch.Tensor | None = None,
              chain: CoupledPlant | None = None, tolerance: float = 1e-11) -> torch.Tensor:
    """Rest state (P, n) of the robot's segment rows: each row on its own base, or — with
    ``chain`` — the coupled mechanism's equilibrium (:func:`static_equilibrium` on the chain;
    ``torque_at_rest`` keeps its per-segment signature, 2 capstans per row). ``tolerance``:
    generalized-force residual, N·m²."""
    if chain is None:
        return static_equilibrium(params, torque_at_rest, contacts, gravity_base,
                                  tolerance=tolerance)
    parent, child = chain.rows

    def chain_torque(theta: np.ndarray, rows: np.ndarray) -> np.ndarray:
        ones = np.ones(theta.shape[0], dtype=np.int64)
        return np.concatenate([torque_at_rest(theta[:, :2], parent * ones),
                               torque_at_rest(theta[:, 2:], child * ones)], axis=1)

    g = None if gravity_base is None else gravity_base[:1]
    return chain.from_chain(static_equilibrium(chain.chain, chain_torque,
                                               chain.contacts(contacts), g,
                                               tolerance=tolerance))


def static_equilibrium(
    params: Model,
    torque_at_rest: TorqueAtRest,
    contacts: Contacts | None = None,
    gravity_base: torch.Tensor | None = None,
    q_init: torch.Tensor | None = None,
    tolerance: float = 1e-9,
    max_iterations: int = 30,
    fd_step: float = 1e-6,
) -> torch.Tensor:
    """Rest state (B, n) where ``J_θᵀ τ(J_θ q) + Σ J_cᵀ w − G(q) − K q = 0``.

    Newton's method on the generalized-force residual (N·m²), with a central-difference
    Jacobian evaluated for all segments and coordinates in one batched model call, and a
    backtracking step so a saturating controller cannot make it diverge.
    """
    b = params.stiffness.shape[0]
    n = params.n_coords
    dtype, device = params.stiffness.dtype, params.stiffness.device
    jt = params.capstan_jac.expand(b, -1, n)
    rep = _replicate(params, 2 * n + 1)
    g_rep = None if gravity_base is None else gravity_base.repeat_interleave(2 * n + 1, 0)
    c_rep = None
    if contacts is not None:
        c_rep = Contacts(contacts.s.repeat_interleave(2 * n + 1, 0),
                         contacts.wrench.repeat_interleave(2 * n + 1, 0))
    eye = torch.eye(n, dtype=dtype, device=device)
    offsets = torch.cat([torch.zeros(1, n, dtype=dtype, device=device), eye, -eye], 0) * fd_step

    rows = np.arange(b)
    rows_rep = np.repeat(rows, 2 * n + 1)

    def residuals(q: torch.Tensor, p: Model, jtr: torch.Tensor,
                  g: torch.Tensor | None, c: Contacts | None) -> torch.Tensor:
        theta = (jtr @ q.unsqueeze(-1)).squeeze(-1)
        seg_rows = rows if q.shape[0] == b else rows_rep
        tau = torch.as_tensor(torque_at_rest(theta.cpu().numpy(), seg_rows), dtype=dtype,
                              device=device)
        kin = dyn.kinematics(p, q)
        r = (jtr.transpose(-1, -2) @ tau.unsqueeze(-1)).squeeze(-1)
        r = r - dyn.gravity_from_kinematics(p, kin, g) - dyn.stiffness_force(p, q)
        if c is not None:
            r = r + dyn.contact_generalized_force(p, q, c.s, c.wrench, kin)
        return r

    jt_rep = params.capstan_jac.expand(b, -1, n).repeat_interleave(2 * n + 1, 0)
    q = (torch.zeros(b, n, dtype=dtype, device=device) if q_init is None
         else q_init.clone().to(dtype))
    with torch.no_grad():
        norm = float("inf")
        for _ in range(max_iterations):
            qs = (q.unsqueeze(1) + offsets.unsqueeze(0)).reshape(b * (2 * n + 1), n)
            r_all = residuals(qs, rep, jt_rep, g_rep, c_rep).reshape(b, 2 * n + 1, n)
            r = r_all[:, 0]
            norm = float(r.abs().max())
            if norm < tolerance:
                return q
            jac = ((r_all[:, 1:n + 1] - r_all[:, n + 1:]) / (2 * fd_step)).transpose(1, 2)
            step = torch.linalg.solve(jac, -r.unsqueeze(-1)).squeeze(-1)
            alpha = 1.0
            for _ in range(8):
                trial = q + alpha * step
                if float(residuals(trial, params, jt, gravity_base, contacts).abs().max()) < norm:
                    break
                alpha *= 0.5
            q = q + alpha * step
    raise EquilibriumError(
        f"static equilibrium did not converge in {max_iterations} Newton steps (residual "
        f"{norm:.3g} N·m²); the commanded start pose may need more than the torque limit"
    )
