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
