"""One contract every registered, importable estimator must pass (python-can style).

Built over both reference segments at once (P = 2): shapes, reset, the fail-safe on non-finite
input and on bad timing, and the physics every contact estimator shares — a robot resting at an
equilibrium without contact reads (numerically) zero contact force.
"""

from __future__ import annotations

import math

import pytest
import torch

from crguard.estimators.base import (
    FAULT_INPUT,
    FAULT_TIMING,
    Estimator,
    EstimatorConfigError,
)
from crguard.estimators.registry import available_estimators, importable_estimators

ESTIMATORS = importable_estimators()
SEGMENTS = ["proximal", "distal"]


def test_builtins_are_registered_and_importable() -> None:
    assert {"gmo", "jfd"} <= set(ESTIMATORS)
    assert set(ESTIMATORS) <= set(available_estimators())


@pytest.fixture(params=sorted(ESTIMATORS))
def make(request, robot):  # type: ignore[no-untyped-def]
    cls = ESTIMATORS[request.param]

    def build(**cfg: object) -> Estimator:
        params = robot.stacked_params(SEGMENTS)
        # vertical segments: the straight pose at zero torque is an equilibrium (G(0) = 0)
        params = params.with_gravity(torch.tensor([[0.0, 0.0, -9.81]] * 2, dtype=torch.float64))
        return cls(params, cfg or None, segment_names=SEGMENTS)

    return build


def drive(est: Estimator, steps: int, start: float = 0.0) -> list:
    q = torch.zeros(2, est.n_coords, dtype=torch.float64)
    tau = torch.zeros(2, 2, dtype=torch.float64)
    out = []
    for k in range(steps):
        res = est.step(start + k * est.dt, q, tau)
        out.append((res.force.clone(), res.valid.clone(), res.fault.clone(),
                    res.fault_code.clone()))
    return out


def test_rest_at_equilibrium_reads_no_contact(make) -> None:  # type: ignore[no-untyped-def]
    est = make()
    for force, _, fault, _ in drive(est, 8):
        assert not fault.any()
        assert float(force.abs().max()) < 1e-9


def test_shapes_and_subclass(make) -> None:  # type: ignore[no-untyped-def]
    est = make()
    assert isinstance(est, Estimator) and est.name
    res = est.step(0.0, torch.zeros(2, est.n_coords), torch.zeros(2, 2))
    assert res.force.shape == (2, est.n_coords) and res.valid.shape == (2,)
    with pytest.raises(EstimatorConfigError, match="expected"):
        est.step(1e-3, torch.zeros(3, est.n_coords), torch.zeros(3, 2))


def test_nonfinite_input_is_flagged_not_raised(make) -> None:  # type: ignore[no-untyped-def]
    est = make()
    drive(est, 4)
    q = torch.zeros(2, est.n_coords, dtype=torch.float64)
    q[1, 2] = math.nan
    res = est.step(4 * est.dt, q, torch.zeros(2, 2))
    assert res.fault.tolist() == [False, True]
    assert int(res.fault_code[1]) & FAULT_INPUT
    assert not bool(res.valid[1])
    assert torch.isfinite(res.force).all()
    tau = torch.tensor([[math.inf, 0.0], [0.0, 0.0]])
    res = est.step(5 * est.dt, torch.zeros(2, est.n_coords), tau)
    assert res.fault.tolist() == [True, False]
    # recovers: clean samples afterwards give finite, unfaulted estimates near zero
    for force, _, fault, _ in drive(est, 5, start=6 * est.dt):
        assert not fault.any() and float(force.abs().max()) < 1e-9


def test_inputs_whose_sum_overflows_are_not_faults(make) -> None:  # type: ignore[no-untyped-def]
    """The input check sums each input first: a sum that overflows although every entry is
    finite falls through to the per-row test, which finds nothing to flag."""
    est = make()
    drive(est, 4)
    tau = torch.tensor([[1e308, 1e308], [0.0, 0.0]], dtype=torch.float64)  # sum: inf
    res = est.step(4 * est.dt, torch.zeros(2, est.n_coords, dtype=torch.float64), tau)
    assert not (res.fault_code & FAULT_INPUT).any()


def test_timing_fault_restarts(make) -> None:  # type: ignore[no-untyped-def]
    est = make()
    drive(est, 4)
    res = est.step(10 * est.dt, torch.zeros(2, est.n_coords), torch.zeros(2, 2))
    assert res.fault.all() and (res.fault_code & FAULT_TIMING).all()
    res = est.step(11 * est.dt, torch.zeros(2, est.n_coords), torch.zeros(2, 2))
    assert not res.fault.any()
    res = est.step(math.nan, torch.zeros(2, est.n_coords), torch.zeros(2, 2))
    assert res.fault.all()


def test_reset_clears_state(make) -> None:  # type: ignore[no-untyped-def]
    est = make()
    drive(est, 4)
    est.reset()
    assert not est.step(0.0, torch.zeros(2, est.n_coords), torch.zeros(2, 2)).valid.any()


def test_unsafe_config_refused(make) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(EstimatorConfigError):
        make(dt_s=-1.0)
    with pytest.raises(EstimatorConfigError):
        make(no_such_option=1)
