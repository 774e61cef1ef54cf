"""Segment model against physics: finite differences, closed-form beams, energy, batching."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch

from crguard.segments import dynamics as dyn
from crguard.segments import load_robot
from crguard.segments.evaluator import Evaluator
from crguard.segments.simulate import simulate_ivp, simulate_rk4
from crguard.segments.summary import natural_frequencies_hz

REFERENCE = Path(__file__).resolve().parents[2] / "configs" / "robots" / "reference.yaml"
F64 = torch.float64


@pytest.fixture(scope="module")
def robot():
    return load_robot(REFERENCE)


@pytest.fixture(scope="module")
def distal(robot):
    return robot.segments["distal"]


def random_states(n: int, scale: float = 2.0, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    q = scale * (2 * torch.rand(n, 6, generator=g, dtype=F64) - 1)
    qd = 3 * (2 * torch.rand(n, 6, generator=g, dtype=F64) - 1)
    return q, qd


def twist_from_frame_derivative(rot, dr, dp):
    v = (rot.transpose(-1, -2) @ dp.unsqueeze(-1)).squeeze(-1)
    w = rot.transpose(-1, -2) @ dr
    return torch.cat([v, torch.stack([w[..., 2, 1], w[..., 0, 2], w[..., 1, 0]], -1)], -1)


def test_body_jacobian_matches_finite_differences_of_frames(distal):
    q, _ = random_states(4)
    s = torch.tensor([0.0533, 0.17, 0.2133333333, 0.32], dtype=F64)
    jac = distal.body_jacobian(q, s)
    frames = distal.frames_at(q, s)
    eps = 1e-6
    for i in range(6):
        dq = torch.zeros_like(q)
        dq[:, i] = eps
        fp, fm = distal.frames_at(q + dq, s), distal.frames_at(q - dq, s)
        fd = twist_from_frame_derivative(frames.rotation, (fp.rotation - fm.rotation) / (2 * eps),
                                         (fp.position - fm.position) / (2 * eps))
        assert torch.allclose(fd, jac[..., i], atol=1e-8, rtol=0), i
    # node Jacobians coincide with point Jacobians at node locations
    kin = dyn.kinematics(distal.params, q)
    disk_nodes = distal.params.disk_nodes[0]
    at_disks = distal.body_jacobian(q, torch.as_tensor(distal.disk_positions))
    assert torch.allclose(kin.jacobian[:, disk_nodes], at_disks, atol=1e-13)


def test_coriolis_transpose_is_gradient_of_kinetic_energy(distal):
    q, qd = random_states(3, seed=1)
    p = distal.params
    ct = dyn.coriolis_t_qdot(p, q, qd)
    eps = 1e-4  # central differences: truncation ~eps², rounding ~1e-16·T/eps
    scale = float(ct.abs().max())
    for i in range(6):
        dq = torch.zeros_like(q)
        dq[:, i] = eps
        fd = (dyn.kinetic_energy(p, q + dq, qd) - dyn.kinetic_energy(p, q - dq, qd)) / (2 * eps)
        assert torch.allclose(fd, ct[:, i], rtol=1e-6, atol=1e-6 * scale)
    # complex-step path (used by forward dynamics) agrees with autograd to rounding
    m, m_dot, ct_cs = dyn.mass_matrix_derivatives(p, q, qd)
    assert torch.allclose(ct_cs, ct, rtol=1e-10, atol=1e-10 * scale)
    m_plus, m_minus = dyn.mass_matrix(p, q + eps * qd), dyn.mass_matrix(p, q - eps * qd)
    fd_mdot = (m_plus - m_minus) / (2 * eps)
    assert torch.allclose(m_dot, fd_mdot, rtol=1e-5, atol=1e-6 * float(fd_mdot.abs().max()))


def test_mass_matrix_spd_and_mdot_minus_2c_skew(distal):
    q, qd = random_states(16, seed=2)
    p = distal.params
    m = dyn.mass_matrix(p, q)
    assert torch.allclose(m, m.transpose(-1, -2), atol=1e-15)
    assert (torch.linalg.eigvalsh(m) > 0).all()
    c = dyn.christoffel_coriolis(p, q[:3], qd[:3])
    _, m_dot = dyn.mass_matrix_rate(p, q[:3], qd[:3])
    n_skew = m_dot - 2 * c
    assert torch.allclose(n_skew, -n_skew.transpose(-1, -2), atol=1e-12)
    # and C q̇ from the identity of docs/model.md §5 equals the Christoffel product
    assert torch.allclose(dyn.coriolis_qdot(p, q[:3], qd[:3]),
                          (c @ qd[:3].unsqueeze(-1)).squeeze(-1), atol=1e-12)


def test_actuation_chain_dominates_actuated_directions(distal):
    p = distal.params
    m0 = dyn.mass_matrix(p, torch.zeros(1, 6, dtype=F64))[0]
    jt = p.capstan_jac[0]
    # inertia along the capstan directions: θ-space inertia ≈ J_A
    m_theta = torch.linalg.inv(jt @ torch.linalg.inv(m0) @ jt.T)
    j_a = distal.config.actuation.capstan_inertia()
    assert torch.allclose(torch.diagonal(m_theta), torch.full((2,), j_a, dtype=F64), rtol=0.05)


def _static_linear(seg, wrench_tip: torch.Tensor) -> torch.Tensor:
    """Linear statics at the straight pose without gravity: K q = J(L)ᵀ w."""
    jac = seg.body_jacobian(torch.zeros(1, 6, dtype=F64), seg.length)[0, 0]
    return torch.linalg.solve(seg.stiffness_matrix(), jac.T @ wrench_tip)


def test_pure_tip_moment_gives_exact_circle(distal):
    ei = distal.config.backbone.bending_stiffness_nm2[0]
    moment = 3.0  # N·m about local x: constant curvature u = M/EI, a circular arc
    w = torch.tensor([0, 0, 0, moment, 0, 0], dtype=F64)
    q = _static_linear(distal, w)
    u = moment / ei
    assert torch.allclose(q, torch.tensor([u, 0, 0, 0, 0, 0], dtype=F64), atol=1e-12)
    # nonlinear check: at that q the moment (fixed in space about x) is exactly balanced
    jac = distal.body_jacobian(q, distal.length)[0, 0]
    assert torch.allclose(distal.stiffness_matrix() @ q, jac.T @ w, atol=1e-10)
    tip = distal.frames(q).position[0, -1]
    length = distal.length
    circle = torch.tensor([0.0, (math.cos(u * length) - 1) / u, math.sin(u * length) / u],
                          dtype=F64)
    assert torch.allclose(tip, circle, atol=1e-12)


def test_small_tip_force_matches_cantilever_formula(distal):
    ei = distal.config.backbone.bending_stiffness_nm2[1]
    force = 0.05  # N along base x: deflection ≪ L, linear regime
    q = _static_linear(distal, torch.tensor([force, 0, 0, 0, 0, 0], dtype=F64))
    tip = distal.frames(q.unsqueeze(0)).position[0, -1]
    expected = force * distal.length**3 / (3 * ei)
    assert abs(float(tip[0]) - expected) / expected < 5e-3


def test_first_frequency_matches_euler_bernoulli_cantilever():
    overrides = ["segments.distal.n_nodes=48"]
    for k in range(6):
        overrides.append(f"segments.distal.disks.{k}.mass_kg=0")
    for key in ("motor_rotor_inertia_kgm2", "gearhead_inertia_kgm2", "pinion_inertia_kgm2",
                "gear_inertia_kgm2", "capstan_inertia_kgm2"):
        overrides.append(f"segments.distal.actuation.{key}=0")
    seg = load_robot(REFERENCE, overrides).segments["distal"]
    cfg = seg.config
    ei = cfg.backbone.bending_stiffness_nm2[0]
    rho_a = cfg.backbone.mass_per_length_kg_per_m
    f1 = 1.875104**2 * math.sqrt(ei / (rho_a * cfg.length_m**4)) / (2 * math.pi)
    f = natural_frequencies_hz(seg)
    # Rayleigh–Ritz with a quadratic-curvature basis: an upper bound, close for mode 1
    assert f[0] >= f1 * 0.999
    assert abs(f[0] - f1) / f1 < 0.01


def test_node_sums_converge_at_second_order_in_the_interval():
    """Gravity, mass matrix and disk Jacobians of the distal segment at 12 and 24 integration
    intervals against 96, over 20 bent poses (|q| ≤ 2 1/m): the trapezoid node sums and the
    interval steps are second order, so halving the interval cuts each error about 4×, and
    12 intervals (the service's model, ``model.n_nodes``) stay within 3e-3 N·m² of gravity
    (3 % of the service's residual floor, 0.1 N·m²), 1e-4 of M and 0.6 % of the Jacobians."""
    gen = torch.Generator().manual_seed(0)
    q = (torch.rand(20, 6, generator=gen, dtype=F64) - 0.5) * 4.0
    terms = {}
    for n in (12, 24, 96):
        p = load_robot(REFERENCE, [f"segments.distal.n_nodes={n}"]).stacked_params(
            ["distal"] * 20)
        kin = dyn.kinematics(p, q)
        terms[n] = (dyn.gravity_from_kinematics(p, kin), dyn.mass_from_kinematics(p, kin),
                    kin.jacobian[:, p.disk_nodes[0]])
    scale = [float(x.abs().max()) for x in terms[96]]
    err = {n: [float((a - b).abs().max()) / (1.0 if k == 0 else scale[k])
               for k, (a, b) in enumerate(zip(terms[n], terms[96], strict=True))]
           for n in (12, 24)}
    print("errors against 96 intervals (G N·m², M rel, J rel):", err)
    g12, m12, j12 = err[12]
    assert g12 < 3e-3 and m12 < 1e-4 and j12 < 6e-3
    for k in range(3):
        assert 3.3 < err[12][k] / err[24][k] < 4.8  # (24/12)² = 4 (96 is not exact)


def test_energy_conserved_without_friction_or_damping(distal):
    p = distal.params
    q0 = torch.tensor([[1.0, 0.5, -0.3, 0.2, -0.4, 0.1]], dtype=F64)
    t = np.linspace(0.0, 1.0, 6)
    traj = simulate_ivp(p, q0, torch.zeros_like(q0), t, with_friction=False, method="DOP853",
                        rtol=1e-9, atol=1e-12)
    energy = torch.stack([dyn.total_energy(p, traj.q[i], traj.qd[i]) for i in range(len(t))])
    assert float(traj.qd.abs().max()) > 1.0  # it really moved
    drift = float((energy - energy[0]).abs().max() / energy[0].abs())
    assert drift < 1e-6


def test_batched_rk4_agrees_with_rk45(distal):
    p = distal.params
    q0 = torch.tensor([[0.8, -0.2, 0.1, -0.5, 0.3, 0.0]], dtype=F64)
    tau = torch.tensor([[0.4, -0.3]], dtype=F64)
    # frictionless: smooth-sign friction (v_ε = 1 mm/s) makes the adaptive reference crawl
    traj = simulate_ivp(p, q0, torch.zeros_like(q0), np.array([0.0, 0.2]),
                        torque=lambda t: tau, rtol=1e-10, atol=1e-12, with_friction=False)
    rk = simulate_rk4(p, q0.repeat(2, 1), torch.zeros(2, 6, dtype=F64), 5e-4, 400,
                      torque=lambda t: tau.repeat(2, 1), record_every=400, with_friction=False)
    scale = float(traj.q[-1].abs().max())
    assert float((rk.q[-1] - traj.q[-1]).abs().max()) < 1e-3 * scale


def test_batched_equals_per_sample_and_stacked_equals_separate(robot):
    q, qd = random_states(5, seed=3)
    tau = torch.linspace(-1.5, 1.5, 10, dtype=F64).view(5, 2)
    seg = robot.segments["distal"]
    batched = dyn.cycle_terms(seg.params, q, qd, tau)
    for i in range(5):
        single = dyn.cycle_terms(seg.params, q[i:i + 1], qd[i:i + 1], tau[i:i + 1])
        for a, b in zip(batched[:5], single[:5], strict=True):
            assert torch.allclose(a[i:i + 1], b, rtol=1e-12, atol=1e-15)
        assert torch.allclose(batched.friction.generalized[i:i + 1], single.friction.generalized,
                              rtol=1e-12, atol=1e-15)
    stacked = robot.stacked_params(["proximal", "distal"])
    both = dyn.cycle_terms(stacked, q[:2], qd[:2], tau[:2])
    for row, name in enumerate(["proximal", "distal"]):
        alone = dyn.cycle_terms(robot.segments[name].params, q[row:row + 1], qd[row:row + 1],
                                tau[row:row + 1])
        assert torch.allclose(both.mass[row], alone.mass[0], rtol=1e-12)
        assert torch.allclose(both.gravity[row], alone.gravity[0], rtol=1e-12, atol=1e-14)


def test_float32_close_to_float64():
    r32 = load_robot(REFERENCE, dtype=torch.float32)
    r64 = load_robot(REFERENCE)
    q, qd = random_states(4, seed=4)
    tau = torch.zeros(4, 2, dtype=F64)
    a = dyn.cycle_terms(r64.segments["distal"].params, q, qd, tau)
    b = dyn.cycle_terms(r32.segments["distal"].params, q.float(), qd.float(), tau.float())
    assert torch.allclose(b.mass.double(), a.mass, rtol=1e-4, atol=1e-8)
    assert torch.allclose(b.gravity.double(), a.gravity, rtol=1e-4, atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_matches_cpu():
    cpu, gpu = load_robot(REFERENCE), load_robot(REFERENCE, device="cuda")
    q, qd = random_states(8, seed=5)
    tau = torch.zeros(8, 2, dtype=F64)
    a = dyn.cycle_terms(cpu.segments["distal"].params, q, qd, tau)
    b = dyn.cycle_terms(gpu.segments["distal"].params, q.cuda(), qd.cuda(), tau.cuda())
    for x, y in zip(a[:5], b[:5], strict=True):
        assert torch.allclose(x, y.cpu(), rtol=1e-10, atol=1e-14)


def test_evaluator_eager_matches_functions(robot):
    stacked = robot.stacked_params(["proximal", "distal"])
    ev = Evaluator(stacked, batch=2, compile=False, forward=True)
    q, qd = random_states(2, seed=6)
    tau = torch.tensor([[0.5, -0.2], [1.0, 0.3]], dtype=F64)
    terms = ev.cycle(q, qd, tau)
    ref = dyn.cycle_terms(stacked, q, qd, tau)
    assert torch.allclose(terms.coriolis_t_qdot, ref.coriolis_t_qdot, rtol=1e-12, atol=1e-16)
    qdd = ev.forward_dynamics(q, qd, tau)
    assert torch.allclose(qdd, dyn.forward_dynamics(stacked, q, qd, tau), rtol=1e-9)


def test_static_pose_under_gravity_sags_downward(robot):
    from crguard.segments.summary import static_pose

    seg = robot.segments["distal"]
    q = static_pose(seg)
    tip = seg.frames(q).position[0, -1]
    # reference mounting: base z along world x, base x along world −z → sag along +x_base
    assert float(tip[0]) > 0.005
    # generalized equilibrium holds
    res = seg.gravity(q) + (seg.stiffness_matrix() @ q[0])
    assert float(res.abs().max()) < 1e-9
    k = seg.stiffness_matrix().numpy()
    assert np.all(scipy.linalg.eigvalsh(k) > 0)


def test_momentum_plant_converges_to_rk4_at_first_order(robot):
    from crguard.segments.simulate import MomentumPlant

    p = robot.segments["distal"].params
    q0 = torch.tensor([[1.0, 0.5, -0.3, 0.2, -0.4, 0.1]], dtype=F64)
    tau = torch.tensor([[0.5, 0.1]], dtype=F64)
    # frictionless: the smooth-sign friction (v_ε = 1 mm/s) switching at rest would mask the
    # integrator's order
    ref = simulate_rk4(p, q0, torch.zeros_like(q0), 1e-4, 200, torque=lambda t: tau,
                       record_every=200, with_friction=False)
    errors = []
    for dt in (1e-3, 5e-4, 2.5e-4):
        plant = MomentumPlant(p, 1, with_friction=False)
        q, v = q0, torch.zeros_like(q0)
        for _ in range(round(0.02 / dt)):
            q, v = plant(q, v, tau, None, dt)
        errors.append(float((ref.q[-1] - q).abs().max()))
    assert 1.8 < errors[0] / errors[1] < 2.2 and 1.8 < errors[1] / errors[2] < 2.2, errors
    assert errors[0] < 0.02 * float(ref.q[-1].abs().max())


def test_twist_energy_coriolis_equals_mass_matrix_gradient(robot):
    """cycle_terms differentiates ½ΣVᵀ𝕄V with V formed without J; same as ∂(½q̇ᵀMq̇)/∂q."""
    q, qd = random_states(6, seed=8)
    tau = torch.zeros(6, 2, dtype=F64)
    for name in ("proximal", "distal"):
        p = robot.segments[name].params
        ref = dyn.coriolis_t_qdot(p, q, qd)  # gradient through M(q)
        got = dyn.cycle_terms(p, q, qd, tau).coriolis_t_qdot
        assert torch.allclose(got, ref, rtol=1e-12, atol=1e-12 * float(ref.abs().max()))


def test_batch_last_products_compiled_form_equals_blas(robot):
    """The multiply-and-sum forms used under torch.compile equal the eager BLAS forms."""
    from crguard.segments import tensorops

    g = torch.Generator().manual_seed(9)
    a = torch.randn(3, 4, 5, 7, generator=g, dtype=F64)
    b = torch.randn(4, 2, 7, generator=g, dtype=F64)  # fewer batch dims: broadcast from the right
    v = torch.randn(4, 5, 7, generator=g, dtype=F64)
    w = torch.randn(3, 7, generator=g, dtype=F64)
    p = robot.segments["distal"].params
    # the mass matrix: a GEMM per state up to GEMM_MASS_MAX_BATCH, a fused reduction above
    small, large = (dyn._kinematics_both(p, random_states(b, seed=10)[0])[1].jacobian
                    for b in (7, dyn.GEMM_MASS_MAX_BATCH + 4))
    eager = (tensorops.mm_bl(a, b), tensorops.mv_bl(a, v), tensorops.tmv_bl(a, w),
             dyn._mass_bl(p, small), dyn._mass_bl(p, large))
    with tensorops.fused_products():
        fused = (tensorops.mm_bl(a, b), tensorops.mv_bl(a, v), tensorops.tmv_bl(a, w),
                 dyn._mass_bl(p, small), dyn._mass_bl(p, large))
    for x, y in zip(eager, fused, strict=True):
        assert x.shape == y.shape
        assert torch.allclose(x, y, rtol=1e-13, atol=1e-15)
    # the layout helpers are inverse views
    x = torch.randn(2, 5, 3, 4, generator=g, dtype=F64)
    assert tensorops.batch_last(x, 2).shape == (3, 4, 5, 2)
    assert torch.equal(tensorops.batch_first(tensorops.batch_last(x, 2), 2), x)


def test_evaluator_chunks_cover_the_batch_once():
    from crguard.segments.evaluator import _chunked, _chunks

    for batch, chunk in [(5, 8), (8, 8), (1024, 128), (1000, 128), (130, 128)]:
        spans = _chunks(batch, chunk)
        assert all(hi - lo == min(chunk, batch) for lo, hi, _ in spans)
        x = torch.arange(batch, dtype=F64).view(batch, 1).expand(batch, 3).contiguous()
        out = _chunked(lambda t: (t * 2, t[:, :1]), spans)(x)
        assert torch.equal(out[0], 2 * x) and torch.equal(out[1], x[:, :1])
