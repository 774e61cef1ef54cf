"""A quasi-static contact on the wire: detection, localization, STOP or COMPLIANCE commands.

The `WireRobot` holds the robot in its static equilibrium under gravity (capstans held by a
PD position controller, so the capstan torques balance the pose), then presses a point force
[20, −15] N onto the distal 4th disk over 0.2 s through the equilibria on the way (a pose
that jumps in one frame has no physical velocity: its backward difference is a spike no robot
makes). At rest the observer's residual is exactly the contact's generalized force
`J(s₄)ᵀ w`, so the service must find disk 4 and the force, and react as configured.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
import torch

from crguard.drivers.command_types import ComplianceMode, QuickStop
from crguard.segments import Contacts
from crguard.supervisor.events import SegmentState

from .conftest import Rig, rest_poses, wait

KP_NM_PER_RAD = 20.0  # the holding controller's stiffness (the simulated robot's default)
FORCE_N = (20.0, -15.0)
DISK = 4


def _between_cycles(force_local: np.ndarray, row: int) -> np.ndarray:
    """The loop's live (P, 3) contact force, row ``row``, in-plane part, read between cycles:
    each cycle clears a row before its fit refills it, so a read from this thread can land in
    between (zeros); a fit that stays zero still reads as zeros after 0.2 s."""
    f = force_local[row, :2].copy()
    deadline = time.monotonic() + 0.2
    while not f.any() and time.monotonic() < deadline:
        time.sleep(0.001)
        f = force_local[row, :2].copy()
    return f


def _poses(rig: Rig, force: tuple[float, float]) -> tuple[list[torch.Tensor], list[Any]]:
    """Static equilibrium of the robot (distal force at DISK) and the holding torques."""
    service = rig.service
    params = service.params
    s = torch.tensor([[service.robot.segments["distal"].config.disks[DISK - 1].s_m]] * 2,
                     dtype=torch.float64)
    wrench = torch.zeros(2, 1, 6, dtype=torch.float64)
    wrench[1, 0, 0], wrench[1, 0, 1] = force

    def torque_at_rest(theta: Any, rows: Any = None) -> Any:
        return -KP_NM_PER_RAD * theta

    q = torch.cat(rest_poses(service, torque_at_rest, Contacts(s, wrench)))
    theta = (params.capstan_jac @ q.unsqueeze(-1)).squeeze(-1)
    tau = (-KP_NM_PER_RAD * theta).numpy()
    return [q[i:i + 1] for i in range(2)], [tau[i] for i in range(2)]


@pytest.mark.parametrize(("reaction", "coupling", "weighting"), [
    ("stop", "coupled", "identity"), ("compliance", "coupled", "identity"),
    ("stop", "per_segment", "identity"),
    ("stop", "coupled", "model_error"), ("stop", "per_segment", "model_error")])
def test_static_contact_found_at_the_fourth_disk(rig_factory: Any, reaction: str,
                                                 coupling: str, weighting: str) -> None:
    """On the coupled robot (the wire presents the mechanism's equilibria), both two-segment
    modes find the distal contact and leave the proximal segment running: the coupled chain
    by localizing over both segments' disks, the per-segment observers by removing the
    distal contact's load from the proximal residual. ``model_error``: the fit weighted by
    the model error's covariance, from the loop's signed lagged model terms."""
    rig = rig_factory(f"policy.reaction={reaction}", f"estimators.coupling={coupling}",
                      f"estimators.wrench.weighting={weighting}")
    poses, torques = _poses(rig, (0.0, 0.0))
    rig.wire.set_pose(poses, torques)
    # pressed on over 0.2 s through the equilibria (solved before the loop runs: the solves
    # would hold the GIL against it), five of the rig's 40 ms cycles
    ramp = [_poses(rig, (a * FORCE_N[0], a * FORCE_N[1])) for a in np.linspace(0.2, 1, 5)]
    rig.start(settle_s=1.0)
    assert not rig.events("stop"), [e.message for e in rig.events("stop")]
    for poses, torques in ramp:
        rig.wire.set_pose(poses, torques)
        time.sleep(0.04)
    latched = "stop" if reaction == "stop" else "compliance"
    assert wait(lambda: bool(rig.events(latched, "distal")), 10.0), [
        e.message for e in rig.events()]
    time.sleep(1.0)  # let the observer converge (1/K_o = 0.1 s here) before judging the fit
    snap = rig.service.handle.snapshot()
    assert snap is not None
    distal = snap.segment("distal")
    assert distal.state is (SegmentState.STOP if reaction == "stop" else SegmentState.COMPLIANCE)
    assert distal.detected and distal.disk == DISK, (distal.disk, distal.level)
    force_local = _between_cycles(rig.service.contact.force_local,
                                  rig.service.names.index("distal"))
    assert np.allclose(force_local, FORCE_N, rtol=0.1, atol=1.0), force_local
    assert abs(distal.level - float(np.hypot(*FORCE_N))) < 2.5
    assert snap.segment("proximal").state is SegmentState.RUN, (
        "phantom proximal contact", [(e.segment, e.t, e.message) for e in rig.events("stop")])
    if weighting == "model_error":  # the fit was whitened by nonzero directions
        contact = rig.service.contact
        assert contact.uses_model_directions and np.abs(contact._dir_g).max() > 0.1
    first = rig.events(latched, "distal")[0]
    assert first.data["disk"] == DISK
    if reaction == "stop":
        assert wait(lambda: bool(rig.wire.commands_of(QuickStop)), 2.0)
    else:
        assert wait(lambda: bool(rig.wire.commands_of(ComplianceMode)), 2.0)
        cmd = rig.wire.commands_of(ComplianceMode)[0].command
        assert cmd.enable and cmd.segment == 2 and cmd.disk == DISK
        assert abs(np.linalg.norm(cmd.direction) - 1.0) < 2e-3
        # Along the estimated force in the robot base frame.
        expected = distal.wrench[:3] / np.linalg.norm(distal.wrench[:3])
        assert float(np.dot(cmd.direction, expected)) > 0.95
        assert not rig.wire.commands_of(QuickStop)


def test_coupled_chain_needs_one_estimator(rig_factory: Any) -> None:
    """The coupled chain is one observer: different estimators per segment are refused at
    build with the fix named."""
    from crguard.supervisor.service import ServiceError

    with pytest.raises(ServiceError, match="same `estimator`.*estimators.coupling"):
        rig_factory("segments.distal.estimator=jfd", "estimators.wrench.force_lead=false",
                    "estimators.wrench.level_lead=false")


SKIN_FUSION = ("estimators.coupling=per_segment", "segments.distal.estimator=skin_fusion",
               "segments.distal.skin_disks=[0, 1, 2, 3, 4, 5]",
               "estimators.skin_fusion={gain_per_s: 10.0, compile: false, "
               "velocity: {source: kalman}}",
               "estimators.wrench.force_lead=false",  # the force's lead is the GMO's alone
               "estimators.wrench.level_lead=false")


@pytest.mark.parametrize("residual", ["agrees", "absent"])
def test_skin_fusion_runs_in_the_loop(rig_factory: Any, residual: str) -> None:
    """`estimator: skin_fusion` on the distal segment reads the skin frames on the CAN bus
    every cycle. The skin reports 25 N at the 4th disk: with the contact also in the strings
    (pressed on quasi-statically to the pose under [20, −15] N) the fusion localizes at the
    skin's disk, sizes the force
    from both (inverse-variance: 25 N from each) and the diagnostic is "agree"; with the skin
    alone (robot at rest) the same disk, the skin-weighted magnitude (σ 2 N against 3 N:
    25·(1/4)/(1/4 + 1/9) = 17.3 N) and "skin without residual". Both STOP (over 12 N)."""
    from crguard.estimators.skin_fusion import AGREE, SKIN_WITHOUT_RESIDUAL, SkinFusion
    from crguard.supervisor.api.models import ContactPublic

    rig = rig_factory(*SKIN_FUSION, skin_disks=(0, 1, 2, 3, 4, 5))
    poses, torques = _poses(rig, (0.0, 0.0))
    rig.wire.set_pose(poses, torques)
    # the press, solved before the loop runs (the solves would hold the GIL against it)
    ramp = [_poses(rig, (a * FORCE_N[0], a * FORCE_N[1])) for a in np.linspace(0.1, 1, 10)]
    rig.start(settle_s=1.0)
    fusion = next(g.estimator for g in rig.service.groups if g.name == "skin_fusion")
    assert isinstance(fusion, SkinFusion)
    assert not rig.events("stop"), [e.message for e in rig.events()]
    assert fusion.disk[0] == 0 and fusion.diagnostic[0] == AGREE  # skin quiet, no residual
    if residual == "agrees":
        # pressed on over 0.5 s (quasi-static: the strings and the skin load up together)
        for k, (poses, torques) in enumerate(ramp):
            rig.wire.set_pose(poses, torques)
            rig.wire.skin[DISK - 1] = (True, 0.1 * (k + 1) * float(np.hypot(*FORCE_N)))
            time.sleep(0.05)
    rig.wire.skin[DISK - 1] = (True, float(np.hypot(*FORCE_N)))
    assert wait(lambda: bool(rig.events("stop", "distal")), 10.0), [
        e.message for e in rig.events()]
    time.sleep(1.0)  # the observer converges (1/K_o = 0.1 s)
    snap = rig.service.handle.snapshot()
    assert snap is not None
    distal = snap.segment("distal")
    assert distal.state is SegmentState.STOP and distal.disk == DISK
    assert fusion.disk[0] == DISK
    # published with the snapshot, the REST contact body and the events, by name
    stop = rig.events("stop", "distal")[-1]
    assert ContactPublic.of(distal, "N").diagnostic == distal.diagnostic
    assert snap.segment("proximal").diagnostic is None  # the proximal GMO has none
    if residual == "agrees":
        assert fusion.diagnostic[0] == AGREE and distal.diagnostic == "agree"
        # at the STOP (mid-ramp) the observer may still trail the skin by up to 1/K_o
        assert stop.data["diagnostic"] in ("agree", "skin_without_residual"), stop.data
        assert abs(distal.level - 25.0) < 2.5, distal.level
        force_local = rig.service.contact.force_local[rig.service.names.index("distal"), :2]
        assert np.allclose(force_local, FORCE_N, rtol=0.1, atol=1.0), force_local
    else:
        assert fusion.diagnostic[0] == SKIN_WITHOUT_RESIDUAL
        assert distal.diagnostic == "skin_without_residual"
        assert stop.data["diagnostic"] == "skin_without_residual"
        assert abs(distal.level - 25.0 * 0.25 / (0.25 + 1.0 / 9.0)) < 1.5, distal.level
    assert snap.segment("proximal").state is SegmentState.RUN, [
        (e.kind.value, e.segment, e.message) for e in rig.events()]


def test_skin_fusion_needs_a_skin_and_per_segment_observers(rig_factory: Any) -> None:
    from crguard.supervisor.service import ServiceError

    with pytest.raises(ServiceError, match="reads the sensory skin: configure sensors.skin"):
        rig_factory(*SKIN_FUSION[:2], *SKIN_FUSION[3:])
    with pytest.raises(ServiceError, match="estimators.coupling: per_segment"):
        rig_factory("segments.proximal.estimator=skin_fusion", *SKIN_FUSION[1:],
                    skin_disks=(0, 1, 2, 3, 4, 5))
