"""Joint force deviation (docs/model.md §9): exactness without noise, time alignment, the filter."""

from __future__ import annotations

import pytest
import torch

from crguard.estimators.jfd import (
    JointForceDeviation,
    RigidBodyModel,
    _terms_tuple,
    gaussian_kernel,
)
from crguard.estimators.offline.scenarios import ContactRun
from crguard.segments.rigid_body import rigid_body_terms


def run_jfd(est: JointForceDeviation, run: ContactRun) -> tuple[torch.Tensor, list[float]]:
    out, t_est = [], []
    for k, t in enumerate(run.t):
        res = est.step(float(t), run.q[k], run.tau[k])
        out.append(res.force.clone())
        t_est.append(res.t_estimate)
    return torch.stack(out)[:, 0], t_est


def test_central_differences_exact(distal, fine_run) -> None:  # type: ignore[no-untyped-def]
    """Filter off, central differences: κ̂(t_{k−1}) equals the true κ to 1e-4 relative."""
    est = JointForceDeviation(distal.params, {"dt_s": 2.5e-4, "filter": {"enabled": False}})
    kh, t_est = run_jfd(est, fine_run)
    kappa = fine_run.kappa[:, 0]
    assert t_est[5] == pytest.approx(fine_run.t[4])
    rel = (kh[2:] - kappa[1:-1]).norm(dim=-1) / kappa[1:-1].norm(dim=-1)
    assert float(rel.max()) < 1e-4, float(rel.max())


def test_known_force_is_removed_time_aligned(distal, fine_run) -> None:  # type: ignore[no-untyped-def]
    """The true contact force given as `known` (a coupling term) leaves the central-difference
    JFD at its numerical floor: it is subtracted at the estimate's own sample (k−1)."""
    est = JointForceDeviation(distal.params, {"dt_s": 2.5e-4, "filter": {"enabled": False}})
    kappa = fine_run.kappa[:, 0]
    out = []
    for k, t in enumerate(fine_run.t):
        out.append(est.step(float(t), fine_run.q[k], fine_run.tau[k],
                            known=fine_run.kappa[k]).force[0].clone())
    kh = torch.stack(out)
    assert float(kh[2:].norm(dim=-1).max()) < 1e-4 * float(kappa.norm(dim=-1).max())


def test_backward_differences_lag(distal, fine_run) -> None:  # type: ignore[no-untyped-def]
    """Backward differences (no alignment) are markedly worse than central ones."""
    est = JointForceDeviation(distal.params, {"dt_s": 2.5e-4, "differences": "backward",
                                              "filter": {"enabled": False}})
    kh, _ = run_jfd(est, fine_run)
    kappa = fine_run.kappa[:, 0]
    rel = (kh[2:] - kappa[2:]).norm(dim=-1) / kappa[2:].norm(dim=-1)
    assert float(rel.max()) > 1e-3


def test_gaussian_kernel_shape() -> None:
    w = gaussian_kernel(200, 200 / 6, 99.5, torch.float64, torch.device("cpu"))
    assert float(w.sum()) == pytest.approx(1.0)
    assert int(w.argmax()) in (99, 100)
    lags = torch.arange(200, dtype=torch.float64)
    assert float((w * lags).sum()) == pytest.approx(99.5)  # group delay of the centred kernel


def test_filter_delay_and_dc_gain(distal) -> None:  # type: ignore[no-untyped-def]
    """The FIR passes a constant exactly and delays a step by its centre lag."""
    est = JointForceDeviation(distal.params, {"filter": {"length_samples": 20,
                                                         "width_samples": 3.0}})
    assert est.filter_delay_s == pytest.approx(9.5e-3)
    raw = torch.cat([torch.zeros(30), torch.ones(40)]).to(torch.float64)
    # drive the ring directly through the public step with a synthetic inverse dynamics
    est._inverse_dynamics = lambda q, qd, qdd, tau: raw_value.expand(1, 6)  # type: ignore
    outs = []
    for k in range(len(raw)):
        raw_value = raw[k].view(1, 1)
        outs.append(float(est.step(k * 1e-3, torch.zeros(1, 6), torch.zeros(1, 2)).force[0, 0]))
    assert outs[-1] == pytest.approx(1.0)
    # half-way point of the step response ≈ step time + centre lag
    cross = next(i for i, v in enumerate(outs) if v >= 0.5)
    assert abs(cross - (30 + 9.5)) <= 1.0


@pytest.mark.parametrize("derivative", ["complex", "forward"])
def test_rigid_body_terms_match_lagrangian(distal, derivative) -> None:  # type: ignore[no-untyped-def]
    """The rigid-body form (one directional derivative) equals the complex-step Lagrangian
    terms of dynamics.mass_matrix_derivatives (n + 1 directions) at random bent, moving
    states."""
    from crguard.segments import dynamics as dyn

    p = distal.params
    gen = torch.Generator().manual_seed(3)
    q = (torch.rand(5, 6, generator=gen, dtype=torch.float64) - 0.5) * 8.0
    qd = (torch.rand(5, 6, generator=gen, dtype=torch.float64) - 0.5) * 4.0
    tau = (torch.rand(5, 2, generator=gen, dtype=torch.float64) - 0.5) * 2.0
    with torch.no_grad():
        m, m_dot, ct_qd = dyn.mass_matrix_derivatives(p, q, qd)
        c_qd = (m_dot @ qd.unsqueeze(-1)).squeeze(-1) - ct_qd
        t = rigid_body_terms(p, q, qd, tau, derivative=derivative)
        kin = dyn.kinematics(p, q)
        grav = dyn.gravity_from_kinematics(p, kin)
        fric = dyn.friction_terms(p, kin, qd, tau).generalized

    def rel(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a - b).abs().max() / b.abs().max())

    assert rel(t.mass, m) < 1e-13
    assert rel(t.coriolis, c_qd) < 1e-10
    assert rel(t.coriolis_t, ct_qd) < 1e-10
    assert rel(t.gravity, grav) < 1e-13 and rel(t.friction.generalized, fric) < 1e-13


def test_rigid_body_terms_chain(robot) -> None:  # type: ignore[no-untyped-def]
    """The same identity holds for the coupled two-segment chain's node Jacobians."""
    from crguard.segments import dynamics as dyn

    chain = robot.chain()
    gen = torch.Generator().manual_seed(4)
    q = (torch.rand(2, chain.n_coords, generator=gen, dtype=torch.float64) - 0.5) * 4.0
    qd = (torch.rand(2, chain.n_coords, generator=gen, dtype=torch.float64) - 0.5) * 2.0
    tau = torch.zeros(2, int(chain.capstan_jac.shape[-2]), dtype=torch.float64)
    with torch.no_grad():
        _, m_dot, ct_qd = dyn.mass_matrix_derivatives(chain, q, qd)
        c_qd = (m_dot @ qd.unsqueeze(-1)).squeeze(-1) - ct_qd
        t = rigid_body_terms(chain, q, qd, tau, with_friction=False)
    assert float((t.coriolis - c_qd).abs().max() / c_qd.abs().max()) < 1e-10
    assert float((t.coriolis_t - ct_qd).abs().max() / ct_qd.abs().max()) < 1e-10


def test_model_chunks_rows(distal) -> None:  # type: ignore[no-untyped-def]
    """A fixed-batch model evaluates any number of rows in chunks (last one padded), equal to
    one call over all rows (the chunking the compiled graph uses, here on the eager terms)."""
    from crguard.segments import Contacts

    p = distal.params
    model = RigidBodyModel(p, 3)
    gen = torch.Generator().manual_seed(5)
    q = (torch.rand(7, 6, generator=gen, dtype=torch.float64) - 0.5) * 4.0
    qd = (torch.rand(7, 6, generator=gen, dtype=torch.float64) - 0.5) * 2.0
    tau = (torch.rand(7, 2, generator=gen, dtype=torch.float64) - 0.5) * 2.0
    w = torch.zeros(7, 1, 6, dtype=torch.float64)
    w[:, 0, 0] = 10.0
    contacts = Contacts(torch.full((7, 1), distal.length, dtype=torch.float64), w)
    with torch.no_grad():
        whole = model(q, qd, tau, contacts)
        for c in (None, contacts):
            parts = model._chunked(_terms_tuple(p, True, "complex"), q, qd, tau, c)
            ref = whole if c is not None else model(q, qd, tau)
            assert parts.mass.shape == (7, 6, 6)
            for a, b in ((parts.mass, ref.mass), (parts.coriolis, ref.coriolis),
                         (parts.friction.generalized, ref.friction.generalized),
                         (parts.contact, ref.contact)):
                assert torch.allclose(a, b, rtol=1e-12, atol=1e-15)
    assert float(whole.contact.abs().max()) > 0.1
