"""Velocity sources: the backward difference's numpy path (CPU) against its torch path."""

from __future__ import annotations

import torch

from crguard.estimators.velocity import BackwardDifference


def test_backward_difference_numpy_path_equals_torch_path() -> None:
    """Twenty random samples of three rows with a restart of row 1 at sample 7: the numpy
    views give the torch operators' q̇ and ready flags exactly, and q̇ = Δq/dt with zero
    and not ready on a row's first sample."""
    dt = 1e-3
    fast = BackwardDifference(3, 6, dt, torch.float64, torch.device("cpu"))
    slow = BackwardDifference(3, 6, dt, torch.float64, torch.device("cpu"))
    slow._views = None
    assert fast._views is not None
    gen = torch.Generator().manual_seed(2)
    q_prev = None
    for k in range(20):
        q = torch.rand(3, 6, generator=gen, dtype=torch.float64)
        if k == 7:
            mask = torch.tensor([False, True, False])
            fast.restart(mask)
            slow.restart(mask)
        _, qd_f, ready_f = fast.estimate(q, torch.zeros(3, 2), None)
        _, qd_s, ready_s = slow.estimate(q, torch.zeros(3, 2), None)
        assert torch.equal(qd_f, qd_s) and torch.equal(ready_f, ready_s)
        expect_ready = torch.tensor([k > 0, k > 0 and k != 7, k > 0])
        assert torch.equal(ready_f, expect_ready)
        if q_prev is not None:
            for i in range(3):
                want = (q[i] - q_prev[i]) / dt if expect_ready[i] else torch.zeros(6,
                                                                                   dtype=q.dtype)
                torch.testing.assert_close(qd_f[i], want, rtol=1e-12, atol=0.0)
        q_prev = q.clone()


def test_backward_difference_takes_a_tensor_that_requires_grad() -> None:
    """A caller's q inside an autograd graph: the numpy path reads it through detach."""
    bd = BackwardDifference(1, 6, 1e-3, torch.float64, torch.device("cpu"))
    q0 = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    bd.estimate(q0, torch.zeros(1, 2), None)
    q1 = torch.full((1, 6), 2e-3, dtype=torch.float64, requires_grad=True)
    _, qd, ready = bd.estimate(q1, torch.zeros(1, 2), None)
    assert bool(ready[0])
    torch.testing.assert_close(qd, torch.full((1, 6), 2.0, dtype=torch.float64))
