"""The GMO's recursion over a whole series (estimators/gmo_series.py) against the observer
stepped sample by sample, on the logged contact run of `data/replay_log.csv` (0.31 s at
1 kHz, [20, −15] N at the distal 4th disk from its 50th sample, torques ramping)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crguard.estimators.config import GmoConfig
from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.gmo_series import SeriesRecursion
from crguard.estimators.offline import series

from .conftest import logged_inputs as _inputs


@pytest.mark.parametrize("config", [
    {"gain_per_s": 100.0},
    {"gain_per_s": (40.0, 60.0, 80.0, 100.0, 120.0, 140.0), "residual_filter": {"order": 1}},
    {"gain_per_s": 50.0, "window": {"kind": "reset", "n_w": 40},
     "residual_filter": {"order": 2, "time_constant_s": 0.005}},
    {"gain_per_s": 20.0, "include_friction": False, "include_damping": False},
])
def test_the_series_recursion_gives_the_stepped_estimates(distal, config) -> None:  # type: ignore[no-untyped-def]
    inputs = _inputs()
    cfg = {**config, "dt_s": 1e-3}
    ref = series.run_stepped(MomentumObserver(distal.params, cfg, segment_names=["distal"]),
                             inputs)
    plan = series.plan(MomentumObserver, distal.params, cfg, ["distal"], False, lambda: None)
    assert plan.batched is not None and plan.batched.series is not None
    form, gcfg = plan.batched.series
    assert form.applies(gcfg, inputs.t, inputs.q.numpy(), inputs.tau.numpy())
    got, misses = series.run(plan, inputs, window=64)  # the windows only batch the model
    assert misses == 0
    scale = np.abs(ref.force).max()
    assert scale > 0.2  # a contact was estimated, N·m²
    np.testing.assert_allclose(got.force, ref.force, rtol=0.0, atol=1e-10 * scale)
    np.testing.assert_array_equal(got.valid, ref.valid)
    np.testing.assert_array_equal(got.code, ref.code)
    assert not ref.valid[:2].any() and ref.valid[2:].all()


def test_the_plain_recursion_is_the_observers_first_order_lag() -> None:
    """A step of generalized force ``e`` from sample 2 on (``ṗ − β = e``: p ramps, β zero):
    ``r_k = e(1 − (1 − K_o dt)^(k−1))`` exactly, the discrete lag 1/K_o."""
    k_o, dt, e = 50.0, 1e-3, 3.0
    rec = SeriesRecursion(np.array([k_o]), dt, None, 0, 1.0)
    t_len = 400
    momentum = (e * dt * np.arange(t_len))[:, None, None]
    force, valid = rec.run(momentum, np.zeros_like(momentum))
    k = np.arange(2, t_len)
    np.testing.assert_allclose(force[2:, 0, 0], e * (1.0 - (1.0 - k_o * dt) ** (k - 1)),
                               rtol=1e-12)
    assert not valid[:2].any()


@pytest.mark.parametrize(("change", "why"), [
    ({"window": {"kind": "sliding", "n_w": 50}}, "sliding"),
    ({"velocity": {"source": "given"}}, "given"),
    ({}, "nan"),
    ({}, "gap"),
])
def test_the_series_form_leaves_the_rest_to_the_stepped_observer(distal, change, why) -> None:  # type: ignore[no-untyped-def]
    inputs = _inputs()
    t, q = inputs.t.copy(), inputs.q.clone()
    if why == "nan":
        q[100, 0, 2] = math.nan
    if why == "gap":
        t[250:] += 0.004
    cfg = GmoConfig.model_validate({"gain_per_s": 50.0, "dt_s": 1e-3, **change})
    form = SeriesRecursion.from_config(cfg, 6)
    assert not form.applies(cfg, t, q.numpy(), inputs.tau.numpy())
    plain = GmoConfig.model_validate({"gain_per_s": 50.0, "dt_s": 1e-3})
    assert form.applies(plain, inputs.t, inputs.q.numpy(), inputs.tau.numpy())
