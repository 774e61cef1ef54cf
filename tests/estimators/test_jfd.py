"""Joint force deviation (MODEL.md §9): exactness without noise, time alignment, the filter."""

from __future__ import annotations

import pytest
import torch

from crguard.estimators.jfd import JointForceDeviation, gaussian_kernel
from crguard.estimators.scenarios import ContactRun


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
