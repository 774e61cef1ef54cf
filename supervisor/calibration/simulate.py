"""A recorded chirp, and the coupled chain driven by its recorded capstan torques.

:class:`Recording` holds what a calibration reads: the sample times (s), the chain's modal
coefficients as sensed (1/m, proximal segment first, then distal) and the four capstan
torques (N·m, the motors' measured torques). :func:`load_recording` reads them from a replay
CSV (:mod:`crguard.estimators.offline.replay`'s format: ``t, <seg>.q0…, <seg>.tau0, <seg>.tau1``).

:class:`ChirpSimulator` integrates the full nonlinear chain (tendon friction included,
:class:`crguard.segments.draws.ChainDynamics`, semi-implicit Euler in momentum form) from the
recorded first sample, at rest, with the recorded torques held over each sample interval, in
substeps that keep ``ω_max·h ≤ 1`` for the stiffest row: one parameter set per batch row, all
rows in one call. The torque over ``[t_k, t_{k+1})`` is the sample at ``t_{k+1}`` (each
sample is the mean over the interval that ends at it; instantaneous samples of a PD-driven
torque alias the chain's fast modes, and the open-loop simulation then departs from the robot
by ~0.2 1/m over a chirp). Driving the model with torques, not capstan angles through a
controller, is what makes the stiffness observable: a tracked capstan angle fixes the tendon
length, hence the bending, whatever EI is.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from crguard.estimators.offline.replay import load_columns
from crguard.segments import Robot
from crguard.segments.chain import chain_params
from crguard.segments.config import RobotConfig
from crguard.segments.draws import ChainDynamics, highest_mode_rad_s, stack_chains
from crguard.supervisor.detection.plant import STABILITY_MARGIN, gravity_for

from .chirp import write_csv
from .fit import noise_std

#: rows per call of the compiled model package: a simulator of more rows runs it in chunks
#: (one package, built once and cached, serves every calibration)
CHUNK = 16


class CalibrationError(ValueError):
    """A calibration input or setting that cannot be used; the message says why and the fix."""


class Cancelled(RuntimeError):
    """A simulation stopped by :attr:`ChirpSimulator.cancel` (Ctrl-C)."""


@dataclass(frozen=True)
class Recording:
    t: np.ndarray  # (T,) s
    q: np.ndarray  # (T, n) chain modal coefficients as sensed, 1/m (parent first)
    tau: np.ndarray  # (T, 4) capstan torques, N·m (parent's two, then the child's), each
    # sample the mean over the interval that ends at it (a motor driver's current averaged
    # over the sample period)
    segments: tuple[str, str]  # (parent, child)
    source: str = ""

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])


def chain_segments(cfg: RobotConfig) -> tuple[str, str]:
    """(parent, child) of a coupled two-segment robot; CalibrationError otherwise."""
    if cfg.coupling is None or len(cfg.segments) != 2:
        raise CalibrationError("calibration fits the coupled two-segment chain: the robot file "
                               "needs two segments and a `coupling:` section")
    return cfg.coupling.parent, cfg.coupling.child


def recording_columns(cfg: RobotConfig) -> list[str]:
    """The CSV columns a calibration reads (besides ``t``), in :class:`Recording` order."""
    names = chain_segments(cfg)
    q = [f"{s}.q{i}" for s in names for i in range(2 * cfg.segments[s].n_modes)]
    return q + [f"{s}.tau{k}" for s in names for k in range(2)]


def load_recording(path: str | Path, cfg: RobotConfig) -> Recording:
    """Read a chirp recording; CalibrationError (naming the file and what is missing)."""
    path = Path(path)
    if path.suffix == ".rrd":
        raise CalibrationError(
            f"{path}: a service recording does not hold the loop's raw inputs (string lengths, "
            "capstan angles, torques at the loop rate); calibrate from a replay CSV with "
            f"columns t, {', '.join(recording_columns(cfg)[:2])}, …, <segment>.tau0, tau1")
    cols = recording_columns(cfg)
    try:
        t, values = load_columns(path, cols)
    except ValueError as exc:
        raise CalibrationError(str(exc)) from None
    if len(t) < 50:
        raise CalibrationError(f"{path}: {len(t)} samples; a chirp recording has thousands "
                               "(6 s at the sensor rate)")
    n = len(cols) - 4
    return Recording(t=t - t[0], q=values[:, :n], tau=values[:, n:],
                     segments=chain_segments(cfg), source=str(path))


def write_recording(path: str | Path, rec: Recording, cfg: RobotConfig) -> None:
    """``rec`` as a replay CSV (``t`` then :func:`recording_columns`, full precision)."""
    cols = recording_columns(cfg)
    values = np.concatenate([rec.q, rec.tau], axis=1)
    if values.shape[1] != len(cols):
        raise CalibrationError(f"the recording has {values.shape[1]} columns; {cfg.name} "
                               f"needs {len(cols)}")
    write_csv(Path(path), rec.t, dict(zip(cols, values.T, strict=True)))


class ChirpSimulator:
    """``rows`` parameter sets of ``cfg``'s chain, together, each driven by the torques of one
    of ``recs`` (recordings on one time grid: one, or one per fit run side by side).

    ``compile=True`` runs one AOTInductor package of :data:`CHUNK` rows (built once, then
    loaded from the on-disk cache the service uses; ``rows`` is at least that many);
    ``compile=False`` the same function eager."""

    def __init__(self, cfg: RobotConfig, recs: Sequence[Recording], rows: int,
                 compile: bool = True) -> None:
        chain_segments(cfg)
        t = recs[0].t
        for rec in recs[1:]:
            if rec.t.shape != t.shape or not np.allclose(rec.t, t, rtol=0, atol=1e-9):
                raise CalibrationError("recordings simulated together need one time grid")
        self.cfg = cfg
        self.t = t
        self.rows = max(int(rows), CHUNK)
        self.reference = chain_params(cfg)
        stacked = stack_chains([self.reference] * self.rows)
        self.dynamics = ChainDynamics(stacked, compile=compile, chunk=CHUNK)
        self.gravity = gravity_for(Robot(cfg), "mounted", self.rows)
        self.q0 = torch.from_numpy(np.stack([r.q[0] for r in recs]))  # (G, n)
        self.tau = torch.from_numpy(np.stack([r.tau for r in recs], axis=1))  # (T, G, 4)
        self.dt = np.diff(t)
        self.cancel = threading.Event()  # set: a running or later run() raises Cancelled
        # each recording's measurement noise (second differences, :func:`fit.noise_std`):
        # torques (G, 4), N·m, and modal coefficients (G, n), 1/m, for re-noised runs
        self.tau_std = torch.from_numpy(np.stack([noise_std(r.tau) for r in recs]))
        self.q_std = torch.from_numpy(np.stack([noise_std(r.q) for r in recs]))

    def substeps(self, stacked: object) -> int:
        """Substeps per sample interval for the stiffest row of ``stacked``."""
        omega = highest_mode_rad_s(self.reference, stacked, self.q0[:1])  # type: ignore[arg-type]
        return max(1, math.ceil(omega * float(self.dt.max()) / STABILITY_MARGIN))

    def run(self, cfgs: Sequence[RobotConfig], groups: Sequence[int] | None = None,
            on_sample: Callable[[int], None] | None = None,
            noise_seed: int | None = None) -> np.ndarray:
        """Simulated modal coefficients (len(cfgs), T, n) at the recordings' sample times,
        row ``i`` driven by recording ``groups[i]`` (default: the first). With
        ``noise_seed``, every row's torques and start state get fresh white noise of its
        recording's own measurement noise (the input noise a fit's result inherits); a
        re-noised row that diverges is NaN instead of an error."""
        if not 0 < len(cfgs) <= self.rows:
            raise ValueError(f"run: 1 to {self.rows} parameter sets, got {len(cfgs)}")
        group = list(groups) if groups is not None else [0] * len(cfgs)
        if len(group) != len(cfgs):
            raise ValueError("run: one recording index per parameter set")
        chains = [chain_params(c) for c in cfgs]
        pad = self.rows - len(chains)
        chains += [chains[-1]] * pad  # the package's batch is fixed
        group += [group[-1]] * pad
        stacked = stack_chains(chains)
        self.dynamics.set_params(stacked)
        sub = self.substeps(stacked)
        n_t, n = len(self.t), self.q0.shape[1]
        out = np.empty((self.rows, n_t, n))
        index = torch.tensor(group)
        q = self.q0[index].clone()
        qd = torch.zeros_like(q)
        kappa = torch.zeros_like(q)
        tau_all = self.tau[:, index].contiguous()  # (T, rows, 4)
        if noise_seed is not None:
            gen = torch.Generator().manual_seed(int(noise_seed))
            tau_all = tau_all + self.tau_std[index] * torch.randn(
                tau_all.shape, generator=gen, dtype=tau_all.dtype)
            q = q + self.q_std[index] * torch.randn(q.shape, generator=gen, dtype=q.dtype)
        out[:, 0] = q.numpy()
        start = q.clone()
        diverged = torch.zeros(self.rows, dtype=torch.bool)
        for k in range(n_t - 1):
            if self.cancel.is_set():
                raise Cancelled("the calibration was interrupted")
            tau = tau_all[k + 1]  # the mean over [t_k, t_{k+1})
            h = float(self.dt[k]) / sub
            for _ in range(sub):
                q, qd = self.dynamics.step(q, qd, tau, self.gravity, kappa, h)
            bad = ~torch.isfinite(q).all(dim=1) | ~torch.isfinite(qd).all(dim=1)
            if bad.any():
                if noise_seed is None:
                    raise CalibrationError(f"the simulation diverged at t = {self.t[k + 1]:.3f}"
                                           " s (a parameter set far outside the robot's range)")
                diverged |= bad  # a re-noised row: dropped (NaN), the others go on
                q = torch.where(bad[:, None], start, q)
                qd = torch.where(bad[:, None], torch.zeros_like(qd), qd)
            out[:, k + 1] = q.numpy()
            if on_sample is not None:
                on_sample(k + 1)
        out[diverged.numpy()] = np.nan
        return out[:len(cfgs)]
