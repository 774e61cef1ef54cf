"""Shared fixtures for the estimator tests: the reference robot and cached simulated scenarios.

Simulating the segment model is the expensive part of these tests, so each scenario is
simulated once per session and cached on disk (pytest's cache dir) under a key that hashes the
model's source, the robot file and the scenario's arguments: any change to the model
re-simulates.
"""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from crguard.estimators.offline import series
from crguard.estimators.offline.scenarios import ContactRun, ramp_torque, simulate_contact
from crguard.segments import load_robot

ROOT = Path(__file__).resolve().parents[2]
ROBOT_FILE = ROOT / "configs" / "robots" / "reference.yaml"
DISK4_S = 0.2133333333333333  # the 4th disk of the reference distal segment, m
ISSUE_FORCE = (20.0, -15.0, 0.0)  # N, local disk frame (issue 3)
ISSUE_TORQUE_RATE = (1.2, -0.8)  # N·m per s: capstan torques ramping from zero


def logged_inputs() -> series.Inputs:
    """`data/replay_log.csv` (the distal segment of :func:`issue_run`, 0.45–0.76 s at 1 kHz,
    [20, −15] N at disk 4 from 0.5 s) as a replay's inputs: ``t``, ``q`` (T, 1, 6), ``τ``
    (T, 1, 2)."""
    with open(Path(__file__).parent / "data" / "replay_log.csv", newline="") as fh:
        body = [[float(v) for v in row[:9]] for row in list(csv.reader(fh))[1:]]
    a = np.asarray(body)
    return series.Inputs(a[:, 0].copy(), torch.from_numpy(a[:, 1:7].copy()).reshape(-1, 1, 6),
                         torch.from_numpy(a[:, 7:9].copy()).reshape(-1, 1, 2))


def _model_hash(extra: str) -> str:
    h = hashlib.sha256()
    for f in sorted((ROOT / "segments").glob("*.py")):
        h.update(f.read_bytes())
    h.update(ROBOT_FILE.read_bytes())
    h.update((ROOT / "estimators" / "offline" / "scenarios.py").read_bytes())
    h.update(extra.encode())
    return h.hexdigest()[:20]


def cached_run(cache: Any, name: str, segment: str, **kwargs: Any) -> ContactRun:
    robot = load_robot(ROBOT_FILE)
    params = robot.segments[segment].params
    key = _model_hash(repr(sorted((k, repr(v)) for k, v in kwargs.items())) + segment)
    folder = Path(cache.mkdir("crguard-estimators"))
    path = folder / f"{name}-{key}.pt"
    if path.exists():
        return ContactRun(**torch.load(path, weights_only=False))
    rate = torch.tensor([kwargs.pop("torque_rate")], dtype=torch.float64)
    s_c = torch.tensor(kwargs.pop("s_c"), dtype=torch.float64)
    force = torch.tensor(kwargs.pop("force"), dtype=torch.float64)
    run = simulate_contact(params, torque=ramp_torque(rate, 1.0), s_c=s_c, force=force,
                           **kwargs)
    torch.save(run.__dict__, path)
    return run


@pytest.fixture(scope="package", autouse=True)
def one_torch_thread():  # type: ignore[no-untyped-def]
    """The estimators evaluate many tiny tensors: on a small shared CPU, intra-op threads only
    contend (measured: a Kalman update 4.5 ms with 2 threads, 0.7 ms with 1). Restored after
    this package's tests."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def robot():  # type: ignore[no-untyped-def]
    return load_robot(ROBOT_FILE)


@pytest.fixture(scope="session")
def distal(robot):  # type: ignore[no-untyped-def]
    return robot.segments["distal"]


@pytest.fixture(scope="session")
def issue_run(request: pytest.FixtureRequest) -> ContactRun:
    """Issue 3's scenario: distal segment, [20, −15] N at disk 4 from t = 0.5 s, torques
    ramping; sampled at 1 kHz from 0.45 s to 0.76 s (RK4 at 2 ms, Hermite-interpolated)."""
    return cached_run(request.config.cache, "issue", "distal", dt=1e-3, t_end=0.76,
                      torque_rate=ISSUE_TORQUE_RATE, s_c=[DISK4_S], force=[ISSUE_FORCE],
                      onset_s=0.5, t_start=0.45, dt_sim=2e-3, coarse_dt=7.5e-3)


@pytest.fixture(scope="session")
def fine_run(request: pytest.FixtureRequest) -> ContactRun:
    """A short run sampled at 4 kHz (RK4 at the sample period): contact on from t = 0."""
    return cached_run(request.config.cache, "fine", "distal", dt=2.5e-4, t_end=0.012,
                      torque_rate=ISSUE_TORQUE_RATE, s_c=[DISK4_S], force=[ISSUE_FORCE],
                      onset_s=0.0)


class ReplayTerms:
    """Observer model terms precomputed for a whole trajectory in one batched model call and
    replayed cycle by cycle (the states a given-velocity or backward-difference GMO visits are
    known in advance). Raises if the observer asks for any other state."""

    def __init__(self, params, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor) -> None:  # type: ignore[no-untyped-def]
        from crguard.estimators.model_terms import observer_terms

        t, r, n = q.shape
        with torch.no_grad():
            terms = observer_terms(params, q.reshape(t * r, n), qd.reshape(t * r, n),
                                   tau.reshape(t * r, 2))
        self.mass = terms.mass.view(t, r, n, n)
        self.beta = terms.beta.view(t, r, n)
        self.momentum = terms.momentum.view(t, r, n)
        self.q, self.qd = q, qd
        self.k = 0

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor):  # type: ignore[no-untyped-def]
        from crguard.estimators.model_terms import ObserverTerms

        k = self.k
        self.k += 1
        if not (torch.allclose(q, self.q[k], rtol=0, atol=1e-12)
                and torch.allclose(qd, self.qd[k], rtol=0, atol=1e-9)):
            raise AssertionError(f"observer asked for a state other than the trajectory's at {k}")
        return ObserverTerms(self.mass[k], self.beta[k], self.momentum[k], None)


def backward_velocity(q: torch.Tensor, dt: float) -> torch.Tensor:
    """What BackwardDifference produces for the sample sequence q (T, R, n)."""
    qd = torch.zeros_like(q)
    qd[1:] = (q[1:] - q[:-1]) * (1.0 / dt)
    return qd
