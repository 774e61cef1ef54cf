"""The loop's point-contact localizer against the wrench solver's general localization."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crguard.estimators.point_localizer import PointLocalizer, box_qp2_one
from crguard.estimators.wrench import WrenchSolver, _box_qp2
from crguard.segments import dynamics as dyn


def _kappa(params, q, s, force):  # type: ignore[no-untyped-def]
    """Generalized force of a point force (N, local frame) at arc length s (m)."""
    w = torch.zeros(1, 1, 6, dtype=torch.float64)
    w[0, 0, :2] = torch.as_tensor(force, dtype=torch.float64)
    return dyn.contact_generalized_force(params, q, torch.tensor([[s]], dtype=torch.float64),
                                         w)[0].numpy()


def _same(fast: PointLocalizer, loc) -> None:  # type: ignore[no-untyped-def]
    assert fast.disk == int(loc.disk[0])
    assert fast.runner_up == int(loc.runner_up[0])
    assert fast.s_c == pytest.approx(float(loc.s_c[0]), abs=0.0)
    np.testing.assert_allclose(fast.force, loc.wrench[0, :2], rtol=1e-10, atol=1e-10)
    assert loc.wrench[0, 2:].tolist() == [0.0] * 4
    np.testing.assert_allclose(fast.residuals, loc.residuals[0], rtol=1e-9, atol=1e-12)
    assert fast.residual == pytest.approx(float(loc.residual[0]), rel=1e-9, abs=1e-12)
    assert fast.margin == pytest.approx(float(loc.margin[0]), rel=1e-9, abs=1e-12)
    assert fast.converged == bool(loc.converged[0])


@pytest.mark.parametrize("bound", [200.0, 15.0])  # 15 N: the 25 N contacts leave the box
def test_equals_general_localization_through_a_sequence(robot, bound) -> None:  # type: ignore[no-untyped-def]
    """Three bent poses, a contact moving over the disks with noise and magnitude changes
    (hysteresis holding, then switching), side by side with ``localize`` on a twin solver:
    the same disk, runner-up, force, residuals and margin every call."""
    seg = robot.segments["distal"]
    params = seg.params
    cfg = {"force_bound_n": bound}
    general = WrenchSolver(params, seg.disk_positions, cfg)
    fast = PointLocalizer(WrenchSolver(params, seg.disk_positions, cfg))
    rng = np.random.default_rng(11)
    detect = np.ones(1, dtype=bool)
    boxed = 0
    for _ in range(3):  # poses
        q = torch.as_tensor(rng.uniform(-1.5, 1.5, size=(1, 6)))
        jac = general.jacobians(q).numpy()  # (1, D, 6, n)
        for disk in (4, 5, 5, 3, 6, 6, 2):
            f = rng.normal(scale=12.0, size=2) + 10.0
            k = _kappa(params, q, seg.disk_positions[disk - 1], f)
            k += rng.normal(scale=0.02, size=k.shape)
            before = general.box_solves
            loc = general.localize(k[None], jac, detect=detect)
            boxed += general.box_solves - before
            fast.localize(k, jac[0])
            _same(fast, loc)
        general.reset()
        fast.solver.reset()
    assert fast.solver.box_solves == general.box_solves
    if bound < 20.0:
        assert boxed > 0  # the box edges were exercised


def test_degenerate_design_goes_to_proxsuite(robot) -> None:  # type: ignore[no-untyped-def]
    """ε = 0 and a disk whose Jacobian cannot see f_y (a zero column of A): that disk is
    solved by the solver's QP, as in the general path."""
    seg = robot.segments["distal"]
    cfg = {"regularization": 0.0}
    general = WrenchSolver(seg.params, seg.disk_positions, cfg)
    fast = PointLocalizer(WrenchSolver(seg.params, seg.disk_positions, cfg))
    q = torch.full((1, 6), 0.3, dtype=torch.float64)
    jac = general.jacobians(q).numpy().copy()
    jac[0, 1, 1, :] = 0.0  # disk 2: f_y unobservable
    k = _kappa(seg.params, q, seg.disk_positions[3], [18.0, -9.0])
    loc = general.localize(k[None], jac)
    fast.localize(k, jac[0])
    _same(fast, loc)
    assert fast.disk == 4
    assert fast.solver.qp_solves == general.qp_solves >= 1


@pytest.mark.parametrize("bound", [200.0, 15.0])
def test_a_pair_equals_two_general_localizations(robot, bound) -> None:  # type: ignore[no-untyped-def]
    """Two residuals on one Jacobian in one pass (``localize_pair``): a contact moving over
    the disks, and a second contact elsewhere plus a bias; each row against ``localize`` on
    a twin solver of its own (its own hysteresis) every call, the box edges exercised at
    15 N; then a degenerate design (ε = 0, a disk blind to f_y) through proxsuite in both
    rows."""
    seg = robot.segments["distal"]
    params = seg.params
    cfg = {"force_bound_n": bound}
    general = [WrenchSolver(params, seg.disk_positions, cfg) for _ in range(2)]
    first, second = (PointLocalizer(WrenchSolver(params, seg.disk_positions, cfg))
                     for _ in range(2))
    first.pair(second)
    rng = np.random.default_rng(5)
    detect = np.ones(1, dtype=bool)
    for _ in range(3):  # poses
        q = torch.as_tensor(rng.uniform(-1.5, 1.5, size=(1, 6)))
        jac = general[0].jacobians(q).numpy()
        bias = rng.normal(scale=0.3, size=jac.shape[-1])
        for disk, other in ((4, 2), (5, 2), (5, 6), (3, 6), (6, 1), (2, 1)):
            r1 = _kappa(params, q, seg.disk_positions[disk - 1], rng.normal(scale=12.0, size=2))
            r2 = bias + _kappa(params, q, seg.disk_positions[other - 1],
                               rng.normal(scale=12.0, size=2) + 10.0)
            first.localize_pair(r1, r2, jac[0])
            for fast, solver, r in ((first, general[0], r1), (second, general[1], r2)):
                _same(fast, solver.localize(r[None], jac, detect=detect))
                assert fast.index == int(np.flatnonzero(solver.disk_numbers == fast.disk)[0])
                np.testing.assert_allclose(fast.forces[fast.index], fast.force, rtol=0, atol=0)
        for solver in (*general, first.solver, second.solver):
            solver.reset()
    assert [first.solver.box_solves, second.solver.box_solves] == [
        g.box_solves for g in general]
    if bound < 20.0:
        assert first.solver.box_solves > 0 and second.solver.box_solves > 0
    eps0 = {"regularization": 0.0}
    general = [WrenchSolver(params, seg.disk_positions, eps0) for _ in range(2)]
    first, second = (PointLocalizer(WrenchSolver(params, seg.disk_positions, eps0))
                     for _ in range(2))
    first.pair(second)
    q = torch.full((1, 6), 0.3, dtype=torch.float64)
    jac = general[0].jacobians(q).numpy().copy()
    jac[0, 1, 1, :] = 0.0  # disk 2: f_y unobservable
    r1 = _kappa(params, q, seg.disk_positions[3], [18.0, -9.0])
    r2 = _kappa(params, q, seg.disk_positions[5], [-6.0, 11.0])
    first.localize_pair(r1, r2, jac[0])
    for fast, solver, r in ((first, general[0], r1), (second, general[1], r2)):
        _same(fast, solver.localize(r[None], jac))
        assert fast.solver.qp_solves == solver.qp_solves >= 1
    assert (first.disk, second.disk) == (4, 6)


def test_a_pair_needs_one_design(robot) -> None:  # type: ignore[no-untyped-def]
    """Other weights (or candidates, regularization, force bound) cannot share the design;
    ``localize_pair`` without ``pair`` is refused."""
    seg = robot.segments["distal"]
    first = PointLocalizer(WrenchSolver(seg.params, seg.disk_positions, {}))
    weighted = WrenchSolver(seg.params, seg.disk_positions, {})
    weighted.weights[:] = 2.0
    with pytest.raises(ValueError, match="same candidates, weights"):
        first.pair(PointLocalizer(weighted))
    with pytest.raises(ValueError, match="same candidates"):
        first.pair(PointLocalizer(WrenchSolver(seg.params, seg.disk_positions,
                                               {"candidate_disks": (2, 3, 4)})))
    with pytest.raises(RuntimeError, match="pair"):
        first.localize_pair(np.zeros(6), np.zeros(6), np.zeros((6, 6, 6)))


def test_refuses_other_contact_types(robot) -> None:  # type: ignore[no-untyped-def]
    seg = robot.segments["distal"]
    with pytest.raises(ValueError, match="point contacts only"):
        PointLocalizer(WrenchSolver(seg.params, seg.disk_positions, {"contact": "wrench"}))
    with pytest.raises(ValueError, match="track_window"):
        PointLocalizer(WrenchSolver(seg.params, seg.disk_positions, {"track_window": 1}))


def test_scalar_box_solve_equals_the_vectorized_one() -> None:
    """``box_qp2_one`` against ``_box_qp2`` (itself checked against proxsuite in
    test_wrench.py) on 300 random SPD problems with optima outside a ±25 box, and a
    non-positive diagonal refused by both."""
    rng = np.random.default_rng(5)
    m = rng.normal(size=(300, 2, 2)) * 10.0 ** rng.uniform(-2, 1, size=(300, 1, 1))
    h = m @ np.swapaxes(m, 1, 2) + 1e-9 * np.eye(2)
    b = rng.normal(scale=200.0, size=(300, 2))
    bound = 25.0
    outside = np.abs(np.linalg.solve(h, b[..., None])[..., 0]).max(1) > bound
    h, b = h[outside], b[outside]
    lam, usable = _box_qp2(h, b, -bound * np.ones(2), bound * np.ones(2))
    assert usable.all() and len(b) > 150
    for i in range(len(b)):
        x = box_qp2_one(h[i, 0, 0], h[i, 0, 1], h[i, 1, 1], b[i, 0], b[i, 1], bound)
        assert x is not None
        np.testing.assert_allclose(x, lam[i], rtol=1e-12, atol=1e-12)
    assert box_qp2_one(0.0, 0.0, 1.0, 1.0, 1.0, bound) is None
