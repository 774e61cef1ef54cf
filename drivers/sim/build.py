"""Build-time pieces of the simulated robot: its contact layout and its plant stepper by name.

``contact_layout`` places the scenario's scripted contacts in the fixed (P, C) layout the plant
reads each step. ``build_plant`` turns ``"model"``, ``"compiled"``, ``"momentum"``,
``"momentum_compiled"`` or ``"linearized"`` into a ``PlantStepper`` of the model (the
simulated robot's module docstring, *Plants*), behind the coupled chain's adapter when the
robot is one chain.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from crguard.segments import Contacts
from crguard.segments.chain import disk_arc_lengths
from crguard.segments.dynamics import Model
from crguard.segments.evaluator import Evaluator
from crguard.segments.simulate import MomentumPlant

from ..base import DriverConfigError
from .plant import (
    CoupledPlant,
    EvaluatorForward,
    ForwardDynamics,
    LinearizedPlant,
    ModelPlant,
    PlantStepper,
)
from .scenario import Contact, Physics

__all__ = ["build_plant", "contact_layout"]


def contact_layout(contacts: Sequence[Contact], names: list[str], disk_s: list[np.ndarray],
                   dtype: torch.dtype, device: torch.device
                   ) -> tuple[list[list[int]], Contacts | None, np.ndarray]:
    """The scripted ``contacts`` by segment row (``names``; ``disk_s``: per row the disks' arc
    lengths, m): per row the indices of its contacts, the plant's ``Contacts`` (arc lengths
    (P, C) m, wrenches zero; None without contacts) and the (P, max(C, 1), 6) wrench array
    whose values are copied into them each step."""
    n_seg = len(names)
    per_seg: list[list[int]] = [[] for _ in range(n_seg)]
    for i, c in enumerate(contacts):
        per_seg[names.index(c.segment)].append(i)
    n_slots = max((len(x) for x in per_seg), default=0)
    wrench_np = np.zeros((n_seg, max(n_slots, 1), 6))
    if not n_slots:
        return per_seg, None, wrench_np
    s = np.zeros((n_seg, n_slots))
    for k, slots in enumerate(per_seg):
        s[k, :] = disk_s[k][-1]
        for j, ci in enumerate(slots):
            s[k, j] = disk_s[k][contacts[ci].disk - 1]
    tensors = Contacts(torch.as_tensor(s, dtype=dtype, device=device),
                       torch.zeros(wrench_np.shape, dtype=dtype, device=device))
    return per_seg, tensors, wrench_np


def build_plant(plant: str, model: Model, chain: CoupledPlant | None, q0: torch.Tensor,
                gravity: torch.Tensor | None, n_model: int, physics: Physics,
                forward: ForwardDynamics | None, dtype: torch.dtype) -> PlantStepper:
    """The plant ``plant`` names for ``model`` (``n_model`` batch rows; the chain's when
    ``chain`` is set, which then wraps it), started at the pose ``q0`` (P, n) 1/m, with the
    gravity override ``gravity``, ``physics``' integrator and friction, ``forward`` for the
    ``"model"`` plant, and ``dtype`` for the compile warm-up."""
    q0_model = q0 if chain is None else chain.to_chain(q0)
    stepper: PlantStepper
    if plant == "model":
        stepper = ModelPlant(model, physics.integrator, physics.with_friction, gravity, forward)
    elif plant == "compiled":
        stepper = ModelPlant(model, physics.integrator, physics.with_friction, gravity,
                             EvaluatorForward(Evaluator(
                                 model, n_model, compile=True, forward=True,
                                 with_friction=physics.with_friction)))
        # compile now, in the plant's own calling mode (no_grad; a grad-mode warm-up
        # would be recompiled at the first physics step)
        stepper(q0_model, torch.zeros_like(q0_model),
                torch.zeros(n_model, int(model.capstan_jac.shape[-2]), dtype=dtype,
                            device=q0.device), None, 0.0)
    elif plant in ("momentum", "momentum_compiled"):
        # the observers' own cycle terms, one evaluation per step (segments.simulate);
        # compiled: built (and compiled) here, before the robot reports ready
        stepper = MomentumPlant(model, n_model, compile=plant == "momentum_compiled",
                                with_friction=physics.with_friction, gravity_base=gravity)
    elif plant == "linearized":
        disk_s = disk_arc_lengths(model).expand(n_model, -1).contiguous()
        stepper = LinearizedPlant(model, q0_model, disk_s, gravity,
                                  with_friction=physics.with_friction)
    else:
        raise DriverConfigError(f"plant must be 'model', 'compiled', 'momentum', "
                                f"'momentum_compiled', 'linearized' or a "
                                f"callable, got {plant!r}")
    if chain is not None:
        chain.inner = stepper
        return chain
    return stepper
