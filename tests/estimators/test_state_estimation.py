"""Kalman state estimator: sensor-level noise, fusion of fine capstan angles with strings."""

from __future__ import annotations

import math

import pytest
import torch

from crguard.estimators.base import EstimatorConfigError
from crguard.estimators.config import StateEstimatorConfig
from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.state_estimation import KalmanStateEstimator, measurement_covariance

from .conftest import ReplayTerms, backward_velocity

STRING_STD = 1e-4  # m: the AM4096-based string encoders' mean error (paper)
RAD_PER_COUNT = 2 * math.pi / (4096 * 124)  # motor encoder count at the capstan


@pytest.fixture(scope="module")
def sensed(distal, issue_run):  # type: ignore[no-untyped-def]
    """Readings with Gaussian string noise and motor angles quantized to one count, and the
    least-squares shape solved from them."""
    a = torch.as_tensor(distal.sensor.matrix)
    z = issue_run.q @ a.T
    gen = torch.Generator().manual_seed(3)
    z[..., :4] += STRING_STD * torch.randn(z[..., :4].shape, generator=gen, dtype=torch.float64)
    z[..., 4:] = torch.round(z[..., 4:] / RAD_PER_COUNT) * RAD_PER_COUNT
    return a, z, distal.sensor.solve(z)


def run(est: MomentumObserver, q: torch.Tensor, issue_run) -> torch.Tensor:  # type: ignore[no-untyped-def]
    return torch.stack([est.step(float(t), q[k], issue_run.tau[k]).force.clone()
                        for k, t in enumerate(issue_run.t)])[:, 0]


def test_gmo_on_sensor_fusion(distal, issue_run, sensed) -> None:  # type: ignore[no-untyped-def]
    """Noise at the sensors (0.1 mm strings, 1-count motors): the GMO on the filter gets the
    force within 10 % 0.25 s after onset; on the shape solve + backward difference it fails."""
    a, _, q_ls = sensed
    kf = KalmanStateEstimator(distal.params, {"noise": {"string_std_m": STRING_STD}},
                              sensing_matrix=a)
    fused = run(MomentumObserver(distal.params, {"gain_per_s": 20.0},
                                 velocity=kf.as_velocity_source()), q_ls, issue_run)
    plain_est = MomentumObserver(distal.params, {"gain_per_s": 20.0})
    plain_est._terms = ReplayTerms(distal.params, q_ls, backward_velocity(q_ls, 1e-3),
                                   issue_run.tau)
    plain = run(plain_est, q_ls, issue_run)
    k = 300  # t = 0.75 s
    kappa = issue_run.kappa[k, 0]
    e_fused = float((fused[k] - kappa).norm() / kappa.norm())
    e_plain = float((plain[k] - kappa).norm() / kappa.norm())
    print(f"sensor noise: GMO error at 0.75 s, EKF {e_fused:.1%}, backward {e_plain:.1%}")
    assert e_fused < 0.10
    assert e_plain > 3 * e_fused


def test_filter_beats_shape_solve(distal, issue_run, sensed) -> None:  # type: ignore[no-untyped-def]
    """The filtered shape and velocity are closer to the truth than the raw solve and its
    backward difference."""
    a, z, q_ls = sensed
    kf = KalmanStateEstimator(distal.params, {"noise": {"string_std_m": STRING_STD}},
                              sensing_matrix=a)
    q_hat, qd_hat = [], []
    for k in range(len(issue_run.t)):
        est = kf.step(z[k], issue_run.tau[k])
        q_hat.append(est.q.clone())
        qd_hat.append(est.qd.clone())
    tail = slice(100, None)
    q_hat_t = torch.stack(q_hat)[tail]
    qd_hat_t = torch.stack(qd_hat)[tail]
    qd_bd = ((q_ls[1:] - q_ls[:-1]) / 1e-3)[99:]
    err = lambda x, y: float((x - y).pow(2).mean().sqrt())  # noqa: E731
    assert err(q_hat_t, issue_run.q[tail]) < 0.75 * err(q_ls[tail], issue_run.q[tail])
    assert err(qd_hat_t, issue_run.qd[tail]) < 0.2 * err(qd_bd, issue_run.qd[tail])


def test_measurement_noise_at_the_sensors() -> None:
    cfg = StateEstimatorConfig(noise={"string_std_m": 2e-4, "motor_counts": 2.0})
    a = torch.eye(6, dtype=torch.float64)[None]
    r = measurement_covariance(cfg, a, 4, 6, torch.float64, torch.device("cpu"))[0]
    assert float(r[0, 0]) == pytest.approx(4e-8)
    assert float(r[5, 5]) == pytest.approx((2 * RAD_PER_COUNT) ** 2 / 12)


def test_config_errors(distal) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(EstimatorConfigError, match="modal_std_per_m"):
        KalmanStateEstimator(distal.params)
    bad = torch.as_tensor(distal.sensor.matrix).clone()
    bad[1] = bad[0]
    with pytest.raises(EstimatorConfigError, match="rank deficient"):
        KalmanStateEstimator(distal.params, sensing_matrix=bad)


_FILTER_STATE = ("_x", "_cov", "_qd", "_mass_inv", "_beta", "_has_terms", "_started",
                 "_cycles", "_fault")


def test_numpy_update_matches_torch_path(robot) -> None:  # type: ignore[no-untyped-def]
    """The CPU (numpy) update and the batched torch update agree step by step over a long
    random run of both reference segments (model terms at random states, restarts, non-finite
    readings and torques, a non-finite model term): flags (fault, ready, started, cycle counts)
    exactly, also free-running; M⁻¹ to 1e-10; the state and covariance to rounding.

    Each step starts both from the torch path's state, since the filter amplifies rounding:
    in the first cycles after a (re)start the Joseph-form covariance update cancels terms of
    size P against a result of size R (condition up to 1e12). Measured worst per step here:
    7e-8 relative (median 4e-10); the torch path against itself with only ``(F P) Fᵀ`` taken
    as ``F (P Fᵀ)``: 9e-8 (median 2e-9), and a one-ulp change of M⁻¹ moves its free-running x
    by 3e-8 within 100 cycles. So 1e-6 bounds rounding, not a different filter (a wrong sign
    or block is off by 1e-3 or more). The estimate stays a view of the filter's buffers."""
    from crguard.estimators.model_terms import observer_terms

    names = ["proximal", "distal"]
    params = robot.stacked_params(names)
    a = torch.stack([torch.as_tensor(robot.segments[s].sensor.matrix) for s in names])
    fast = KalmanStateEstimator(params, sensing_matrix=a)
    ref = KalmanStateEstimator(params, sensing_matrix=a, backend="torch")
    free = KalmanStateEstimator(params, sensing_matrix=a)  # never synchronized: flags only
    assert (fast.backend, ref.backend) == ("numpy", "torch")
    gen = torch.Generator().manual_seed(11)
    n, steps = params.n_coords, 3000

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, dtype=torch.float64)

    # model terms at random states, a different one every cycle (harsher than the loop's)
    with torch.no_grad():
        terms = [observer_terms(params, 0.3 * randn(2, n), 0.1 * randn(2, n), randn(2, 2))
                 for _ in range(24)]
    q_true, qd_true = 0.3 * randn(2, n), torch.zeros(2, n, dtype=torch.float64)
    worst: dict[str, float] = {}

    def check(name: str, x: torch.Tensor, y: torch.Tensor) -> None:
        scale = float(y.abs().max())
        err = float((x - y).abs().max()) / scale if scale > 0 else float((x - y).abs().max())
        worst[name] = max(worst.get(name, 0.0), err)

    first = fast.update(fast.readings(q_true), torch.zeros(2, 2, dtype=torch.float64))
    faults = settled = 0
    for k in range(steps):
        qd_true = 0.98 * qd_true + 2e-3 * randn(2, n)
        q_true = q_true + 1e-3 * qd_true
        z = ref.readings(q_true) + 1e-5 * randn(2, a.shape[1])
        tau = randn(2, 2)
        if k % 97 == 5:
            z[0, 2] = math.nan
        if k % 131 == 7:
            tau[1, 0] = math.inf
        if k % 211 == 9:
            z[:, 0] = -math.inf
        if k % 500 == 250:
            for kf in (fast, ref, free):
                kf.restart(torch.tensor([k % 1000 == 250, True]))
        for name in _FILTER_STATE:
            getattr(fast, name).copy_(getattr(ref, name))
        e_fast, e_ref = fast.update(z, tau), ref.update(z, tau)
        free.update(z, tau)
        for name in ("q", "qd", "momentum", "force"):
            check(name, getattr(e_fast, name), getattr(e_ref, name))
        for i in range(3):
            for j in range(3):
                blk = (slice(None), slice(i * n, (i + 1) * n), slice(j * n, (j + 1) * n))
                check(f"cov{i}{j}", fast._cov[blk], ref._cov[blk])
        for kf in (fast, free):
            assert torch.equal(kf._fault, ref._fault) and torch.equal(kf.ready, ref.ready)
            assert torch.equal(kf._cycles, ref._cycles) and torch.equal(kf._started,
                                                                         ref._started)
        faults += int(e_ref.fault.sum())
        settled += int(ref.ready.sum())
        t = terms[k % len(terms)]
        beta = t.beta.clone()
        if k % 733 == 100:
            beta[1, 3] = math.nan  # a broken model term: the next update of row 1 is not finite
        for kf in (fast, ref, free):
            kf.observe_terms(t.mass, beta)
        check("mass_inv", fast._mass_inv, ref._mass_inv)
        assert torch.equal(fast._has_terms, ref._has_terms)
        assert e_fast.q.data_ptr() == first.q.data_ptr()
    print("numpy vs torch update, worst relative difference per step:",
          {k: f"{v:.1e}" for k, v in worst.items()})
    assert faults > 50 and settled > steps // 2  # faults seen, and rows settled (ready) often
    assert worst.pop("mass_inv") < 1e-10
    assert max(worst.values()) < 1e-6


def test_backend_choice_errors(distal) -> None:  # type: ignore[no-untyped-def]
    a = torch.as_tensor(distal.sensor.matrix)
    with pytest.raises(EstimatorConfigError, match="backend"):
        KalmanStateEstimator(distal.params, sensing_matrix=a, backend="jax")  # type: ignore[arg-type]
