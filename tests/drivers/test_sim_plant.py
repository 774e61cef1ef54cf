"""The linearized plant's numpy step (the simulated robot's 1 kHz physics) against its torch
form, and against the physics it linearizes: its rest state is the model's static equilibrium."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from crguard.drivers.sim.plant import LinearizedPlant, static_equilibrium
from crguard.segments import Contacts, load_robot
from crguard.segments.chain import disk_arc_lengths

ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "reference.yaml"
F64 = torch.float64


def _torch_step(plant: LinearizedPlant, *args):  # type: ignore[no-untyped-def]
    plant._fast = False
    try:
        return plant(*args)
    finally:
        plant._fast = True


def test_numpy_step_equals_the_torch_step_for_segments_and_the_chain() -> None:
    """Friction on: both steps call the same frozen-path friction."""
    robot = load_robot(ROBOT)
    g = torch.Generator().manual_seed(5)
    for params, b in ((robot.stacked_params(["proximal", "distal"]), 2), (robot.chain(), 1)):
        n = params.n_coords
        q_lin = 0.3 * torch.randn(b, n, generator=g, dtype=F64)
        disks = disk_arc_lengths(params).expand(b, -1).contiguous()
        plant = LinearizedPlant(params, q_lin, disks, with_friction=True)
        assert plant._fast and plant.friction is not None
        q = q_lin + 0.05 * torch.randn(b, n, generator=g, dtype=F64)
        qd = torch.randn(b, n, generator=g, dtype=F64)
        tau = torch.randn(b, int(params.capstan_jac.shape[-2]), generator=g, dtype=F64)
        contacts = Contacts(disks[:, 3:4].clone(), torch.randn(b, 1, 6, generator=g, dtype=F64))
        for c in (None, contacts):
            fast = plant(q, qd, tau, c, 1e-3)
            ref = _torch_step(plant, q, qd, tau, c, 1e-3)
            for x, y in zip(fast, ref, strict=True):
                assert x.dtype == F64 and x.shape == y.shape
                assert torch.allclose(x, y, rtol=1e-12, atol=1e-12)


def test_linearized_rest_state_is_the_static_equilibrium() -> None:
    """Linearized about the model's equilibrium under gravity, the plant stays there: q̈ = 0
    at q_lin with zero rate and the holding torque (here: free capstans, τ = 0)."""
    robot = load_robot(ROBOT)
    p = robot.segments["distal"].params
    q_eq = static_equilibrium(p, lambda theta, rows: np.zeros_like(theta), tolerance=1e-12)
    plant = LinearizedPlant(p, q_eq, disk_arc_lengths(p))
    dt = 1e-3
    q, qd = plant(q_eq, torch.zeros_like(q_eq), torch.zeros(1, 2, dtype=F64), None, dt)
    # q̈ at the rest state against the acceleration gravity alone would cause there
    free_fall = (plant.mass_inv @ plant.gravity0.unsqueeze(-1)).abs().max()
    assert float((qd / dt).abs().max()) < 1e-6 * float(free_fall)
    assert torch.allclose(q, q_eq, rtol=0, atol=1e-6 * float(free_fall) * dt * dt)


def test_frozen_path_friction_is_the_model_friction_at_its_pose() -> None:
    """At the pose it was frozen at, FrozenPathFriction is the model's tendon friction
    (dyn.friction_terms) for any rates and torques, on stacked segments and on the chain;
    away from it the difference is first order in the pose change. At rest it is zero, so
    the linearized plant's rest state is still its equilibrium."""
    from crguard.drivers.sim.plant import FrozenPathFriction
    from crguard.segments import dynamics as dyn

    robot = load_robot(ROBOT)
    g = torch.Generator().manual_seed(9)
    for params, b in ((robot.stacked_params(["proximal", "distal"]), 2), (robot.chain(), 1)):
        n = params.n_coords
        a = int(params.capstan_jac.shape[-2])
        q_lin = 0.3 * torch.randn(b, n, generator=g, dtype=F64)
        frozen = FrozenPathFriction(params, q_lin)
        kin = dyn.kinematics(params, q_lin)
        for scale in (1e-4, 0.01, 1.0):  # rates across the tanh's knee and into saturation
            qd = scale * torch.randn(b, n, generator=g, dtype=F64)
            tau = torch.randn(b, a, generator=g, dtype=F64)
            ref = dyn.friction_terms(params, kin, qd, tau).generalized
            got = frozen(qd.numpy(), tau.numpy())
            np.testing.assert_allclose(got, ref.numpy(), rtol=1e-10,
                                       atol=1e-12 * float(ref.abs().max()))
        assert not frozen(np.zeros((b, n)), np.zeros((b, a))).any()
        q_far = q_lin + 1e-3 * torch.randn(b, n, generator=g, dtype=F64)
        qd = 0.1 * torch.randn(b, n, generator=g, dtype=F64)
        tau = torch.randn(b, a, generator=g, dtype=F64)
        ref = dyn.friction_terms(params, dyn.kinematics(params, q_far), qd, tau).generalized
        gap = np.abs(frozen(qd.numpy(), tau.numpy()) - ref.numpy()).max()
        assert gap < 0.05 * float(ref.abs().max())  # the pose moved by 1e-3 /m
