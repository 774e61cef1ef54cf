"""The contact fit's weighting (estimators.wrench.weighting) on the reference robot's chain.

A robot whose bending stiffness differs from its file leaves ``δ K q`` in the residual beside
the contact's ``J(s)ᵀ w``: one unknown δ per segment and bending axis (the plant below draws
each of the four within ±10 %, independently, as a calibration that fits EI_x and EI_y per
segment would leave them). The residual is that sum, exactly; the localization must still
name the touched disk and its force.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from crguard.estimators.config import WrenchConfig
from crguard.estimators.error_covariance import ModelErrorWhitening
from crguard.segments import load_robot
from crguard.segments.chain import ChainRows
from crguard.supervisor.config import EstimatorSettings
from crguard.supervisor.contact import ContactStage

ROOT = Path(__file__).resolve().parents[2]
FORCE_N = 15.0
TRIALS = 120


def _stage(weighting: str, stiffness: float = 0.12, level_fit: str = "identity"
           ) -> tuple[ContactStage, ChainRows, list[str]]:
    robot = load_robot(ROOT / "configs" / "robots" / "reference.yaml")
    names = list(robot.segments)
    rows = ChainRows(robot.chain(), names.index("proximal"), names.index("distal"))
    est = EstimatorSettings.model_validate({
        "thresholds": {"residual_noise": 0.1, "model_uncertainty": {"stiffness": stiffness}},
        "wrench": {"weighting": weighting, "level_fit": level_fit}})
    return ContactStage(robot, names, est, "N", 1e-3, None, rows), rows, names


def _isolation(draw, weighting: str, curvature: float, seed: int = 0,
               level_fit: str = "identity"
               ) -> tuple[float, float, list[float]]:
    """Right-disk rate and median error of the reported force over TRIALS random poses (modal
    coefficients within ±``curvature`` 1/m), disks (distal 2–6, proximal 5–6: the detectable
    ones), force directions and stiffness errors; and the policy's level of every trial."""
    stage, rows, names = _stage(weighting, level_fit=level_fit)
    levels = []
    k_chain = rows.chain.stiffness[0].numpy()
    rng = np.random.default_rng(seed)
    right, errors = 0, []
    for _ in range(TRIALS):
        q = rows.to_chain(torch.tensor(rng.uniform(-curvature, curvature, (2, 6))))
        kin = rows.chain.kinematics(q)
        segment, disk, node, wrench = draw(rng, rows, FORCE_N)
        kq = k_chain @ q[0].numpy()
        error = np.concatenate([rng.uniform(-0.1, 0.1) * kq[a:a + 3] for a in (0, 3, 6, 9)])
        kappa = kin.jacobian[0, node].numpy().T @ wrench + error
        kq_rows = rows.from_chain(torch.as_tensor(kq).unsqueeze(0)).numpy()
        zero = np.zeros_like(kq_rows)
        stage.set_model_terms(np.abs(kq_rows), zero, zero)
        if stage.uses_model_directions:
            stage.set_model_directions(kq_rows, zero)
        stage.set_jacobians(kin.jacobian.numpy(), rows.chain.disk_nodes.numpy())
        stage.reset()
        stage.update(rows.from_chain(torch.as_tensor(kappa).unsqueeze(0)).numpy(),
                     np.ones(2, dtype=bool))
        touched = names.index(segment)
        levels.append(float(stage.level.max()))
        if stage.detected[touched] and stage.disk[touched] == disk:
            right += 1
            reported = float(np.hypot(*stage.force_local[touched, :2]))
            errors.append(abs(reported - FORCE_N) / FORCE_N)
    return right / TRIALS, float(np.median(errors)), levels


@pytest.mark.parametrize("curvature", [1.0, 3.0])
def test_model_error_weighting_names_the_disk_a_stiffness_error_hides(
        curvature: float, draw_chain_contact) -> None:
    """Measured (120 trials, seed 0): right disk at ±1 1/m 44 % (identity), 64 % (threshold),
    76 % (model_error), median force error 5.7 % → 1.9 %; at ±3 1/m, where the stiffness
    error outgrows the contact, 18 %, 33 %, 56 % and 21 % → 0.7 %."""
    plain, plain_err, _ = _isolation(draw_chain_contact, "identity", curvature)
    diag, _, _ = _isolation(draw_chain_contact, "threshold", curvature)
    cov, cov_err, _ = _isolation(draw_chain_contact, "model_error", curvature)
    print(f"±{curvature} 1/m: right disk identity {plain:.2f}, threshold {diag:.2f}, "
          f"model_error {cov:.2f}; force error {plain_err:.3f} → {cov_err:.3f}")
    assert cov >= plain + 0.2 and cov >= diag + 0.1
    assert cov_err <= 0.5 * plain_err and cov_err <= 0.03


def test_model_error_weighting_at_rest_is_the_plain_fit() -> None:
    """With no model terms (Σ = floor² I) the whitened fit is the identity-weighted one."""
    outs = []
    for weighting in ("identity", "model_error"):
        stage, rows, names = _stage(weighting)
        q = rows.to_chain(torch.tensor(np.random.default_rng(5).uniform(-0.5, 0.5, (2, 6))))
        kin = rows.chain.kinematics(q)
        node = int(rows.chain.disk_nodes[0, rows.parent_disks + 3])  # distal disk 4
        kappa = kin.jacobian[0, node].numpy().T @ np.array([8.0, -6.0, 0.0, 0.0, 0.0, 0.0])
        zero = np.zeros((2, 6))
        stage.set_model_terms(zero, zero, zero)
        if stage.uses_model_directions:
            stage.set_model_directions(zero, zero)
        stage.set_jacobians(kin.jacobian.numpy(), rows.chain.disk_nodes.numpy())
        stage.update(rows.from_chain(torch.as_tensor(kappa).unsqueeze(0)).numpy(),
                     np.ones(2, dtype=bool))
        outs.append((stage.disk.copy(), stage.force_local.copy(), stage.fit_residual.copy()))
    (d0, f0, r0), (d1, f1, r1) = outs
    assert (d0 == d1).all() and d1[names.index("distal")] == 4
    np.testing.assert_allclose(f1, f0, atol=1e-9)
    np.testing.assert_allclose(np.nan_to_num(r1), np.nan_to_num(r0), atol=1e-9)


def test_whitening_is_the_inverse_covariance() -> None:
    """c²·AᵀΣ⁻¹A and c²·AᵀΣ⁻¹r from the whitened design and target, against a direct inverse."""
    rng = np.random.default_rng(1)
    floor = np.full(6, 0.1)
    w = ModelErrorWhitening(floor, [np.arange(3), np.arange(3, 6)], [np.arange(6)],
                            0.12, 0.06, 1.0, 0.1)
    sigma = w.covariance(rng.normal(size=6), rng.normal(size=6), np.abs(rng.normal(size=6)),
                         np.abs(rng.normal(size=6)))
    jac, r = rng.normal(size=(4, 6, 6)), rng.normal(size=6)
    r_w, jac_w = np.zeros(6), np.zeros_like(jac)
    w.whiten(sigma, r, jac, r_w, jac_w)
    inv = np.linalg.inv(sigma) * 0.1 ** 2
    for d in range(4):
        a, a_w = jac[d].T, jac_w[d].T
        np.testing.assert_allclose(a_w.T @ a_w, a.T @ inv @ a, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(a_w.T @ r_w, a.T @ inv @ r, rtol=1e-10, atol=1e-12)


def test_model_error_weighting_refuses_given_weights_and_missing_fractions() -> None:
    with pytest.raises(ValueError, match="remove `weights`"):
        WrenchConfig.model_validate({"weighting": "model_error", "weights": [1.0] * 6})
    with pytest.raises(ValueError, match="model_uncertainty"):
        _stage("model_error", stiffness=0.0)


def test_non_finite_model_terms_fall_back_to_the_plain_fit() -> None:
    stage, rows, names = _stage("model_error")
    q = rows.to_chain(torch.tensor(np.random.default_rng(2).uniform(-0.5, 0.5, (2, 6))))
    kin = rows.chain.kinematics(q)
    node = int(rows.chain.disk_nodes[0, rows.parent_disks + 4])  # distal disk 5
    kappa = kin.jacobian[0, node].numpy().T @ np.array([10.0, 5.0, 0.0, 0.0, 0.0, 0.0])
    zero = np.zeros((2, 6))
    stage.set_model_terms(zero, zero, zero)
    stage.set_model_directions(np.full((2, 6), np.nan), zero)
    stage.set_jacobians(kin.jacobian.numpy(), rows.chain.disk_nodes.numpy())
    stage.update(rows.from_chain(torch.as_tensor(kappa).unsqueeze(0)).numpy(),
                 np.ones(2, dtype=bool))
    distal = names.index("distal")
    assert stage.detected[distal] and stage.disk[distal] == 5
    np.testing.assert_allclose(stage.force_local[distal, :2], [10.0, 5.0], atol=1e-6)


def test_the_policy_level_comes_from_the_fit_level_fit_names(draw_chain_contact) -> None:
    """``level_fit: identity`` (the default): under a weighting the policy's level is the
    unweighted fit's force magnitude, trial for trial; ``weighted``: the weighted fit's."""
    _, _, plain = _isolation(draw_chain_contact, "identity", 1.0)
    _, _, kept = _isolation(draw_chain_contact, "model_error", 1.0)
    _, _, weighted = _isolation(draw_chain_contact, "model_error", 1.0,
                                level_fit="weighted")
    np.testing.assert_allclose(kept, plain, rtol=0, atol=1e-9)
    assert np.abs(np.subtract(weighted, plain)).max() > 0.5  # N: the fits do differ
