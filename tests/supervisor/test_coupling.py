"""Per-segment observers of the two-segment robot against the coupled chain (docs/model.md §12).

Ground truth is the coupled chain (the simulated robot's mechanism): its static equilibrium,
held by the simulated robot's capstan controller. At rest the observers' generalized-force
balance ``J_θᵀτ − G − Kq + known`` must vanish — what is left is what the momentum observer
would report as a contact.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from crguard.drivers.sim.robot import SimRobot, SimWiring
from crguard.drivers.sim.scenario import load_scenario
from crguard.segments import dynamics as dyn
from crguard.segments import load_robot
from crguard.segments.coupling import SegmentCoupling

ROOT = Path(__file__).resolve().parents[2]


def _at_rest(bend_deg: float) -> tuple[object, SimRobot, np.ndarray]:
    robot = load_robot(ROOT / "configs" / "robots" / "reference.yaml")
    scenario = load_scenario(ROOT / "configs" / "scenarios" / "default.yaml")
    hold = {"angle_deg": {"kind": "constant", "value": bend_deg}}
    zero = {"angle_deg": {"kind": "constant", "value": 0.0}}
    scenario = scenario.model_validate({**scenario.model_dump(), "contacts": [],
                                        "capstans": {"proximal": [zero, hold],
                                                     "distal": [zero, zero]}})
    sim = SimRobot(robot, scenario, SimWiring.default_for(robot), plant="linearized")
    theta = np.einsum("pij,pj->pi", sim._capstan_jac, sim.q0.numpy())
    tau = sim._torque_at_rest(theta, np.arange(2))
    return robot, sim, tau


def _static_residual(params: object, q: torch.Tensor, tau: np.ndarray,
                     known: np.ndarray) -> np.ndarray:
    kin = dyn.kinematics(params, q)  # type: ignore[arg-type]
    act = (params.capstan_jac.transpose(-1, -2)  # type: ignore[attr-defined]
           @ torch.as_tensor(tau).unsqueeze(-1)).squeeze(-1)
    beta = (act - dyn.gravity_from_kinematics(params, kin)  # type: ignore[arg-type]
            - dyn.stiffness_force(params, q) + torch.as_tensor(known))  # type: ignore[arg-type]
    return (-beta).numpy()


@pytest.mark.parametrize("bend_deg", [0.0, 60.0])
def test_per_segment_observers_see_no_phantom_at_rest(bend_deg: float) -> None:
    """The simulated robot is one chain. Without lumping the parent reports the child's
    weight as a contact (> 0.4 N·m²); with the child lumped into its end disk and the child's
    gravity taken from the parent's pose, both residuals are below 1 % of that. Bending the
    parent (capstan 2 at 60°: the child's base pitches by 6.4°) tilts the child's gravity: then the
    child needs its gravity term."""
    robot, sim, tau = _at_rest(bend_deg)
    names = sim.names
    q0 = sim.q0
    coupling = SegmentCoupling(robot, names)  # type: ignore[arg-type]
    coupling.update_pose(dyn.kinematics(robot.stacked_params(names), q0))  # type: ignore[attr-defined]
    known = coupling.compute(tau)
    plain = robot.stacked_params(names)  # type: ignore[attr-defined]
    observer = robot.observer_params(names)  # type: ignore[attr-defined]
    independent = _static_residual(plain, q0, tau, np.zeros_like(known))
    coupled = _static_residual(observer, q0, tau, known)
    parent, child = coupling.parent, coupling.child
    phantom = np.abs(independent[parent]).max()
    assert phantom > 0.4
    assert np.abs(coupled).max() < 0.01 * phantom, coupled
    if bend_deg:
        # the child's base is tilted: without its gravity term it reports its weight change
        no_gravity = _static_residual(observer, q0, tau, known * 0.0)
        assert np.abs(no_gravity[child]).max() > 10 * np.abs(coupled[child]).max()
        assert np.abs(coupling.child_gravity_base - plain.gravity_base[child].numpy()).max() > 0.5


def test_child_contact_loads_the_parent_end_disk() -> None:
    """A contact on the child is carried by the parent's end disk (statically: the chain's
    equilibrium under the contact). The per-segment parent observer sees that load as the
    child contact's force and moment at its end disk — exactly, to the lumping error."""
    robot = load_robot(ROOT / "configs" / "robots" / "reference.yaml")
    scenario = load_scenario(ROOT / "configs" / "scenarios" / "default.yaml")
    scenario = scenario.model_validate({**scenario.model_dump(), "contacts": [
        {"segment": "distal", "disk": 4, "force_n": [20.0, -15.0], "kind": "step",
         "start_s": 0.0}]})
    sim = SimRobot(robot, scenario, SimWiring.default_for(robot), plant="linearized")
    theta = np.einsum("pij,pj->pi", sim._capstan_jac, sim.q0.numpy())
    tau = sim._torque_at_rest(theta, np.arange(2))
    names = sim.names
    q0 = sim.q0
    plain = robot.stacked_params(names)
    kin = dyn.kinematics(plain, q0)
    coupling = SegmentCoupling(robot, names)
    coupling.update_pose(kin)
    residual = _static_residual(robot.observer_params(names), q0, tau, coupling.compute(tau))
    p, c = coupling.parent, coupling.child
    # the contact's wrench at the parent's end disk (= the child's base frame, elbow locked)
    disk = int(plain.disk_nodes[c, 3])
    r_c, p_c = kin.rotation[c, disk].numpy(), kin.position[c, disk].numpy()
    f = r_c @ np.array([20.0, -15.0, 0.0])
    wrench = np.concatenate([f, np.cross(p_c, f)])
    expected = kin.jacobian[p, -1].numpy().T @ wrench
    assert np.abs(residual[p] - expected).max() < 0.02 * np.abs(expected).max()


@pytest.mark.parametrize(("segment", "disk"), [("distal", 4), ("proximal", 3), ("distal", 6)])
def test_coupled_chain_names_the_touched_segment(segment: str, disk: int) -> None:
    """Coupled mode: the chain residual of a point force at one disk (κ = J_c(s)ᵀ w at the
    chain's rest pose) is localized over both segments' disks to that segment and disk, with
    the force; the other segment reports nothing."""
    from crguard.segments.chain import ChainRows
    from crguard.supervisor.config import EstimatorSettings
    from crguard.supervisor.contact import ContactStage

    robot = load_robot(ROOT / "configs" / "robots" / "reference.yaml")
    names = list(robot.segments)
    rows = ChainRows(robot.chain(), names.index("proximal"), names.index("distal"))
    q = rows.to_chain(torch.tensor(np.random.default_rng(3).uniform(-0.5, 0.5, (2, 6))))
    kin = rows.chain.kinematics(q)
    chain_disk = disk + (rows.parent_disks if segment == "distal" else 0)
    node = int(rows.chain.disk_nodes[0, chain_disk - 1])
    force = np.array([12.0, -9.0, 0.0])
    kappa = kin.jacobian[0, node].numpy().T @ np.concatenate([force, np.zeros(3)])
    est = EstimatorSettings.model_validate({"thresholds": {"residual_noise": 0.01}})
    stage = ContactStage(robot, names, est, "N", 1e-3, None, rows)
    stage.set_jacobians(kin.jacobian.numpy(), rows.chain.disk_nodes.numpy())
    stage.update(rows.from_chain(torch.as_tensor(kappa).unsqueeze(0)).numpy(),
                 np.ones(2, dtype=bool))
    touched, other = names.index(segment), 1 - names.index(segment)
    assert stage.detected[touched] and stage.disk[touched] == disk
    assert np.allclose(stage.force_local[touched], force, atol=1e-3)  # QP tolerance
    assert abs(stage.level[touched] - 15.0) < 1e-3
    s_disk = robot.segments[segment].config.disks[disk - 1].s_m
    assert abs(stage.s_c[touched] - s_disk) < 1e-9
    assert not stage.detected[other] and stage.level[other] == 0.0 and stage.disk[other] == 0


def _per_segment_stage(contact: dict[str, object] | None) -> tuple[object, ...]:
    """The robot at rest (the chain's equilibrium, with ``contact`` if given), its per-segment
    static residuals, and a per-segment contact stage at that pose."""
    from crguard.supervisor.config import EstimatorSettings
    from crguard.supervisor.contact import ContactStage

    robot = load_robot(ROOT / "configs" / "robots" / "reference.yaml")
    scenario = load_scenario(ROOT / "configs" / "scenarios" / "default.yaml")
    scenario = scenario.model_validate({**scenario.model_dump(),
                                        "contacts": [contact] if contact else []})
    sim = SimRobot(robot, scenario, SimWiring.default_for(robot), plant="linearized")
    theta = np.einsum("pij,pj->pi", sim._capstan_jac, sim.q0.numpy())
    tau = sim._torque_at_rest(theta, np.arange(2))
    names = sim.names
    plain = robot.stacked_params(names)
    kin = dyn.kinematics(plain, sim.q0)
    coupling = SegmentCoupling(robot, names)
    coupling.update_pose(kin)
    residual = _static_residual(robot.observer_params(names), sim.q0, tau,
                                coupling.compute(tau))
    est = EstimatorSettings.model_validate({"thresholds": {"residual_noise": 0.01}})
    stage = ContactStage(robot, names, est, "N", 1e-3, coupling, None)
    stage.set_jacobians(kin.jacobian.numpy(), plain.disk_nodes.numpy(), kin.rotation.numpy(),
                        kin.position.numpy())
    return robot, names, coupling, residual, stage, kin


@pytest.mark.parametrize("disk", [2, 4, 6])
def test_per_segment_parent_reports_no_contact_for_the_childs_load(disk: int) -> None:
    """Per-segment observers: a step on the child reaches the parent's residual (a force and
    a moment at its end disk) before the child's own residual leaves its floor. Fitted on the
    parent's disks alone that load is a parent contact of several newtons (a phantom); the
    stage fits it as a load on the child's disks and the parent reports nothing, while the
    child's row, still under its floor, reports nothing either."""
    from crguard.estimators.point_localizer import PointLocalizer

    force = [20.0, -15.0]
    robot, names, coupling, residual, stage, kin = _per_segment_stage(
        {"segment": "distal", "disk": disk, "force_n": force, "kind": "step", "start_s": 0.0})
    p, c = coupling.parent, coupling.child  # type: ignore[attr-defined]
    early = residual.copy()
    early[c] = 0.0  # the child's observer still under its floor
    own = PointLocalizer(stage.solvers[p])  # type: ignore[attr-defined]
    own.localize(early[p], stage._jac[p])  # type: ignore[attr-defined]
    assert float(np.hypot(*own.force)) > 5.0  # the phantom the parent's own disks would give
    stage.update(early, np.ones(2, dtype=bool))  # type: ignore[attr-defined]
    assert not stage.detected[p] and stage.level[p] == 0.0 and stage.disk[p] == 0  # type: ignore[attr-defined]
    assert not stage.detected[c]  # type: ignore[attr-defined]
    stage.update(residual, np.ones(2, dtype=bool))  # type: ignore[attr-defined]
    assert stage.detected[c] and stage.disk[c] == disk  # type: ignore[attr-defined]
    assert np.allclose(stage.force_local[c, :2], force, rtol=0.03)  # type: ignore[attr-defined]
    assert not stage.detected[p] and stage.level[p] == 0.0  # type: ignore[attr-defined]


@pytest.mark.parametrize("disk", [3, 6])
def test_per_segment_parent_contact_is_still_its_own(disk: int) -> None:
    """The same stage, a point force on the parent itself (κ = J(s)ᵀ w at its disk, the
    child untouched): the parent's own disk fits best, so the parent reports it and its
    force."""
    robot, names, coupling, residual, stage, kin = _per_segment_stage(None)
    p, c = coupling.parent, coupling.child  # type: ignore[attr-defined]
    force = np.array([12.0, -9.0, 0.0])
    node = int(robot.stacked_params(names).disk_nodes[p, disk - 1])  # type: ignore[attr-defined]
    kappa = np.zeros_like(residual)
    kappa[p] = kin.jacobian[p, node].numpy().T @ np.concatenate([force, np.zeros(3)])  # type: ignore[attr-defined]
    stage.update(kappa, np.ones(2, dtype=bool))  # type: ignore[attr-defined]
    assert stage.detected[p] and stage.disk[p] == disk  # type: ignore[attr-defined]
    assert np.allclose(stage.force_local[p], force, atol=1e-3)  # type: ignore[attr-defined]
    assert not stage.detected[c]  # type: ignore[attr-defined]


def test_the_carried_disks_are_the_couplings_transfer_of_unit_forces() -> None:
    """The candidates the parent's residual is fitted on at the child's disks are the
    generalized forces `SegmentCoupling.transfer` gives for unit forces there (the wrench at
    the parent's end disk through its body Jacobian), at a bent pose; a stage built for
    per-segment observers refuses Jacobians without the nodes' frames."""
    from crguard.supervisor.carried_load import CarriedLoadCheck
    from crguard.supervisor.config import EstimatorSettings
    from crguard.supervisor.contact import ContactStage

    robot, sim, tau = _at_rest(60.0)
    names = sim.names
    plain = robot.stacked_params(names)  # type: ignore[attr-defined]
    q = sim.q0 + torch.tensor(np.random.default_rng(5).uniform(-0.3, 0.3, sim.q0.shape))
    kin = dyn.kinematics(plain, q)
    coupling = SegmentCoupling(robot, names)  # type: ignore[arg-type]
    coupling.update_pose(kin)
    est = EstimatorSettings.model_validate({"thresholds": {"residual_noise": 0.01}})
    check = CarriedLoadCheck(robot, tuple(names), coupling, est.wrench)  # type: ignore[arg-type]
    nodes = plain.disk_nodes.numpy()
    p, c = coupling.parent, coupling.child
    jac = kin.jacobian.numpy()
    check.set_pose(jac[p, -1], kin.rotation.numpy()[c, nodes[c]],
                   kin.position.numpy()[c, nodes[c]], jac[p, nodes[p]])
    rows = check._jac[check.n_own:, :2]
    for d in range(check.n_child):
        for j in range(2):
            unit = np.eye(3)[j]
            assert np.allclose(rows[d, j], coupling.transfer(unit, d + 1), rtol=1e-12,
                               atol=1e-12)
    assert np.array_equal(check._jac[:check.n_own], jac[p, nodes[p]])
    stage = ContactStage(robot, names, est, "N", 1e-3, coupling, None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="rotation and position"):
        stage.set_jacobians(jac, nodes)
