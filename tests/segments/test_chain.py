"""Two-segment models: the coupled chain against physics, and the per-segment model's coupling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from crguard.segments import dynamics as dyn
from crguard.segments import load_robot, load_robot_config
from crguard.segments.chain import (
    chain_params,
    per_segment_params,
    reaction_axes,
    reaction_generalized_force,
)
from crguard.segments.kinematics import node_kinematics
from crguard.segments.params import build_params
from crguard.segments.simulate import simulate_ivp

REFERENCE = Path(__file__).resolve().parents[2] / "configs" / "robots" / "reference.yaml"
F64 = torch.float64


@pytest.fixture(scope="module", params=[False, True], ids=["elbow-locked", "elbow-actuated"])
def chain(request):
    flag = "true" if request.param else "false"
    return chain_params(load_robot_config(REFERENCE, [f"coupling.elbow.actuated={flag}"]))


def states(chain, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    q = 1.5 * (2 * torch.rand(n, chain.n_coords, generator=g, dtype=F64) - 1)
    qd = 2 * torch.rand(n, chain.n_coords, generator=g, dtype=F64) - 1
    return q, qd


def test_chain_jacobians_match_finite_differences(chain):
    q, _ = states(chain, 2)
    kin = chain.kinematics(q)
    eps = 1e-6
    for i in range(chain.n_coords):
        dq = torch.zeros_like(q)
        dq[:, i] = eps
        kp, km = chain.kinematics(q + dq), chain.kinematics(q - dq)
        dr = (kp.rotation - km.rotation) / (2 * eps)
        dp = (kp.position - km.position) / (2 * eps)
        v = (kin.rotation.transpose(-1, -2) @ dp.unsqueeze(-1)).squeeze(-1)
        w = kin.rotation.transpose(-1, -2) @ dr
        twist = torch.cat([v, torch.stack([w[..., 2, 1], w[..., 0, 2], w[..., 1, 0]], -1)], -1)
        assert torch.allclose(twist, kin.jacobian[..., i], atol=1e-8), i
    # points on either segment agree with the node Jacobians at the disks
    s = torch.tensor([[0.2133333333333333, 0.32]], dtype=F64).expand(2, 2)
    jd = chain.points_jacobian(kin, "distal", s)
    k_p = chain.proximal.nodes.shape[1]
    nodes = chain.distal.disk_nodes[0, [3, 5]] + k_p
    assert torch.allclose(jd, kin.jacobian[:, nodes], atol=1e-12)


def test_chain_mass_spd_skew_and_coriolis(chain):
    q, qd = states(chain, 3, seed=1)
    m = dyn.mass_matrix(chain, q)
    assert torch.allclose(m, m.transpose(-1, -2), atol=1e-14)
    assert (torch.linalg.eigvalsh(m) > 0).all()
    c = dyn.christoffel_coriolis(chain, q[:2], qd[:2])
    _, m_dot = dyn.mass_matrix_rate(chain, q[:2], qd[:2])
    skew = m_dot - 2 * c
    assert torch.allclose(skew, -skew.transpose(-1, -2), atol=1e-12)
    ct = dyn.coriolis_t_qdot(chain, q, qd)
    _, _, ct_cs = dyn.mass_matrix_derivatives(chain, q, qd)
    assert torch.allclose(ct, ct_cs, rtol=1e-9, atol=1e-12 * float(ct.abs().max()))


def test_chain_twist_energy_coriolis_and_mass_equal_the_jacobian_forms(chain):
    """cycle_terms differentiates ½ΣVᵀ𝕄V with the chain twists formed without J (moved
    proximal tip twist + elbow rate + distal own); same Cᵀq̇ as ∂(½q̇ᵀMq̇)/∂q, same M."""
    q, qd = states(chain, 4, seed=11)
    tau = torch.zeros(4, int(chain.capstan_jac.shape[-2]), dtype=torch.float64)
    got = dyn.cycle_terms(chain, q, qd, tau)
    ref = dyn.coriolis_t_qdot(chain, q, qd)  # gradient through M(q)
    assert torch.allclose(got.coriolis_t_qdot, ref, rtol=1e-12,
                          atol=1e-12 * float(ref.abs().max()))
    assert torch.allclose(got.mass, dyn.mass_matrix(chain, q), rtol=1e-13, atol=1e-15)
    t = chain.twist_energy(q, qd)[0] + 0.5 * (qd * (chain.actuator_mass @ qd.unsqueeze(-1))
                                              .squeeze(-1)).sum()
    assert torch.allclose(t, dyn.kinetic_energy(chain, q, qd).sum(), rtol=1e-13)


def test_chain_gravity_is_gradient_of_potential(chain):
    q, _ = states(chain, 2, seed=2)
    g = dyn.gravity_from_kinematics(chain, chain.kinematics(q))
    eps = 1e-5
    for i in range(chain.n_coords):
        dq = torch.zeros_like(q)
        dq[:, i] = eps
        vp = dyn.gravity_potential(chain, chain.kinematics(q + dq))
        vm = dyn.gravity_potential(chain, chain.kinematics(q - dq))
        assert torch.allclose((vp - vm) / (2 * eps), g[:, i], rtol=1e-6, atol=1e-8)


@pytest.mark.slow
def test_chain_conserves_energy():
    chain = chain_params(load_robot_config(REFERENCE))
    q0 = torch.zeros(1, chain.n_coords, dtype=F64)
    q0[0, 0], q0[0, chain.distal_slice.start + 3] = 0.8, -0.6
    t = np.linspace(0.0, 0.1, 3)  # several periods of the fastest (≈90 Hz) mode
    traj = simulate_ivp(chain, q0, torch.zeros_like(q0), t, with_friction=False,
                        method="DOP853", rtol=1e-9, atol=1e-12)
    e = torch.stack([dyn.total_energy(chain, traj.q[i], traj.qd[i]) for i in range(len(t))])
    assert float(traj.qd.abs().max()) > 0.1
    assert float((e - e[0]).abs().max() / e[0].abs()) < 1e-6


def test_chain_reduces_to_distal_segment_when_proximal_clamped():
    """Proximal straight and still, elbow locked: the distal block is the distal segment alone."""
    cfg = load_robot_config(REFERENCE)
    chain = chain_params(cfg)
    alone = build_params(cfg.segments["distal"], cfg.gravity_world_m_per_s2)
    g = torch.Generator().manual_seed(3)
    qd_dist = 1.5 * (2 * torch.rand(4, 6, generator=g, dtype=F64) - 1)
    v_dist = 2 * torch.rand(4, 6, generator=g, dtype=F64) - 1
    q = torch.cat([torch.zeros(4, 6, dtype=F64), qd_dist], 1)
    v = torch.cat([torch.zeros(4, 6, dtype=F64), v_dist], 1)
    tau = torch.tensor([[0.0, 0.0, 0.7, -0.4]], dtype=F64).expand(4, 4)
    ch = dyn.cycle_terms(chain, q, v, tau)
    # the straight proximal base shares the distal base's orientation: same gravity vector
    one = dyn.cycle_terms(alone, qd_dist, v_dist, tau[:, 2:])
    ds = chain.distal_slice
    assert torch.allclose(ch.mass[:, ds, ds], one.mass, rtol=1e-12, atol=1e-15)
    assert torch.allclose(ch.gravity[:, ds], one.gravity, rtol=1e-12, atol=1e-12)
    assert torch.allclose(ch.coriolis_t_qdot[:, ds], one.coriolis_t_qdot, rtol=1e-10, atol=1e-14)
    assert torch.allclose(ch.friction.generalized[:, ds], one.friction.generalized, rtol=1e-12)
    assert torch.allclose(ch.actuation[:, ds], one.actuation, rtol=1e-12)


def test_per_segment_lumps_distal_into_proximal_end_disk():
    cfg = load_robot_config(REFERENCE)
    per = per_segment_params(cfg)
    robot_per = load_robot(REFERENCE).per_segment()
    assert torch.equal(robot_per["proximal"].node_mass, per["proximal"].node_mass)
    bare = build_params(cfg.segments["proximal"], cfg.gravity_world_m_per_s2)
    extra = float(per["proximal"].node_mass.sum() - bare.node_mass.sum())
    assert extra == pytest.approx(cfg.coupling.lumped_child.mass_kg)
    # same lumped totals as the coupled chain's distal segment + actuation unit
    chain = chain_params(cfg)
    dist_mass = float(chain.distal.node_mass.sum())
    unit = cfg.coupling.actuation_unit
    assert dist_mass + unit.mass_kg == pytest.approx(cfg.coupling.lumped_child.mass_kg, rel=0.01)


def test_reaction_wrench_balances_distal_actuation_moments():
    """Free-body check: the proximal segment under the reaction wrench alone (no gravity) is in
    equilibrium with a base moment equal to the applied end moment (a pure moment is constant
    along the backbone), i.e. −Σ τ_d,j a_j − τ_e a_e expressed in the base."""
    cfg = load_robot_config(REFERENCE)
    prox = per_segment_params(cfg)["proximal"]
    axes = reaction_axes(cfg)
    tau_d = torch.tensor([[1.5, -0.8]], dtype=F64)
    tau_e = torch.tensor([0.0], dtype=F64)
    k = prox.stiffness[0]
    q = torch.zeros(1, 6, dtype=F64)
    for _ in range(30):  # Newton on K q = Q_react(q) (the end moment follows the end disk)
        def res(qq):
            kin = node_kinematics(qq.unsqueeze(0), prox.psi_mid, prox.arc_len, prox.gauss)
            return k @ qq - reaction_generalized_force(prox, kin, axes, tau_d, tau_e)[0]
        r = res(q[0])
        jac = torch.autograd.functional.jacobian(res, q[0])
        q = q - torch.linalg.solve(jac, r).unsqueeze(0)
    assert float(res(q[0]).abs().max()) < 1e-10
    kin = node_kinematics(q, prox.psi_mid, prox.arc_len, prox.gauss)
    moment_end = -(tau_d[0, 0] * axes[0] + tau_d[0, 1] * axes[1])  # end-disk frame
    moment_base = kin.rotation[0, -1] @ moment_end
    ei = torch.tensor(cfg.segments["proximal"].backbone.bending_stiffness_nm2, dtype=F64)
    # curvature at every arc equals the moment over EI (uniform bending): base moment balance
    u = kin.curvature[0]
    assert torch.allclose(u * ei, moment_end[:2].expand_as(u), rtol=1e-9, atol=1e-9)
    # the moment the base carries, in the base frame, is the applied one (equilibrium)
    assert torch.allclose(moment_base, moment_end, atol=1e-9)
