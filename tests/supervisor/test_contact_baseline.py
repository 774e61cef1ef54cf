"""The contact fit on the residual's change since before the contact
(estimators.wrench.baseline_lookback_s), on the reference robot's chain.

A robot whose bending stiffness differs from its file shows ``δ K q`` in the residual before
any contact: one unknown δ per segment and bending axis, each drawn within ±10 %. While the
robot holds its pose that bias is the same before and during the contact; while it moves it
drifts with ``K Δq``. The plain fit reads the bias as part of the contact; the fit of the
change since before the contact sees only its drift.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from crguard.estimators.config import WrenchConfig
from crguard.segments import load_robot
from crguard.segments.chain import ChainRows
from crguard.supervisor.config import EstimatorSettings
from crguard.supervisor.contact import ContactStage
from crguard.supervisor.contact_baseline import ResidualBaseline

ROOT = Path(__file__).resolve().parents[2]
FORCE_N = 15.0
TRIALS = 120
PERIOD_S = 1e-3
LOOKBACK = 5  # cycles


def test_the_reference_is_the_residual_lookback_cycles_before_the_contact() -> None:
    base = ResidualBaseline(2, LOOKBACK)
    assert not base.contact()  # nothing seen yet: no reference
    for k in range(20):
        base.quiet(np.array([k, -k], dtype=float))
    assert base.contact() and base.held
    np.testing.assert_array_equal(base.value, [19 - LOOKBACK, LOOKBACK - 19])
    for _ in range(2 * LOOKBACK - 1):  # the observer's decay after the contact: still held
        base.quiet(np.array([100.0, 100.0]))
    assert base.held
    base.contact()  # a contact again within 2L cycles keeps the old reference
    np.testing.assert_array_equal(base.value, [19 - LOOKBACK, LOOKBACK - 19])
    for k in range(2 * LOOKBACK):
        base.quiet(np.array([200.0 + k, 0.0]))
    assert not base.held  # 2L quiet cycles: let go; the next contact takes a fresh one
    assert base.contact()
    np.testing.assert_array_equal(base.value, [200.0 + 2 * LOOKBACK - 1 - LOOKBACK, 0.0])
    base.reset()
    assert not base.held and not base.contact()
    with pytest.raises(ValueError, match="at least one cycle"):
        ResidualBaseline(2, 0)


def test_a_weighted_level_and_a_baseline_are_refused_together() -> None:
    with pytest.raises(ValueError, match="baseline_lookback_s"):
        WrenchConfig.model_validate({"baseline_lookback_s": 0.1, "weighting": "model_error",
                                     "level_fit": "weighted"})
    with pytest.raises(ValueError, match="baseline_lookback_s"):
        WrenchConfig.model_validate({"baseline_lookback_s": 0.0})


def _stage(lookback_s: float | None) -> tuple[ContactStage, ChainRows, list[str]]:
    robot = load_robot(ROOT / "configs" / "robots" / "reference.yaml")
    names = list(robot.segments)
    rows = ChainRows(robot.chain(), names.index("proximal"), names.index("distal"))
    est = EstimatorSettings.model_validate({
        "thresholds": {"residual_noise": 0.1, "model_uncertainty": {"stiffness": 0.12}},
        "wrench": {"baseline_lookback_s": lookback_s}})
    return ContactStage(robot, names, est, "N", PERIOD_S, None, rows), rows, names


def _isolation(draw, lookback_s: float | None, curvature: float, drift: float,
               seed: int = 0, lead: float = 0.0) -> dict:
    """TRIALS random poses (modal coefficients within ±``curvature`` 1/m), disks (distal 2–6,
    proximal 5–6), directions and stiffness errors; the pose moves by up to ±``drift`` 1/m per
    coefficient between the contact-free cycles and the contact, and a share ``lead`` of the
    contact is already there, under the threshold, on the contact-free cycles (a contact that
    rose more slowly than the lookback). Among the detected trials: ``rate``, the right-disk
    share; ``error``, the median error of the reported force at the right disk; ``off_plain``,
    the largest distance (N) between that force and the unweighted fit of the residual as it
    is at that disk (the general QP path, ``WrenchSolver.solve_at_disk``). ``levels``: the
    policy's level of every trial per segment (N)."""
    stage, rows, names = _stage(lookback_s)
    k_chain = rows.chain.stiffness[0].numpy()
    plain = stage._chain_plain or stage.chain_solver
    rng = np.random.default_rng(seed)
    right, detected, errors, levels, off_plain = 0, 0, [], [], 0.0
    for _ in range(TRIALS):
        q0 = rng.uniform(-curvature, curvature, (2, 6))
        q1 = q0 + rng.uniform(-drift, drift, (2, 6))
        delta = np.repeat(rng.uniform(-0.1, 0.1, 4), 3)  # per segment and bending axis
        segment, disk, node, wrench = draw(rng, rows, FORCE_N)
        stage.reset()
        early = False
        for q, contact in ((q0, False), (q1, True)):
            qc = rows.to_chain(torch.tensor(q))
            kin = rows.chain.kinematics(qc)
            kq = k_chain @ qc[0].numpy()
            share = 1.0 if contact else lead
            kappa = delta * kq + share * (kin.jacobian[0, node].numpy().T @ wrench)
            kq_rows = rows.from_chain(torch.as_tensor(kq).unsqueeze(0)).numpy()
            zero = np.zeros_like(kq_rows)
            stage.set_model_terms(np.abs(kq_rows), zero, zero)
            stage.set_jacobians(kin.jacobian.numpy(), rows.chain.disk_nodes.numpy())
            residual = rows.from_chain(torch.as_tensor(kappa).unsqueeze(0)).numpy()
            for _ in range(1 if contact else LOOKBACK + 3):
                stage.update(residual, np.ones(2, dtype=bool))
            if not contact and stage.detected.any():
                assert lead > 0.0  # the bias alone stays under the threshold
                early = True  # the contact's lead already crossed it: not this case
                break
        if early:
            continue
        touched = names.index(segment)
        levels.append(stage.level.copy())
        detected += bool(stage.detected.any())
        if stage.detected[touched] and stage.disk[touched] == disk:
            right += 1
            reported = stage.force_local[touched, :2]
            errors.append(abs(float(np.hypot(*reported)) - FORCE_N) / FORCE_N)
            chain_disk = disk + (rows.parent_disks if segment == "distal" else 0)
            at = plain.solve_at_disk(stage._chain_r, stage._chain_jac, [chain_disk])
            off_plain = max(off_plain, float(np.abs(reported - at.wrench[0, :2]).max()))
    return {"rate": right / detected, "error": float(np.median(errors)),
            "off_plain": off_plain, "levels": levels, "detected": detected}


def test_at_a_held_pose_the_change_names_every_disk_and_the_force_is_the_residual_at_it(
        draw_chain_contact) -> None:
    """Holding still, the bias cancels from the change exactly: every trial names its disk.
    The force is the residual's as it is at that disk (bias included), as the general QP path
    fits it."""
    got = _isolation(draw_chain_contact, LOOKBACK * PERIOD_S, 1.0, 0.0)
    assert got["rate"] == 1.0 and got["off_plain"] < 1e-6


@pytest.mark.parametrize("curvature", [1.0, 3.0])
def test_the_change_since_before_the_contact_names_the_disk_a_stiffness_error_hides(
        curvature: float, draw_chain_contact) -> None:
    """Measured (120 trials, seed 0, the pose moving by up to ±0.1 1/m per coefficient between
    the reference and the contact), among the detected trials: right disk at ±1 1/m 50 %
    plain, 99 % on the change; at ±3 1/m 24 % and 100 %."""
    plain = _isolation(draw_chain_contact, None, curvature, 0.1)
    moved = _isolation(draw_chain_contact, LOOKBACK * PERIOD_S, curvature, 0.1)
    print(f"±{curvature} 1/m: right disk plain {plain['rate']:.2f}, on the change "
          f"{moved['rate']:.2f}; force error at the right disk {plain['error']:.3f}, "
          f"{moved['error']:.3f}")
    assert moved["rate"] >= plain["rate"] + 0.3 and moved["rate"] >= 0.9
    assert moved["off_plain"] < 1e-6  # the force: the residual as it is, at that disk
    # the policy's level is the plain fit's, on the segment the plain fit names, trial for
    # trial: what the policy sees, so detection and the stop, is unchanged
    np.testing.assert_allclose(np.array(moved["levels"]), np.array(plain["levels"]),
                               rtol=0, atol=1e-9)


def test_a_contact_already_half_there_before_it_crossed_the_threshold_is_read_whole(
        draw_chain_contact) -> None:
    """Half the contact is in the reference (a slow rise): the change alone would read it
    half short for as long as it lasts. Held still, the reported force is within the
    bias's error of the whole contact, at the disk the change names."""
    got = _isolation(draw_chain_contact, LOOKBACK * PERIOD_S, 1.0, 0.0, lead=0.5)
    plain = _isolation(draw_chain_contact, None, 1.0, 0.0, lead=0.5)
    print(f"lead 0.5: {got['detected']} trials; right disk {got['rate']:.2f} (plain "
          f"{plain['rate']:.2f}); force error {got['error']:.3f} (plain {plain['error']:.3f})")
    assert got["detected"] >= TRIALS // 4
    assert got["rate"] == 1.0 and got["off_plain"] < 1e-6
    assert got["error"] < 0.25  # the change alone: 0.5
