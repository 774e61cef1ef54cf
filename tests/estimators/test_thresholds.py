"""Thresholds from state uncertainty (docs/model.md §11) and the detection logic."""

from __future__ import annotations

import math

import pytest
import torch

from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.jfd import RigidBodyModel
from crguard.estimators.thresholds import (
    ThresholdDetector,
    residual_sensitivity,
    residual_sensitivity_fd,
    steady_residual,
)

from .conftest import ReplayTerms


@pytest.fixture(scope="module")
def states():  # type: ignore[no-untyped-def]
    gen = torch.Generator().manual_seed(0)
    r = lambda *s: torch.rand(*s, generator=gen, dtype=torch.float64) - 0.5  # noqa: E731
    return 2 * r(2, 6), 4 * r(2, 6), 40 * r(2, 6), 2 * r(2, 2)


def test_sensitivity_matches_finite_differences(distal, states) -> None:  # type: ignore[no-untyped-def]
    q, qd, qdd, tau = states
    p = distal.params
    sens = residual_sensitivity(p, q, qd, qdd, tau)
    x = torch.cat([q, qd, qdd], -1)
    eye = torch.eye(18, dtype=torch.float64)
    h = 1e-6

    def f(xx):  # type: ignore[no-untyped-def]
        return steady_residual(p, xx[:, :6], xx[:, 6:12], xx[:, 12:], tau)

    fd = torch.stack([(f(x + h * eye[j]) - f(x - h * eye[j])) / (2 * h) for j in range(18)], -1)
    assert float((sens - fd).abs().max() / sens.abs().max()) < 1e-6
    # the mass matrix block: ∂r/∂q̈ = M
    torch.testing.assert_close(sens[..., 12:], distal.mass_matrix(q), rtol=1e-10, atol=1e-12)


def test_central_differences_through_a_model_give_the_forward_mode_sensitivity(
        distal, states) -> None:  # type: ignore[no-untyped-def]
    """The replay's compiled path (a rigid-body model without forward mode): its sensitivity
    and thresholds against the forward-mode ones, at moving states of both segments' size."""
    q, qd, qdd, tau = states
    p = distal.params
    model = RigidBodyModel(p, 64)  # eager, rows in any number: the compiled one's interface
    want = residual_sensitivity(p, q, qd, qdd, tau)
    got = residual_sensitivity_fd(p, model, q, qd, qdd, tau)
    assert float((got - want).abs().max() / want.abs().max()) < 1e-7
    torch.testing.assert_close(got[..., 12:], want[..., 12:], rtol=1e-12, atol=0.0)
    det = ThresholdDetector(p)
    torch.testing.assert_close(det.thresholds(q, qd, qdd, tau, model),
                               det.thresholds(q, qd, qdd, tau), rtol=1e-7, atol=0.0)


def test_threshold_bounds_a_state_error(distal, states) -> None:  # type: ignore[no-untyped-def]
    """A 2 % state error moves the residual by no more than the threshold's model part."""
    q, qd, qdd, tau = states
    det = ThresholdDetector(distal.params, {"state_error_fraction": (0.02, 0.02, 0.02),
                                            "state_error_floor": (0.0, 0.0, 0.0),
                                            "residual_noise": 0.0})
    thr = det.thresholds(q, qd, qdd, tau)
    p = distal.params
    base = steady_residual(p, q, qd, qdd, tau)
    worst = torch.zeros_like(base)
    gen = torch.Generator().manual_seed(5)
    for _ in range(8):  # random sign patterns of the 2 % error
        s = torch.randint(0, 2, (3, 2, 6), generator=gen).to(torch.float64) * 2 - 1
        moved = steady_residual(p, q * (1 + 0.02 * s[0]), qd * (1 + 0.02 * s[1]),
                                qdd * (1 + 0.02 * s[2]), tau)
        worst = torch.maximum(worst, (moved - base).abs())
    assert (worst <= 1.05 * thr).all()
    assert (worst >= 0.05 * thr).any()  # and the bound is not vacuous


def test_consecutive_and_release(distal) -> None:  # type: ignore[no-untyped-def]
    det = ThresholdDetector(distal.params, {"consecutive": 3, "release": 2})
    thr = torch.ones(1, 6, dtype=torch.float64)
    seq = [0, 2, 2, 2, 2, 0, 2, 0, 0, 0]
    got = []
    for v in seq:
        r = torch.zeros(1, 6, dtype=torch.float64)
        r[0, 3] = v
        d = det.update(r, thr)
        got.append(bool(d.detected[0]))
    assert got == [False, False, False, True, True, True, True, True, False, False]
    assert float(d.margin[0]) == pytest.approx(-1.0)


def test_detection_copes_with_reset_dips(distal, issue_run) -> None:  # type: ignore[no-untyped-def]
    """reset(n_w) drops the residual to zero every n_w cycles; a release time longer than the
    re-convergence to the threshold keeps the contact declared, release = 1 does not."""
    est = MomentumObserver(distal.params, {"gain_per_s": 20.0, "window": {"kind": "reset",
                           "n_w": 100}, "velocity": {"source": "given"}})
    est._terms = ReplayTerms(distal.params, issue_run.q, issue_run.qd, issue_run.tau)
    thr = 0.2 * issue_run.kappa[-1].abs() + 1e-3
    holding = ThresholdDetector(distal.params, {"release": 25})
    naive = ThresholdDetector(distal.params, {"release": 1})
    hold_seq, naive_seq = [], []
    for k, t in enumerate(issue_run.t):
        r = est.step(float(t), issue_run.q[k], issue_run.tau[k], qd=issue_run.qd[k]).force
        hold_seq.append(bool(holding.update(r, thr).detected[0]))
        naive_seq.append(bool(naive.update(r, thr).detected[0]))
    onset = 50
    assert not any(hold_seq[:onset])
    assert all(hold_seq[onset + 30:])  # detected within 30 ms and held through resets
    assert not all(naive_seq[onset + 30:])  # the dips would have ended the contact


def _heavier(params, factor: float):  # type: ignore[no-untyped-def]
    """The same segment with every mass and inertia scaled by ``factor`` (M and C scale with
    it; stiffness, damping and actuation do not)."""
    import dataclasses

    return dataclasses.replace(
        params, node_inertia=params.node_inertia * factor, node_mass=params.node_mass * factor,
        node_mass_com=params.node_mass_com * factor,
        actuator_mass=params.actuator_mass * factor)


def test_inertia_response_predicts_the_residual_of_a_heavier_moving_robot(distal) -> None:  # type: ignore[no-untyped-def]
    """A plant 10 % heavier than its model (no gravity, no friction, so inertia is the only
    error), driven through a 1.5 Hz capstan swing of ±1 N·m: the observer's contact-free residual is
    −0.1 times the inertia response to within 1 % (the plant's RK4 against the observer's
    trapezoid), and the
    threshold with ``inertia: 0.1`` covers it where the floor alone does not."""
    import dataclasses

    import numpy as np

    from crguard.estimators.config import ModelUncertainty
    from crguard.estimators.thresholds import model_error_threshold
    from crguard.segments.simulate import simulate_rk4

    f, dt, steps = 0.1, 1e-3, 1200
    model = dataclasses.replace(distal.params,
                                gravity_base=torch.zeros_like(distal.params.gravity_base))
    plant = _heavier(model, 1.0 + f)
    n = model.n_coords
    amp = torch.tensor([[1.0, -1.0]], dtype=torch.float64)

    def torque(t: float) -> torch.Tensor:
        return amp * math.sin(2 * math.pi * 1.5 * t)

    zero = torch.zeros(1, n, dtype=torch.float64)
    traj = simulate_rk4(plant, zero, zero, dt, steps, torque=torque, with_friction=False)
    est = MomentumObserver(model, {"gain_per_s": 20.0, "velocity": {"source": "given"},
                                   "include_friction": False, "dt_s": dt,
                                   "residual_filter": {"order": 2, "time_constant_s": 0.015}})
    torch_path = MomentumObserver(model, est.config)
    torch_path.numpy_update = None  # the torch update, which CUDA runs
    r = np.zeros((steps, n))
    m = np.zeros((steps, n))
    m_torch = np.zeros((steps, n))
    for obs in (est, torch_path):
        obs.track_inertia()
    for k in range(steps):
        t = k * dt
        r[k] = est.step(t, traj.q[k], torque(t), qd=traj.qd[k]).force[0].numpy()
        torch_path.step(t, traj.q[k], torque(t), qd=traj.qd[k])
        resp, resp_t = est.inertia_response(), torch_path.inertia_response()
        assert resp is not None and resp_t is not None
        m[k], m_torch[k] = resp[0], resp_t[0]
    np.testing.assert_allclose(m_torch, m, rtol=1e-9, atol=1e-12)
    late = slice(200, None)  # after the observer's settling (1/K_o = 50 ms)
    scale = np.abs(r[late]).max()
    assert scale > 0.2  # the inertia error alone leaves well over the 0.1 N·m² floor
    # a robot heavier than its model leaves −f·m (the model's p falls short of the robot's)
    assert np.abs(r[late] + f * m[late]).max() < 0.01 * scale
    floor = np.full(n, 0.1)
    zeros = np.zeros((steps, n))
    unc = ModelUncertainty(inertia=f)
    without = model_error_threshold(floor, ModelUncertainty(), zeros, zeros, zeros)
    with_term = model_error_threshold(floor, unc, zeros, zeros, zeros, inertia=m)
    assert (np.abs(r[late]) > without[late]).any()
    assert (np.abs(r[late]) <= with_term[late] + 0.02 * scale).all()


def test_inertia_response_of_a_resting_robot_is_zero(distal) -> None:  # type: ignore[no-untyped-def]
    """Holding still (q̇ = 0), ``p`` and ``Cᵀq̇`` are zero: no inertia term, and rows the
    observer has not started hold zero."""
    import numpy as np

    from crguard.estimators.thresholds import InertiaResponse

    resp = InertiaResponse(np.full(3, 20.0), 1e-3, 2, filter_order=2, filter_a=0.06)
    zero = np.zeros((2, 3))
    for _ in range(5):
        out = resp.update(zero, zero, np.array([True, True]))
    assert not out.any()
    p = np.ones((2, 3))
    resp.update(p, zero, np.array([True, False]))
    assert resp.m[0].any() and not resp.m[1].any() and not resp.response[1].any()


def test_a_lagged_stiffness_bound_holds_the_residual_of_a_released_stiffer_robot(distal) -> None:  # type: ignore[no-untyped-def]
    """A plant 10 % stiffer than its model (no gravity, no friction: the stiffness is the only
    error), bent by a capstan torque and released at 0.4 s: it swings back through straight
    while the observer's residual lags the error ``ΔK q``. The bound ``0.1 |Kq|`` taken at
    each instant is crossed at the swing's zero crossings; the same bound through the
    observer's own lag (``ResidualLag``) holds the residual throughout."""
    import dataclasses

    import numpy as np

    from crguard.segments.simulate import simulate_rk4

    f, dt, steps = 0.1, 1e-3, 900
    model = dataclasses.replace(distal.params,
                                gravity_base=torch.zeros_like(distal.params.gravity_base))
    plant = dataclasses.replace(model, stiffness=model.stiffness * (1.0 + f))
    n = model.n_coords
    hold = torch.tensor([[0.8, -0.8]], dtype=torch.float64)

    def torque(t: float) -> torch.Tensor:
        return hold * min(t / 0.2, 1.0) if t < 0.4 else hold * 0.0

    zero = torch.zeros(1, n, dtype=torch.float64)
    traj = simulate_rk4(plant, zero, zero, dt, steps, torque=torque, with_friction=False)
    est = MomentumObserver(model, {"gain_per_s": 20.0, "velocity": {"source": "given"},
                                   "include_friction": False, "dt_s": dt, "compile": False,
                                   "residual_filter": {"order": 2, "time_constant_s": 0.015}})
    lag = est.residual_lag()
    r = np.zeros((steps, n))
    now = np.zeros((steps, n))
    lagged = np.zeros((steps, n))
    for k in range(steps):
        t = k * dt
        r[k] = est.step(t, traj.q[k], torque(t), qd=traj.qd[k]).force[0].numpy()
        terms = est.model_terms()
        assert terms is not None
        kq = np.abs(terms.stiffness.numpy())
        now[k] = f * kq[0]
        lagged[k] = f * lag.update(kq)[0]
    scale = np.abs(r).max()
    assert scale > 0.1  # the error leaves a residual the size of a contact's
    # the instantaneous bound is crossed after the release, by a good part of the residual
    assert (np.abs(r) - now).max() > 0.2 * scale
    # the lagged one holds (to the difference of the plant's RK4 from the observer's trapezoid)
    assert (np.abs(r) - lagged).max() < 0.02 * scale
