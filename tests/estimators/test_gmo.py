"""Momentum observer physics on the simulated reference distal segment (docs/model.md §8)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from crguard.estimators.base import EstimatorConfigError
from crguard.estimators.config import GmoConfig
from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.offline.scenarios import ContactRun, uniform_noise

from .conftest import ReplayTerms, backward_velocity

DT = 1e-3


def run_gmo(est: MomentumObserver, run: ContactRun, q: torch.Tensor | None = None,
            given_qd: bool = True) -> torch.Tensor:
    """Residuals (T, P, n) over the run; P copies of the run's single batch row."""
    p = est.n_segments
    q = run.q.expand(-1, p, -1) if q is None else q
    out = torch.empty(len(run.t), p, run.q.shape[-1], dtype=torch.float64)
    for k, t in enumerate(run.t):
        qd = run.qd[k].expand(p, -1) if given_qd else None
        out[k] = est.step(float(t), q[k], run.tau[k].expand(p, -1), qd=qd).force
    return out


def at(run: ContactRun, t: float) -> int:
    return int(round((t - run.t[0]) / DT))


@pytest.fixture(scope="module")
def exact_none(distal, issue_run):  # type: ignore[no-untyped-def]
    est = MomentumObserver(distal.params, {"gain_per_s": 20.0, "velocity": {"source": "given"}})
    return run_gmo(est, issue_run)[:, 0]


def test_first_order_step_response(exact_none, issue_run) -> None:  # type: ignore[no-untyped-def]
    """63 % of the true κ at 1/K_o (±5 %), within 1 % after 5/K_o, ~0 before contact."""
    kappa = issue_run.kappa[:, 0]
    k1 = at(issue_run, 0.5 + 1 / 20.0)
    ratio = exact_none[k1] / kappa[k1]
    target = 1 - math.exp(-1)
    assert torch.all((ratio - target).abs() < 0.05 * target), ratio
    k5 = at(issue_run, 0.5 + 5 / 20.0)
    assert (exact_none[k5] - kappa[k5]).norm() / kappa[k5].norm() < 0.01
    before = exact_none[: at(issue_run, 0.499)]
    assert before.norm(dim=-1).max() < 0.01 * kappa[k5].norm()


def test_reset_window_dips_and_reconverges(distal, issue_run) -> None:  # type: ignore[no-untyped-def]
    """reset(n_w): r drops to 0 every n_w cycles and re-converges as 1 − (1 − K_o dt)^m."""
    k_o, n_w = 20.0, 100
    est = MomentumObserver(distal.params, {"gain_per_s": k_o, "window": {"kind": "reset",
                           "n_w": n_w}, "velocity": {"source": "given"}})
    est._terms = ReplayTerms(distal.params, issue_run.q, issue_run.qd, issue_run.tau)
    r = run_gmo(est, issue_run)[:, 0]
    kappa = issue_run.kappa[:, 0]
    # the observer starts at sample 0 (count 1), so resets hit at samples n_w, 2 n_w, …
    for reset_k in (100, 200):
        assert r[reset_k].norm() < 1e-9
        m = 60
        expected = 1 - (1 - k_o * DT) ** m
        got = (r[reset_k + m] @ kappa[reset_k + m]) / kappa[reset_k + m].norm() ** 2
        assert abs(got - expected) < 0.03 * expected, (got, expected)


def test_sliding_window_dc_gain(distal, issue_run) -> None:  # type: ignore[no-untyped-def]
    """sliding(n_w): a constant contact is seen with gain K_o T_w / (1 + K_o T_w)."""
    k_o, n_w = 50.0, 50
    est = MomentumObserver(distal.params, {"gain_per_s": k_o, "window": {"kind": "sliding",
                           "n_w": n_w}, "velocity": {"source": "given"}})
    est._terms = ReplayTerms(distal.params, issue_run.q, issue_run.qd, issue_run.tau)
    r = run_gmo(est, issue_run)[:, 0]
    kappa = issue_run.kappa[:, 0]
    t_w = n_w * DT
    gain = k_o * t_w / (1 + k_o * t_w)
    tail = slice(at(issue_run, 0.70), at(issue_run, 0.76))
    got = (r[tail] * kappa[tail]).sum(-1) / (kappa[tail] ** 2).sum(-1)
    assert abs(float(got.mean()) - gain) < 0.02 * gain, (float(got.mean()), gain)


def test_noise_needs_model_based_velocity(robot, issue_run) -> None:  # type: ignore[no-untyped-def]
    """Issue 3: 1 kHz, 0.001 (1/m) p-p uniform noise on q, force 0.25 s after onset (one noise
    seed here; the noise study reports more).

    The GMO on the Kalman state estimator is within 10 %; on a plain backward difference it is
    far off (the figure is printed for the docs)."""
    seeds = 1
    gen = torch.Generator().manual_seed(1234)
    shape = (len(issue_run.t), seeds, 6)
    q_noisy = issue_run.q.expand(shape) + uniform_noise(shape, 1e-3, gen)
    k = at(issue_run, 0.75)
    kappa = issue_run.kappa[k, 0]
    errors = {}
    for source in ("kalman", "backward"):
        cfg = {"gain_per_s": 20.0, "velocity": {"source": source, "kalman": {
            "noise": {"modal_std_per_m": 1e-3 / math.sqrt(12.0)}}}}
        est = MomentumObserver(robot.segments["distal"].params, cfg)
        if source == "backward":  # its states are known in advance: one batched model call
            est._terms = ReplayTerms(est.params, q_noisy, backward_velocity(q_noisy, DT),
                                     issue_run.tau)
        r = run_gmo(est, issue_run, q=q_noisy, given_qd=False)
        errors[source] = ((r[k] - kappa).norm(dim=-1) / kappa.norm()).tolist()
    print(f"GMO force error 0.25 s after onset, per seed: {errors}")
    assert max(errors["kalman"]) < 0.10
    assert min(errors["backward"]) > 3 * max(errors["kalman"])


def test_gain_validated_against_period() -> None:
    with pytest.raises(ValueError, match="K_o·dt"):
        GmoConfig(gain_per_s=1000.0, dt_s=1e-3)
    with pytest.raises(ValueError, match="shorter than the observer time constant"):
        GmoConfig(gain_per_s=20.0, window={"kind": "reset", "n_w": 10})
    with pytest.raises(EstimatorConfigError, match="3 values for 6"):
        from crguard.segments import load_robot

        from .conftest import ROBOT_FILE

        MomentumObserver(load_robot(ROBOT_FILE).segments["distal"].params,
                         {"gain_per_s": (10.0, 10.0, 10.0)})


def test_known_generalized_force_is_not_reported(distal, issue_run, exact_none) -> None:  # type: ignore[no-untyped-def]
    """A generalized force given as `known` (a coupling term, docs/model.md §12) is part of β: the
    simulated contact passed as known leaves the residual at the numerical floor, while the
    same run without it reports the contact; a non-finite known force is an input fault."""
    est = MomentumObserver(distal.params, {"gain_per_s": 20.0, "velocity": {"source": "given"}})
    kappa = issue_run.kappa[:, 0]
    out = torch.empty_like(kappa)
    for k, t in enumerate(issue_run.t):
        out[k] = est.step(float(t), issue_run.q[k], issue_run.tau[k], qd=issue_run.qd[k],
                          known=issue_run.kappa[k]).force[0]
    k5 = at(issue_run, 0.75)
    assert (exact_none[k5] - kappa[k5]).norm() < 0.01 * kappa[k5].norm()  # reported without
    # removed with: what is left is the trapezoidal β's error on the force step (0.34 %)
    assert out.norm(dim=-1).max() < 5e-3 * kappa[k5].norm()
    assert out[k5:].norm(dim=-1).max() < 1e-3 * kappa[k5].norm()
    bad = torch.full((1, 6), math.nan, dtype=torch.float64)
    res = est.step(float(issue_run.t[-1]) + DT, issue_run.q[-1], issue_run.tau[-1],
                   qd=issue_run.qd[-1], known=bad)
    assert bool(res.fault[0]) and not bool(res.valid[0])
    assert torch.isfinite(res.force).all()


def test_known_force_refused_where_unsupported(distal) -> None:  # type: ignore[no-untyped-def]
    from crguard.estimators.base import Estimator

    class Plain(MomentumObserver):
        accepts_known_force = False

    assert MomentumObserver.accepts_known_force and not Estimator.accepts_known_force
    est = Plain(distal.params, {"velocity": {"source": "given"}})
    z = torch.zeros(1, 6, dtype=torch.float64)
    with pytest.raises(EstimatorConfigError, match="known generalized forces"):
        est.step(0.0, z, torch.zeros(1, 2, dtype=torch.float64), qd=z, known=z)


@pytest.mark.parametrize("window", [{"kind": "none"}, {"kind": "reset", "n_w": 100},
                                    {"kind": "sliding", "n_w": 100}])
@pytest.mark.parametrize("velocity", ["given", "backward"])
@pytest.mark.parametrize("order", [0, 2])
def test_numpy_update_agrees_with_the_torch_update(distal, issue_run, window, velocity, order
                                                   ) -> None:  # type: ignore[no-untyped-def]
    """The CPU's numpy update and the torch update give the same residual, valid and fault
    flags sample by sample, unfiltered and through the residual filter: through a contact,
    known forces on, a NaN sample (one row's restart) and a timing fault (every row's)."""
    cfg = {"gain_per_s": 20.0, "window": window, "velocity": {"source": velocity},
           "residual_filter": {"order": order, "time_constant_s": 0.01}}
    fast = MomentumObserver(distal.params, cfg, batch=3)
    ref = MomentumObserver(distal.params, cfg, batch=3)
    assert fast.numpy_update is not None
    ref.numpy_update = None
    gen = torch.Generator().manual_seed(5)
    steps = len(issue_run.t)
    known = 0.05 * torch.randn(steps, 3, distal.n_coords, generator=gen, dtype=torch.float64)
    scale = issue_run.kappa.abs().max()
    t_shift, peak = 0.0, 0.0
    for k in range(steps):
        q = issue_run.q[k].expand(3, -1).clone()
        qd = issue_run.qd[k].expand(3, -1).clone()
        if k == 120:
            q[1, 2] = math.nan  # row 1 restarts
        if k == 200:
            t_shift = 0.5e-3  # a half-period jump: every row restarts
        t = float(issue_run.t[k]) + t_shift
        tau = issue_run.tau[k].expand(3, -1)
        a = fast.step(t, q, tau, qd=qd, known=known[k])
        b = ref.step(t, q, tau, qd=qd, known=known[k])
        torch.testing.assert_close(a.force, b.force, rtol=1e-12, atol=1e-12 * float(scale))
        assert torch.equal(a.valid, b.valid) and torch.equal(a.fault_code, b.fault_code), k
        peak = max(peak, float(a.force.abs().max()))
        if k in (120, 200):
            assert a.fault.any() and not a.valid[a.fault].any(), k
    assert peak > 0.5 * float(scale)  # it ran into the contact


@pytest.mark.parametrize("order", [1, 2])
def test_residual_filter_step_response(distal, issue_run, order: int) -> None:  # type: ignore[no-untyped-def]
    """The reported residual through `order` low-pass sections of T = 10 ms:

    - is the raw residual convolved with the sections' closed-form discrete impulse response,
      ``a(1 − a)^k`` (one) or ``a²(k + 1)(1 − a)^k`` (two), ``a = 1 − e^{−dt/T}`` (to 1e-9);
    - follows the continuous cascade K_o/(s + K_o) · 1/(Ts + 1)^order on the contact step
      (scipy's step response) within 3 % of |κ| from 5 ms to 100 ms after onset (the discrete
      observer leads it by about a sample);
    - has unit DC gain: within 1 % of κ 0.25 s after onset;
    - leaves the observer's own recursion alone: its raw residual equals the unfiltered one.
    """
    from scipy import signal

    k_o, tc = 20.0, 0.01
    est = MomentumObserver(distal.params, {"gain_per_s": k_o, "velocity": {"source": "given"},
                                           "residual_filter": {"order": order,
                                                               "time_constant_s": tc}})
    plain = MomentumObserver(distal.params, {"gain_per_s": k_o, "velocity": {"source": "given"}})
    kappa = issue_run.kappa[:, 0]
    out, raw = torch.empty_like(kappa), torch.empty_like(kappa)
    for k, t in enumerate(issue_run.t):
        args = (float(t), issue_run.q[k], issue_run.tau[k])
        out[k] = est.step(*args, qd=issue_run.qd[k]).force[0]
        raw[k] = plain.step(*args, qd=issue_run.qd[k]).force[0]
        torch.testing.assert_close(est._r[0], raw[k], rtol=1e-12, atol=1e-12)
    a = 1.0 - math.exp(-DT / tc)
    lags = torch.arange(len(raw), dtype=torch.float64)
    h = a * (1 - a) ** lags if order == 1 else a * a * (lags + 1) * (1 - a) ** lags
    conv = torch.stack([(h[:k + 1].flip(0)[:, None] * raw[:k + 1]).sum(0)
                        for k in range(len(raw))])
    torch.testing.assert_close(out, conv, rtol=0.0, atol=1e-9 * float(kappa.abs().max()))
    den = [1.0 / k_o, 1.0]
    for _ in range(order):
        den = list(np.polymul(den, [tc, 1.0]))
    grid = np.linspace(0.0, 0.1, 1001)  # scipy wants equal steps: 0.1 ms
    _, g_grid = signal.step(signal.lti([1.0], den), T=grid)
    for dt_after in (0.005, 0.01, 0.02, 0.04, 0.06, 0.1):
        k = at(issue_run, 0.5 + dt_after)
        ratio = float((out[k] @ kappa[k]) / (kappa[k] @ kappa[k]))
        gain = float(np.interp(dt_after, grid, g_grid))
        assert abs(ratio - gain) < 0.03, (dt_after, ratio, gain)
    k5 = at(issue_run, 0.75)
    assert (out[k5] - kappa[k5]).norm() / kappa[k5].norm() < 0.01


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    c = float(a @ b) / (float(a.norm()) * float(b.norm()))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _residual(params, issue_run, q: torch.Tensor, cfg: dict) -> torch.Tensor:  # type: ignore[no-untyped-def,type-arg]
    est = MomentumObserver(params, cfg)
    if cfg["velocity"]["source"] == "backward":  # states known in advance: one model call
        est._terms = ReplayTerms(params, q, backward_velocity(q, DT), issue_run.tau)
    return run_gmo(est, issue_run, q=q, given_qd=False)[:, 0]


def test_residual_filter_keeps_the_direction_a_velocity_filter_bends(robot, issue_run
                                                                       ) -> None:  # type: ignore[no-untyped-def]
    """Localization reads the residual's direction. On the contact step (1 kHz, q exact), a
    backward difference with the two-section residual filter (T = 10 ms) points within 2° of
    κ from the moment it reaches 20 % of |κ|: a scalar filter cannot turn it. A Kalman
    velocity whose lag differs per direction can: tuned for 1e-3 (1/m) p-p noise on q, its
    residual first reaches 20 % of |κ| tens of degrees off κ. Both settle within 2 %."""
    params = robot.segments["distal"].params
    kappa = issue_run.kappa[:, 0]
    q = issue_run.q.expand(len(issue_run.t), 1, 6)
    configs = {
        "kalman": {"gain_per_s": 20.0, "velocity": {"source": "kalman", "kalman": {
            "noise": {"modal_std_per_m": 1e-3 / math.sqrt(12.0)}}}},
        "filtered": {"gain_per_s": 20.0, "velocity": {"source": "backward"},
                     "residual_filter": {"order": 2, "time_constant_s": 0.01}},
    }
    k0, k_end, k_settled = at(issue_run, 0.5), at(issue_run, 0.56), at(issue_run, 0.75)
    angles, settled = {}, {}
    for name, cfg in configs.items():
        r = _residual(params, issue_run, q, cfg)
        angles[name] = [_angle_deg(r[k], kappa[k]) for k in range(k0, k_end)
                        if r[k].norm() > 0.2 * kappa[k].norm()]
        settled[name] = float((r[k_settled] - kappa[k_settled]).norm() / kappa[k_settled].norm())
    print(f"first angle kalman {angles['kalman'][0]:.1f}°, filtered "
          f"{angles['filtered'][0]:.1f}° (worst {max(angles['filtered']):.1f}°); settled "
          f"error {settled}")
    assert angles["kalman"][0] > 45.0
    assert max(angles["filtered"]) < 2.0
    assert settled["filtered"] < 0.02 and settled["kalman"] < 0.02


def test_residual_filter_quiets_the_backward_difference(robot, issue_run) -> None:  # type: ignore[no-untyped-def]
    """1e-4 (1/m) p-p uniform noise on q at 1 kHz. At a held pose (the run's first state and
    torques, 0.8 s), the GMO on a backward difference passes the differentiated noise into the
    residual; the two-section filter (T = 10 ms) cuts the residual's noise (its spread about
    its mean after 0.3 s) at least 20-fold (38–53× over four seeds), below the spread of the
    GMO on the Kalman velocity tuned to this noise. Through the contact run, the filtered
    residual settles within 2 % of κ 0.25 s after onset."""
    params = robot.segments["distal"].params
    gen = torch.Generator().manual_seed(1234)
    base = {"gain_per_s": 20.0, "velocity": {"source": "backward"}}
    filtered = {**base, "residual_filter": {"order": 2, "time_constant_s": 0.01}}
    steps = 800
    q_held = issue_run.q[:1].expand(steps, 1, 6) + uniform_noise((steps, 1, 6), 1e-4, gen)
    tau_held = issue_run.tau[:1].expand(steps, 1, 2)
    spread = {}
    kalman = {"gain_per_s": 20.0, "velocity": {"source": "kalman", "kalman": {
        "noise": {"modal_std_per_m": 1e-4 / math.sqrt(12.0)}}}}
    for name, cfg in (("raw", base), ("filtered", filtered), ("kalman", kalman)):
        est = MomentumObserver(params, cfg)
        if name != "kalman":  # states known in advance: one batched model call
            est._terms = ReplayTerms(params, q_held, backward_velocity(q_held, DT), tau_held)
        r = torch.stack([est.step(k * DT, q_held[k], tau_held[k]).force[0].clone()
                         for k in range(steps)])[300:]
        spread[name] = float(r.std(0).norm())
    shape = (len(issue_run.t), 1, 6)
    q = issue_run.q.expand(shape) + uniform_noise(shape, 1e-4, gen)
    r = _residual(params, issue_run, q, filtered)
    kappa = issue_run.kappa[:, 0]
    k = at(issue_run, 0.75)
    err = float((r[k] - kappa[k]).norm() / kappa[k].norm())
    print(f"noise spread at a held pose: raw {spread['raw']:.4f}, filtered "
          f"{spread['filtered']:.4f} N·m² ({spread['raw'] / spread['filtered']:.0f}×), Kalman "
          f"{spread['kalman']:.4f}; settled error {err:.4f}")
    assert spread["filtered"] < spread["raw"] / 20.0
    assert spread["filtered"] < spread["kalman"]
    assert err < 0.02


def test_residual_filter_delay_is_bounded() -> None:
    GmoConfig(residual_filter={"order": 2, "time_constant_s": 0.025})
    with pytest.raises(ValueError, match="time_constant_s"):
        GmoConfig(residual_filter={"order": 2, "time_constant_s": 0.03})
