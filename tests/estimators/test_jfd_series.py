"""The JFD over a whole series (estimators/jfd_series.py) against the estimator stepped sample
by sample, on the logged contact run of `data/replay_log.csv` (0.31 s at 1 kHz, [20, −15] N at
the distal 4th disk from its 50th sample, torques ramping)."""

from __future__ import annotations

import numpy as np
import pytest

from crguard.estimators.config import JfdConfig
from crguard.estimators.jfd import JointForceDeviation
from crguard.estimators.offline import series

from .conftest import logged_inputs as _inputs


@pytest.mark.parametrize("config", [
    {},
    {"differences": "backward", "filter": {"length_samples": 40}},
    {"filter": {"length_samples": 25, "centre_samples": 0.0, "width_samples": 6.0},
     "include_friction": False},
    {"filter": {"enabled": False}},
])
def test_the_series_jfd_gives_the_stepped_estimates(distal, config) -> None:  # type: ignore[no-untyped-def]
    inputs = _inputs()
    cfg = {**config, "dt_s": 1e-3}
    ref = series.run_stepped(JointForceDeviation(distal.params, cfg, segment_names=["distal"]),
                             inputs)
    plan = series.plan(JointForceDeviation, distal.params, cfg, ["distal"], False,
                       lambda: None)
    assert plan.batched is not None and plan.batched.series is not None
    form, jcfg = plan.batched.series
    assert isinstance(jcfg, JfdConfig)
    assert form.applies(jcfg, inputs.t, inputs.q.numpy(), inputs.tau.numpy())
    got, misses = series.run(plan, inputs, window=64)
    assert misses == 0
    scale = np.abs(ref.force).max()
    assert scale > 0.2  # the contact's generalized force, N·m²
    np.testing.assert_allclose(got.force, ref.force, rtol=0.0, atol=1e-9 * scale)
    np.testing.assert_array_equal(got.valid, ref.valid)
    np.testing.assert_array_equal(got.code, ref.code)
    assert ref.valid.any() and not ref.valid.all()
