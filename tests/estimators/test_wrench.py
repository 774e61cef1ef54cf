"""Wrench QP and localization (docs/model.md §10) against closed forms, SLSQP, simulated truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from crguard.estimators.base import EstimatorConfigError
from crguard.estimators.wrench import WrenchSolver
from crguard.segments import dynamics as dyn

N_POSES = 6


@pytest.fixture(scope="module")
def poses(robot):  # type: ignore[no-untyped-def]
    """P bent poses of the distal segment (P copies of its parameters), their Jacobians."""
    seg = robot.segments["distal"]
    params = robot.stacked_params(["distal"] * N_POSES)
    gen = torch.Generator().manual_seed(7)
    q = (torch.rand(N_POSES, 6, generator=gen, dtype=torch.float64) - 0.5) * 4.0
    q[0] = 0.0  # the straight pose too
    return seg, params, q


def truth(params, q, s, force):  # type: ignore[no-untyped-def]
    w = torch.zeros(q.shape[0], 1, 6, dtype=torch.float64)
    w[:, 0, :3] = torch.as_tensor(force, dtype=torch.float64)
    s_t = torch.as_tensor(s, dtype=torch.float64).view(-1, 1)
    return dyn.contact_generalized_force(params, q, s_t, w)


def closed_form(a: np.ndarray, r: np.ndarray, eps: float) -> np.ndarray:
    return np.linalg.solve(a.T @ a + eps * np.eye(a.shape[1]), a.T @ r)


@pytest.mark.parametrize("contact", ["point", "wrench", "normal"])
def test_equals_closed_form_least_squares(poses, contact) -> None:  # type: ignore[no-untyped-def]
    seg, params, q = poses
    # the full wrench is nearly rank deficient (f_z, m_z barely observable): it needs a real ε
    eps = 1e-4 if contact == "wrench" else 1e-9
    cfg = {"contact": contact, "normal": (0.6, 0.8, 0.0), "regularization": eps}
    ws = WrenchSolver(params, seg.disk_positions, cfg)
    jac = ws.jacobians(q)
    force = np.array([[12.0, 16.0, 0.0]] * N_POSES)  # along the normal: inside the cone
    kappa = truth(params, q, np.full(N_POSES, seg.disk_positions[3]), force).numpy()
    est = ws.solve_at_disk(kappa, jac, [4] * N_POSES)
    a = ws.design(jac)[:, 3]
    for i in range(N_POSES):
        lam = closed_form(a[i], kappa[i], ws.config.regularization)
        ref = ws.basis @ lam
        assert np.abs(est.wrench[i] - ref).max() <= 1e-8 * np.linalg.norm(ref)  # 1e-8 relative
        if contact != "wrench":  # and the true force, up to the ε-regularization bias
            np.testing.assert_allclose(est.wrench[i, :3], force[i], rtol=1e-5, atol=1e-6)
    assert est.converged.all()


@pytest.mark.parametrize("contact", ["point", "normal"])
def test_matches_slsqp_with_active_constraints(poses, contact) -> None:  # type: ignore[no-untyped-def]
    seg, params, q = poses
    cfg = {"contact": contact, "normal": (1.0, 0.0, 0.0), "force_bound_n": 15.0,
           "friction_coefficient": 0.3, "regularization": 1e-6}
    ws = WrenchSolver(params, seg.disk_positions, cfg)
    jac = ws.jacobians(q)
    force = np.array([[20.0, -15.0, 0.0]] * N_POSES)  # beyond the bound and outside the cone
    kappa = truth(params, q, np.full(N_POSES, seg.disk_positions[4]), force).numpy()
    est = ws.solve_at_disk(kappa, jac, [5] * N_POSES)
    a = ws.design(jac)[:, 4]
    eps = ws.config.regularization
    scale = 1e4  # SLSQP's tolerances are absolute; scale the objective to make them tight
    for i in range(N_POSES):
        def f(x, i=i):  # type: ignore[no-untyped-def]
            e = a[i] @ x - kappa[i]
            return scale * (0.5 * e @ e + 0.5 * eps * x @ x)

        def df(x, i=i):  # type: ignore[no-untyped-def]
            return scale * (a[i].T @ (a[i] @ x - kappa[i]) + eps * x)

        cons = [{"type": "ineq", "fun": lambda x, row=row: -(row @ x), "jac": lambda x, row=row:
                 -row} for row in ws.cone]
        sol = minimize(f, np.zeros(ws.n_vars), jac=df, method="SLSQP",
                       bounds=list(zip(ws.lb, ws.ub, strict=True)), constraints=cons,
                       options={"ftol": 1e-16, "maxiter": 500})
        np.testing.assert_allclose(est.wrench[i], ws.basis @ sol.x, atol=1e-6)
    lam_bounded = est.wrench[:, :3] @ ws.basis[:3]
    if contact == "point":
        assert np.allclose(np.abs(lam_bounded[:, 0]), 15.0, atol=1e-6)  # the bound is active
    else:
        assert np.allclose(np.abs(lam_bounded[:, 1]), 0.3 * lam_bounded[:, 0], atol=1e-6)


@pytest.mark.parametrize("contact", ["point", "normal"])
def test_closed_form_paths_equal_proxsuite(poses, contact) -> None:  # type: ignore[no-untyped-def]
    """Localization takes the unconstrained optimum where it is feasible and, for a point
    contact, the exact two-variable box solution where it is not: the same λ as proxsuite on
    the same QP (solved here directly). Only a cone (``normal``) still reaches proxsuite, and
    then exactly for the candidates whose unconstrained optimum violates a constraint."""
    seg, params, q = poses
    bound = 40.0
    ws = WrenchSolver(params, seg.disk_positions, {"contact": contact, "force_bound_n": bound,
                                                   "normal": (0.8, -0.6, 0.0),
                                                   "friction_coefficient": 0.5})
    jac = ws.jacobians(q)
    a = ws.design(jac)
    h = np.swapaxes(a, -1, -2) @ a + ws.config.regularization * np.eye(ws.n_vars)
    f = np.array([[20.0, -15.0, 0.0]] * N_POSES)  # along the normal: inside the cone

    def infeasible(kappa: np.ndarray) -> np.ndarray:  # (P, D): unconstrained optimum outside
        lam = np.linalg.solve(h, (np.swapaxes(a, -1, -2) @ kappa[:, None, :, None]))[..., 0]
        bad = (lam < ws.lb - 1e-12).any(-1) | (lam > ws.ub + 1e-12).any(-1)
        if ws.cone.shape[0]:
            bad |= ((lam @ ws.cone.T) > 1e-12).any(-1)
        return bad

    for scale in (1.0, 3.0):  # 25 N fits inside the bound at the true disk; 75 N does not
        kappa = truth(params, q, np.full(N_POSES, seg.disk_positions[3]), scale * f).numpy()
        before = ws.qp_solves, ws.box_solves
        loc = ws.localize(kappa, jac)
        bad = infeasible(kappa)
        assert bad.any() and not bad.all()
        proxsuite_calls, box_calls = ws.qp_solves - before[0], ws.box_solves - before[1]
        if contact == "point":
            assert (proxsuite_calls, box_calls) == (0, int(bad.sum()))
        else:
            assert (proxsuite_calls, box_calls) == (int(bad.sum()), 0)
        g = -(np.swapaxes(a, -1, -2) @ kappa[:, None, :, None])[..., 0]
        for i in range(N_POSES):
            for j in range(a.shape[1]):
                qp = ws._new_qp()
                qp.update(H=h[i, j], g=g[i, j], update_preconditioner=True)
                qp.solve()
                np.testing.assert_allclose(loc.wrenches[i, j] @ ws.basis, qp.results.x,
                                           rtol=1e-6, atol=1e-6 * bound)
        if scale == 1.0:
            np.testing.assert_allclose(loc.wrench[:, :2], f[:, :2], rtol=1e-5)  # up to ε
        elif contact == "point":
            assert np.allclose(np.abs(loc.wrenches[:, 3, :2]).max(-1), bound)  # bound-active
    # σ_min from the normal matrices' eigenvalues = the SVD of the designs
    np.testing.assert_allclose(loc.detectability, ws.detectability(jac), rtol=1e-7)


def test_localization_noise_free(poses) -> None:  # type: ignore[no-untyped-def]
    """|f| ≥ 10 N at disks 3–6, several directions and poses: ≥ 95 % correct (reported)."""
    seg, params, q = poses
    ws = WrenchSolver(params, seg.disk_positions)
    jac = ws.jacobians(q)
    correct = total = 0
    for disk in (3, 4, 5, 6):
        for mag in (10.0, 30.0):
            for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
                force = np.array([[mag * np.cos(ang), mag * np.sin(ang), 0.0]] * N_POSES)
                kappa = truth(params, q, np.full(N_POSES, seg.disk_positions[disk - 1]), force)
                ws.reset()
                loc = ws.localize(kappa, jac)
                correct += int((loc.disk == disk).sum())
                total += N_POSES
                hit = loc.disk == disk
                np.testing.assert_allclose(loc.wrench[hit, :3], force[hit], rtol=1e-4, atol=1e-6)
                assert (loc.margin[hit] > 0).all()
    rate = correct / total
    print(f"localization noise-free, disks 3–6, |f| 10/30 N: {rate:.1%} of {total}")
    assert rate >= 0.95


def test_detectability_grows_toward_tip(poses) -> None:  # type: ignore[no-untyped-def]
    seg, params, q = poses
    ws = WrenchSolver(params, seg.disk_positions)
    d = ws.detectability(ws.jacobians(q))
    assert d.shape == (N_POSES, 6)
    assert (np.diff(d[0]) > 0).all()  # straight pose: weakest at the base (paper: disks 1–2)
    a = ws.design(ws.jacobians(q))
    np.testing.assert_allclose(d, np.linalg.svd(a, compute_uv=False)[..., -1])


def test_hysteresis_keeps_current_disk(poses) -> None:  # type: ignore[no-untyped-def]
    seg, params, q = poses
    ws = WrenchSolver(params, seg.disk_positions, {"hysteresis": 0.5})
    jac = ws.jacobians(q)
    f = np.array([[20.0, -15.0, 0.0]] * N_POSES)
    k4 = truth(params, q, np.full(N_POSES, seg.disk_positions[3]), f)
    k5 = truth(params, q, np.full(N_POSES, seg.disk_positions[4]), f)
    assert (ws.localize(k4, jac).disk == 4).all()
    mixed = ws.localize(0.55 * k4 + 0.45 * k5, jac)  # disk 5 may fit a little better now
    assert (mixed.disk == 4).all()
    assert (ws.localize(k5, jac).disk == 5).all()  # a clear change switches


def test_tracking_window_solves_fewer_qps_and_finds_the_same_contact(poses) -> None:  # type: ignore[no-untyped-def]
    """track_window = 1: after a full sweep only the held disk and its neighbours are solved,
    with the full sweep's disk and force; after a jump beyond the window the window walks to
    the new disk, one disk a call (or a full sweep finds it, every full_sweep_every calls)."""
    seg, params, q = poses
    full = WrenchSolver(params, seg.disk_positions)
    tracked = WrenchSolver(params, seg.disk_positions, {"track_window": 1, "full_sweep_every": 5})
    sizes: list[int] = []
    solve = tracked._solve_batch

    def counting(qps, a, r, *rest):  # type: ignore[no-untyped-def]
        sizes.append(len(qps))
        return solve(qps, a, r, *rest)

    tracked._solve_batch = counting  # type: ignore[method-assign]
    jac = full.jacobians(q)
    f = np.array([[20.0, -15.0, 0.0]] * N_POSES)
    k5 = truth(params, q, np.full(N_POSES, seg.disk_positions[4]), f)
    for _ in range(5):  # calls 0 (full sweep), 1–4 (windows)
        loc, ref = tracked.localize(k5, jac), full.localize(k5, jac)
        np.testing.assert_array_equal(loc.disk, ref.disk)
        np.testing.assert_allclose(loc.wrench, ref.wrench, rtol=1e-9, atol=1e-9)
        assert np.isfinite(loc.margin).all()
    d = len(seg.disk_positions)
    held = np.minimum(ref.disk - 1, d - 1)  # candidate index of each row's disk
    window = sum(min(i + 1, d - 1) - max(i - 1, 0) + 1 for i in held)
    assert sizes == [N_POSES * d] + [window] * 4  # D QPs per row once, then ≤ 3
    tracked.localize(k5, jac)  # call 5: a full sweep (5 % 5 == 0), disk 5 held again
    k2 = truth(params, q, np.full(N_POSES, seg.disk_positions[1]), f)  # disk 2: outside
    ref2 = full.localize(k2, jac)
    step = tracked.localize(k2, jac)  # call 6: the window around disk 5 cannot name disk 2
    assert ((step.disk >= 4) & (step.disk <= 6)).all()
    for _ in range(3):  # calls 7–9: the window walks toward the better fit, a disk a call
        found = tracked.localize(k2, jac)
    np.testing.assert_array_equal(found.disk, ref2.disk)  # 3 disks away: found by call 8
    assert (ref2.disk == 2).mean() >= 0.8


def test_config_errors(poses) -> None:  # type: ignore[no-untyped-def]
    seg, params, _ = poses
    with pytest.raises(EstimatorConfigError, match="disk 9 does not exist"):
        WrenchSolver(params, seg.disk_positions, {"candidate_disks": (3, 9)})
    with pytest.raises(EstimatorConfigError, match="unobservable"):
        WrenchSolver(params, seg.disk_positions, {"contact": "normal", "normal": (0, 0, 1.0)})
    with pytest.raises(EstimatorConfigError, match="unit vector"):
        WrenchSolver(params, seg.disk_positions, {"contact": "normal", "normal": (2, 0, 0)})


def test_box_qp2_equals_proxsuite_on_random_problems() -> None:
    """The exact two-variable box solver against proxsuite: 500 random SPD problems (condition
    numbers up to ~1e6), optima inside, on an edge and in a corner of the box."""
    import proxsuite

    from crguard.estimators.wrench import _box_qp2

    rng = np.random.default_rng(11)
    k = 500
    rot = rng.normal(size=(k, 2, 2))
    u, _ = np.linalg.qr(rot)
    eig = 10.0 ** rng.uniform(-3, 3, size=(k, 2))
    h = u @ (eig[..., None] * np.swapaxes(u, -1, -2))
    b = rng.normal(scale=30.0, size=(k, 2)) * eig.max(-1, keepdims=True)
    lb, ub = np.array([-10.0, -5.0]), np.array([10.0, 5.0])
    lam, usable = _box_qp2(h, b, lb, ub)
    assert usable.all()
    for i in range(k):
        qp = proxsuite.proxqp.dense.QP(2, 0, 0, True)
        qp.settings.eps_abs, qp.settings.eps_rel = 1e-12, 0.0
        qp.init(h[i], -b[i], None, None, None, None, None, lb, ub)
        qp.solve()
        x = qp.results.x
        unc = np.linalg.solve(h[i], b[i])
        if ((unc >= lb) & (unc <= ub)).all():
            continue  # the solver is only called for an infeasible unconstrained optimum

        def cost(v: np.ndarray, i: int = i) -> float:
            return float(0.5 * v @ h[i] @ v - b[i] @ v)

        assert cost(lam[i]) <= cost(x) + 1e-9 * max(1.0, abs(cost(x))), i
        np.testing.assert_allclose(lam[i], x, atol=1e-5 * 10.0)


def test_point_solve_equals_proxsuite_on_random_designs(poses) -> None:  # type: ignore[no-untyped-def]
    """The point contact's solve (Cramer's rule, box edges, proxsuite only for a degenerate
    design) against proxsuite's dense QP on 400 random designs A (n × 2, condition numbers
    up to ~1e4) and targets r (optima inside, on an edge, in a corner of the box), and with
    ε = 0 on a design with a zero column (unobservable f_y), which proxsuite solves. The
    fit residual is ‖Aλ − r‖."""
    import proxsuite

    seg, params, _ = poses
    rng = np.random.default_rng(3)
    n, k, bound = params.n_coords, 400, 40.0
    ws = WrenchSolver(seg.params, seg.disk_positions, {"force_bound_n": bound})
    a = rng.normal(size=(k, n, 2)) * 10.0 ** rng.uniform(-2, 0, size=(k, 1, 2))
    r = np.einsum("knm,km->kn", a, rng.normal(scale=30.0, size=(k, 2)))
    r += rng.normal(scale=0.05, size=(k, n))
    qps = [ws._new_qp() for _ in range(k)]
    lam, res, ok = ws._solve_point(qps, a, r, None)
    assert ok.all() and ws.qp_solves == 0 and 0 < ws.box_solves < k
    eps = ws.config.regularization
    for i in range(k):
        qp = proxsuite.proxqp.dense.QP(2, 0, 0, True)
        qp.settings.eps_abs = 1e-12
        qp.settings.eps_rel = 0.0
        h = a[i].T @ a[i] + eps * np.eye(2)
        qp.init(h, -(a[i].T @ r[i]), None, None, None, None, None, ws.lb, ws.ub)
        qp.solve()
        np.testing.assert_allclose(lam[i], qp.results.x, rtol=1e-6, atol=1e-6 * bound)
        np.testing.assert_allclose(res[i], np.linalg.norm(a[i] @ lam[i] - r[i]), rtol=1e-12)

    singular = WrenchSolver(seg.params, seg.disk_positions, {"force_bound_n": bound,
                                                        "regularization": 0.0})
    a0 = a[:1].copy()
    a0[0, :, 1] = 0.0
    lam0, _, ok0 = singular._solve_point([singular._new_qp()], a0, r[:1], None)
    assert ok0.all() and singular.qp_solves == 1
    ls = np.clip(np.linalg.lstsq(a0[0][:, :1], r[0], rcond=None)[0][0], -bound, bound)
    np.testing.assert_allclose(lam0[0, 0], ls, rtol=1e-6, atol=1e-6)
    assert abs(lam0[0, 1]) <= bound


def test_lambda_min_closed_form() -> None:
    from crguard.estimators.wrench import _lambda_min

    rng = np.random.default_rng(4)
    m = rng.normal(size=(200, 2, 2))
    h = m @ np.swapaxes(m, -1, -2)
    np.testing.assert_allclose(_lambda_min(h), np.linalg.eigvalsh(h)[:, 0], rtol=1e-9,
                               atol=1e-12)
    h3 = rng.normal(size=(5, 3, 3))
    h3 = h3 @ np.swapaxes(h3, -1, -2)
    np.testing.assert_allclose(_lambda_min(h3), np.linalg.eigvalsh(h3)[:, 0])
