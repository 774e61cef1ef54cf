"""The loop's sensing stage against closed-form shapes: the least-squares shape solve of the
string readings of a known bend, and the plausibility bound on the curvature."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from crguard.configs import shipped
from crguard.segments import load_robot
from crguard.supervisor.events import Fault
from crguard.supervisor.sensing_stage import SensingStage


@pytest.fixture(scope="module")
def stage_and_robot() -> tuple[SensingStage, object]:
    robot = load_robot(shipped("robots", "reference.yaml"))
    return SensingStage(robot, ["proximal", "distal"]), robot


def _arc(kappa_x: float, kappa_y: float) -> np.ndarray:
    """A constant-curvature bend: only the T0 modes (ψ_0 = 1), 1/m."""
    q = np.zeros(6)
    q[0], q[3] = kappa_x, kappa_y
    return q


def test_the_shape_solve_returns_the_bend_its_readings_came_from(stage_and_robot: tuple
                                                                 ) -> None:
    stage, robot = stage_and_robot
    q_true = np.stack([_arc(1.5, -0.5), np.array([0.3, -1.0, 0.4, 0.8, 0.2, -0.6])])
    z = np.stack([robot.segments[s].sensor_readings(torch.from_numpy(q_true[i:i + 1]))[0]
                  .numpy() for i, s in enumerate(("proximal", "distal"))])
    q = np.zeros((2, 6))
    stage.shape(z, q)
    np.testing.assert_allclose(q, q_true, atol=1e-9)


def test_a_bend_past_the_backbones_strain_limit_is_implausible(stage_and_robot: tuple) -> None:
    """A 6 mm rod at 8 % strain: |κ| ≤ 2·0.08/0.006 = 26.7 1/m anywhere along the segment."""
    stage, robot = stage_and_robot
    backbone = robot.segments["distal"].config.backbone
    limit = 2.0 * backbone.max_strain / backbone.diameter_m
    assert limit == pytest.approx(26.67, rel=1e-3)
    c, s = math.cos(0.7), math.sin(0.7)  # the bend's plane: curvature magnitude is what counts
    q = np.stack([_arc(0.95 * limit * c, 0.95 * limit * s), _arc(1.05 * limit * c,
                                                                 1.05 * limit * s)])
    assert stage.implausible(q).tolist() == [False, True]
    # T2 peaks at the segment's ends (T2(±1) = 1) and is −1 in the middle: a bend that stays
    # within the limit on average but not at the tip is caught at the tip
    tip = np.zeros((2, 6))
    tip[:, 2] = [0.95 * limit, 1.05 * limit]
    assert stage.implausible(tip).tolist() == [False, True]
    # the reference robot's whole working range (a 360° capstan turn bends ~42°) is plausible
    working = np.stack([_arc(math.radians(42.0) / 0.32, 0.0), _arc(0.0, -3.0)])
    assert stage.implausible(working).tolist() == [False, False]
    nan = np.full((2, 6), math.nan)
    assert stage.implausible(nan).tolist() == [False, False]  # non-finite faults on its own


def test_the_fault_bits_are_the_slack_and_the_shape_tests(stage_and_robot: tuple) -> None:
    stage, _ = stage_and_robot
    slack_tau = float(stage.slack_torque[0, 0]) * 1.01  # just past the slack torque, N·m
    q = np.stack([_arc(0.5, 0.0), _arc(100.0, 0.0)])
    tau = np.array([[slack_tau, 0.0], [0.0, 0.0]])
    faults = stage.faults(q, tau)
    assert faults.tolist() == [int(Fault.TENDON_SLACK), int(Fault.SENSOR_IMPLAUSIBLE)]
    tau[1, 1] = -slack_tau
    assert stage.faults(q, tau).tolist() == [
        int(Fault.TENDON_SLACK), int(Fault.TENDON_SLACK | Fault.SENSOR_IMPLAUSIBLE)]
    assert stage.faults(np.zeros((2, 6)), np.zeros((2, 2))).tolist() == [0, 0]
