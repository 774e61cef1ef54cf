"""Sensory-skin fusion: better force than the GMO alone when the skin locates the contact, and
diagnostics that fire on each kind of disagreement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.offline.scenarios import ramp_torque, simulate_contact
from crguard.estimators.skin_fusion import (
    AGREE,
    RESIDUAL_WITHOUT_SKIN,
    SKIN_WITHOUT_RESIDUAL,
    SkinFusion,
)
from crguard.estimators.wrench import WrenchSolver
from crguard.segments import dynamics as dyn
from crguard.segments import load_robot

REFERENCE = Path(__file__).resolve().parents[2] / "configs" / "robots" / "reference.yaml"
F64 = torch.float64
DT = 2e-3  # 500 Hz keeps this module quick; the fusion logic is rate-independent
ONSET = 0.15
FORCE = torch.tensor([[20.0, -15.0, 0.0]], dtype=F64)


@pytest.fixture(scope="module")
def seg():
    return load_robot(REFERENCE).segments["distal"]


@pytest.fixture(scope="module")
def run(seg):
    s4 = torch.tensor([seg.disk_positions[3]], dtype=F64)
    torque = ramp_torque(torch.tensor([[0.4, -0.3]], dtype=F64), 0.5)
    return simulate_contact(seg.params, DT, 0.4, torque, s4, FORCE, onset_s=ONSET)


def _config(**kw):
    base = {"dt_s": DT, "gain_per_s": 20.0, "velocity": {"source": "given"},
            "skin_force_std_n": 1.0, "residual_force_std_n": 4.0, "residual_contact_n": 5.0}
    base.update(kw)
    return base


def test_fusion_beats_gmo_alone_when_skin_locates(seg, run):
    p = seg.params
    fusion = SkinFusion(p, _config(), segment_names=["distal"])
    gmo = MomentumObserver(p, {"dt_s": DT, "gain_per_s": 20.0, "velocity": {"source": "given"}})
    solver = WrenchSolver(p, seg.disk_positions)
    rng = np.random.default_rng(0)
    err_fusion, err_gmo = [], []
    for k, t in enumerate(run.t):
        in_contact = t >= ONSET - 1e-9
        skin_c = np.zeros((1, 6), dtype=bool)
        skin_f = np.zeros((1, 6))
        if in_contact:
            skin_c[0, 3] = True
            skin_f[0, 3] = 25.0 + rng.normal(0.0, 1.0)  # |[20, −15]| = 25 N, skin noise 1 N
        fusion.set_skin(skin_c, skin_f)
        q, qd, tau = run.q[k], run.qd[k], run.tau[k]
        fusion.step(float(t), q, tau, qd)
        r = gmo.step(float(t), q, tau, qd)
        jac = dyn.kinematics(p, q).jacobian[:, p.disk_nodes[0]]
        loc = solver.localize(r.force, jac)
        if t >= ONSET + 0.02:
            truth = FORCE[0, :3].numpy()
            err_fusion.append(np.linalg.norm(fusion.force_local[0] - truth))
            err_gmo.append(np.linalg.norm(loc.wrench[0, :3] - truth))
    rmse_f = float(np.sqrt(np.mean(np.square(err_fusion))))
    rmse_g = float(np.sqrt(np.mean(np.square(err_gmo))))
    assert fusion.disk[0] == 4
    assert rmse_f < 0.5 * rmse_g, (rmse_f, rmse_g)
    assert fusion.diagnostic[0] == AGREE


def test_skin_without_residual_fires(seg, run):
    """Skin reports contact at disk 2 before any contact exists (a skin fault or light touch)."""
    fusion = SkinFusion(seg.params, _config(), segment_names=["distal"])
    flags = np.zeros((1, 6), dtype=bool)
    flags[0, 1] = True
    for k, t in enumerate(run.t[: int(ONSET / DT) - 5]):
        fusion.set_skin(flags, np.full((1, 6), 3.0))
        fusion.step(float(t), run.q[k], run.tau[k], run.qd[k])
    assert fusion.diagnostic[0] == SKIN_WITHOUT_RESIDUAL


def test_residual_without_skin_fires(seg, run):
    """A real contact the skin does not feel (uncovered area): the residual alone says contact."""
    fusion = SkinFusion(seg.params, _config(), segment_names=["distal"])
    seen = []
    for k, t in enumerate(run.t):
        fusion.set_skin(np.zeros((1, 6), dtype=bool), np.zeros((1, 6)))
        fusion.step(float(t), run.q[k], run.tau[k], run.qd[k])
        seen.append(int(fusion.diagnostic[0]))
    assert seen[int(ONSET / DT) - 5] == AGREE  # before the contact: quiet
    assert seen[-1] == RESIDUAL_WITHOUT_SKIN


@pytest.mark.parametrize("hold_s", [0.0, 0.02])
def test_residual_without_skin_waits_for_its_hold(seg, run, hold_s):
    """The diagnostic reads residual_without_skin once the residual has said contact, with no
    skin contact, for ``residual_without_skin_hold_s``: from the first sample at 0 s, one
    hold later otherwise."""
    fusion = SkinFusion(seg.params, _config(residual_without_skin_hold_s=hold_s),
                        segment_names=["distal"])
    first_contact = first_diagnostic = None
    for k, t in enumerate(run.t):
        fusion.set_skin(np.zeros((1, 6), dtype=bool), np.zeros((1, 6)))
        fusion.step(float(t), run.q[k], run.tau[k], run.qd[k])
        if first_contact is None and fusion.residual_force_n[0] > 5.0:
            first_contact = float(t)
        if first_diagnostic is None and fusion.diagnostic[0] == RESIDUAL_WITHOUT_SKIN:
            first_diagnostic = float(t)
    assert first_contact is not None and first_diagnostic is not None
    assert first_diagnostic - first_contact == pytest.approx(hold_s, abs=1e-9)


def test_a_skin_frame_behind_the_strings_is_no_disagreement(seg, run):
    """The skin's frame of the press reaches the loop 10 ms (5 samples) after the residual
    says contact (the strings' frame came first): within the hold, so the diagnostic never
    reads residual_without_skin and ends at agree."""
    fusion = SkinFusion(seg.params, _config(), segment_names=["distal"])
    crossed_at = None
    seen = []
    for k, t in enumerate(run.t):
        flags = np.zeros((1, 6), dtype=bool)
        force = np.zeros((1, 6))
        if crossed_at is not None and k >= crossed_at + 5:
            flags[0, 3], force[0, 3] = True, 25.0
        fusion.set_skin(flags, force)
        fusion.step(float(t), run.q[k], run.tau[k], run.qd[k])
        if crossed_at is None and fusion.residual_force_n[0] > 5.0:
            crossed_at = k
        seen.append(int(fusion.diagnostic[0]))
    assert crossed_at is not None
    assert RESIDUAL_WITHOUT_SKIN not in seen
    assert seen[-1] == AGREE and fusion.disk[0] == 4
