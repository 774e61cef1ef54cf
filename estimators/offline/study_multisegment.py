"""The paper's two-segment experiment replica: per-segment estimation against the coupled chain.

Ground truth is the coupled chain (the real robot is one mechanism): both segments horizontal
(reference mounting), the proximal segment bent by its capstans while the distal one moves, and
a point contact at the distal 4th spacer disk that builds up as the robot presses into a force
sensor and decays as it moves away (paper §13). Estimators, all GMOs on the true state
(noise-free, so the differences are model differences):

- **per-segment** (the paper's): proximal GMO on the proximal model with the distal side lumped
  at its end disk and the distal motors' reaction wrench as a known input; distal GMO on the
  distal model with its base gravity taken from the sensed proximal pose. Each localizes over its
  own six disks.
- **coupled**: one GMO on the chain ``[q_p; q_d]`` (elbow locked) and localization over all
  twelve disks, which also names the touched segment.

Known generalized inputs missing from a plugin's ``β`` (the reaction wrench, the gravity
direction change) enter the residual linearly, so they are removed exactly by running them
through the observer's own first-order filter (:class:`KnownInputFilter`).

Outputs: CSV of the replica's time series, PNG plots (estimated vs true force; maximum curvature
and non-circularity ``β = (u_max − u_min)/u_max`` per segment, like the paper's Figures 12–13),
a printed table, and a summary dict (RMSE in N).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from crguard.segments import Contacts, RobotConfig
from crguard.segments import dynamics as dyn
from crguard.segments.chain import (
    ChainParams,
    chain_params,
    distal_gravity_base,
    per_segment_params,
    reaction_axes,
    reaction_generalized_force,
)
from crguard.segments.kinematics import node_kinematics
from crguard.segments.simulate import simulate_rk4

from ..gmo import MomentumObserver
from ..wrench import WrenchSolver

F64 = torch.float64


@dataclass(frozen=True)
class ReplicaSettings:
    dt_s: float = 2e-3  # sample period (500 Hz; the paper's experiment sampled at ~100 Hz)
    duration_s: float = 1.6
    press_start_s: float = 0.3  # contact force starts building
    peak_s: float = 0.7  # robot reaches the sensor
    release_s: float = 1.3  # robot has moved away
    peak_force_n: tuple[float, float] = (-18.0, 12.0)  # local frame of the distal 4th disk
    gain_per_s: float = 25.0
    trial_force_n: float = 20.0  # magnitude of the segment-identification trials
    #: force directions per disk in the identification trials (0: the replica alone)
    trial_directions: int = 2


class KnownInputFilter:
    """The GMO's response to a known extra term ``u`` of ``β`` (removed from the residual).

    The discrete GMO is linear in ``β``; adding ``u`` to ``β`` changes the residual by
    ``−f`` with ``f_k = f_{k−1} + K_o (½(u_k + u_{k−1}) − f_{k−1}) dt`` (trapezoidal ``β``).
    """

    def __init__(self, shape: tuple[int, ...], gain: float, dt: float) -> None:
        self.f = torch.zeros(shape, dtype=F64)
        self._u_prev: torch.Tensor | None = None
        self.k, self.dt = gain, dt

    def step(self, u: torch.Tensor) -> torch.Tensor:
        if self._u_prev is None:  # the observer starts at zero on its first sample
            self._u_prev = u.clone()
            return self.f
        self.f = self.f + self.k * (0.5 * (u + self._u_prev) - self.f) * self.dt
        self._u_prev = u.clone()
        return self.f


def _force_profile(t: float, s: ReplicaSettings) -> float:
    if t <= s.press_start_s or t >= s.release_s:
        return 0.0
    if t <= s.peak_s:
        x = (t - s.press_start_s) / (s.peak_s - s.press_start_s)
    else:
        x = (s.release_s - t) / (s.release_s - s.peak_s)
    return 0.5 - 0.5 * math.cos(math.pi * x)  # smooth press-in and move-away


def _torques(t: float, b: int) -> torch.Tensor:
    """Proximal capstans bend it (S-curve-like with opposite distal bending); distal moves."""
    ramp = min(t / 0.3, 1.0)
    tau = torch.tensor([0.9 * ramp, 0.3 * ramp,
                        -0.5 * ramp + 0.25 * math.sin(2 * math.pi * 0.8 * t), -0.2 * ramp],
                       dtype=F64)
    return tau.expand(b, 4)


def curvature_stats(q: torch.Tensor, psi_mid: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Maximum curvature (1/m) and non-circularity ``β = (u_max − u_min)/u_max`` per row."""
    m = psi_mid.shape[-1]
    ux = q[:, :m] @ psi_mid[0].T
    uy = q[:, m:] @ psi_mid[0].T
    u = torch.sqrt(ux * ux + uy * uy)
    umax, umin = u.max(-1).values, u.min(-1).values
    beta = torch.where(umax > 1e-9, (umax - umin) / umax.clamp(min=1e-12), torch.zeros_like(umax))
    return umax.numpy(), beta.numpy()


def _simulate(chain: ChainParams, s: ReplicaSettings, s_c: torch.Tensor, force_dir: torch.Tensor,
              profile: Any, progress: bool) -> tuple[np.ndarray, torch.Tensor, torch.Tensor,
                                                     torch.Tensor]:
    """Chain runs (B = len(s_c)) with one point contact each; returns t, q, q̇ and the contact
    force magnitude scale over time."""
    b = s_c.shape[0]
    w = torch.zeros(b, 1, 6, dtype=F64)
    w[:, 0, :3] = force_dir
    steps = int(round(s.duration_s / s.dt_s))
    bar = tqdm(total=steps, desc="simulating chain", disable=not progress, leave=False)

    def contacts(t: float) -> Contacts | None:
        a = profile(t)
        return None if a == 0.0 else Contacts(s_c.view(b, 1), w * a)

    def torque(t: float) -> torch.Tensor:
        bar.n = min(int(t / s.dt_s), steps)
        bar.refresh()
        return _torques(t, b)

    q0 = torch.zeros(b, chain.n_coords, dtype=F64)
    traj = simulate_rk4(chain, q0, torch.zeros_like(q0), s.dt_s, steps, torque=torque,
                        contacts=contacts)
    bar.close()
    scale = torch.tensor([profile(float(t)) for t in traj.t], dtype=F64)
    return traj.t, traj.q, traj.qd, scale


def multisegment_study(cfg: RobotConfig, out_dir: str | Path | None = None,
                       settings: ReplicaSettings | None = None, progress: bool = True
                       ) -> dict[str, Any]:
    """Run the replica and the segment-identification trials; returns the summary."""
    s = settings or ReplicaSettings()
    if cfg.coupling is None:
        raise ValueError("the multisegment study needs a robot with a `coupling` section")
    chain = chain_params(cfg)  # elbow as configured (locked in the reference robot)
    if chain.elbow_actuated:
        raise ValueError("the replica assumes a locked elbow; set coupling.elbow.actuated=false")
    disks = chain.disk_positions  # (12,) chain arc lengths
    n_p = chain.n_prox
    s_c, force_dir = _contacts(s, disks)
    t, q, qd, scale = _simulate(chain, s, s_c, force_dir, lambda tt: _force_profile(tt, s),
                                progress)
    b = s_c.shape[0]
    tau = torch.stack([_torques(float(x), b) for x in t])
    tr = _estimate(cfg, chain, s, t, q, qd, tau, progress)

    true_norm = (scale[:, None] * force_dir.norm(dim=-1)[None, :]).numpy()  # (T, B)
    active = scale.numpy() > 0.2  # score while the contact carries load
    # replica (run 0): RMSE of the force magnitude
    rep = 0
    rmse_coupled = float(np.sqrt(np.mean((tr.coupled[active, rep] - true_norm[active, rep])**2)))
    rmse_per = float(np.sqrt(np.mean((tr.distal[active, rep] - true_norm[active, rep])**2)))
    phantom_max = float(tr.phantom[active, rep].max())
    identified, per_disk = _identification(chain, s_c, tr.segment, active)
    umax_p, beta_p = curvature_stats(q[:, rep, :n_p], chain.proximal.psi_mid)
    umax_d, beta_d = curvature_stats(q[:, rep, chain.distal_slice], chain.distal.psi_mid)
    summary: dict[str, Any] = {
        "per_segment_rmse_n": rmse_per,
        "coupled_rmse_n": rmse_coupled,
        "segment_identified_fraction": identified,
        "proximal_phantom_force_max_n": phantom_max,
        "peak_force_n": float(torch.tensor(s.peak_force_n).norm()),
        "identified_fraction_per_disk": per_disk,
        "max_curvature_per_m": {"proximal": float(umax_p.max()), "distal": float(umax_d.max())},
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        _write_replica(out / "multisegment_replica.csv", t, true_norm[:, rep], tr, rep,
                       umax_p, umax_d, beta_p, beta_d)
        _plots(out, t, true_norm[:, rep], tr.coupled[:, rep], tr.distal[:, rep],
               tr.phantom[:, rep], umax_p, umax_d, beta_p, beta_d)
    return summary


def _contacts(s: ReplicaSettings, disks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The runs' contact arc lengths (B,) m and peak forces (B, 3) N: the replica (distal disk
    4) first, then ``s.trial_directions`` identification trials at every disk."""
    s_list, dirs = [float(disks[6 + 3])], [torch.tensor([*s.peak_force_n, 0.0], dtype=F64)]
    for d in range(len(disks)):
        for k in range(s.trial_directions):
            ang = 2 * math.pi * (k + 0.5 * (d % 2)) / s.trial_directions + 0.3
            s_list.append(float(disks[d]))
            dirs.append(torch.tensor([s.trial_force_n * math.cos(ang),
                                      s.trial_force_n * math.sin(ang), 0.0], dtype=F64))
    return torch.tensor(s_list, dtype=F64), torch.stack(dirs)


@dataclass
class _Traces:
    """Per sample and run (T, B): the force magnitudes (N) the coupled GMO, the per-segment
    distal GMO and the per-segment proximal GMO (a phantom: the contact is distal) localize,
    and the segment the coupled localization names (0 proximal, 1 distal)."""

    coupled: np.ndarray
    distal: np.ndarray
    phantom: np.ndarray
    segment: np.ndarray


def _estimate(cfg: RobotConfig, chain: ChainParams, s: ReplicaSettings, t: np.ndarray,
              q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, progress: bool) -> _Traces:
    """Step the coupled chain GMO and the per-segment GMOs over the runs (true states) and
    localize each one's residual at every sample."""
    assert cfg.coupling is not None
    b = q.shape[1]
    per = per_segment_params(cfg)
    prox_p, dist_p = per[cfg.coupling.parent], per[cfg.coupling.child]
    axes = reaction_axes(cfg)
    disks = chain.disk_positions
    n_p = chain.n_prox
    # --- coupled chain estimator ---------------------------------------------------------
    gmo_cfg = {"dt_s": s.dt_s, "gain_per_s": s.gain_per_s, "velocity": {"source": "given"}}
    coupled = MomentumObserver(chain, gmo_cfg, batch=b)  # type: ignore[arg-type]
    solver_c = WrenchSolver(chain, disks.numpy(), batch=b)  # type: ignore[arg-type]
    # --- per-segment estimators ----------------------------------------------------------
    gmo_p = MomentumObserver(prox_p, gmo_cfg, batch=b)
    gmo_d = MomentumObserver(dist_p, gmo_cfg, batch=b)
    solver_p = WrenchSolver(prox_p, disks[:6].numpy(), batch=b)
    solver_d = WrenchSolver(dist_p, (disks[6:] - float(chain.proximal.length[0])).numpy(),
                            batch=b)
    react_f = KnownInputFilter((b, n_p), s.gain_per_s, s.dt_s)
    grav_f = KnownInputFilter((b, chain.n_dist), s.gain_per_s, s.dt_s)
    g_fixed = dist_p.gravity_base.expand(b, 3)

    n_t = len(t)
    tr = _Traces(np.zeros((n_t, b)), np.zeros((n_t, b)), np.zeros((n_t, b)),
                 np.zeros((n_t, b), dtype=int))
    iterator = tqdm(range(n_t), desc="estimating", disable=not progress, leave=False)
    for k in iterator:
        tk = float(t[k])
        qk, qdk, tk_tau = q[k], qd[k], tau[k]
        qp, qdist = qk[:, :n_p], qk[:, chain.distal_slice]
        vp, vd = qdk[:, :n_p], qdk[:, chain.distal_slice]
        # coupled
        rc = coupled.step(tk, qk, tk_tau, qdk).force
        kin_c = chain.kinematics(qk)
        loc_c = solver_c.localize(rc, kin_c.jacobian[:, chain.disk_nodes[0]])
        tr.coupled[k] = np.linalg.norm(loc_c.wrench[:, :3], axis=-1)
        tr.segment[k] = (loc_c.disk > 6).astype(int)
        # per-segment proximal: reaction wrench of the distal motors as a known input
        kin_p = node_kinematics(qp, prox_p.psi_mid, prox_p.arc_len, prox_p.gauss)
        q_react = reaction_generalized_force(prox_p, kin_p, axes, tk_tau[:, 2:4],
                                             torch.zeros(b, dtype=F64))
        rp = gmo_p.step(tk, qp, tk_tau[:, 0:2], vp).force - react_f.step(q_react)
        jp = kin_p.jacobian[:, prox_p.disk_nodes[0]]
        tr.phantom[k] = np.linalg.norm(solver_p.localize(rp, jp).wrench[:, :3], axis=-1)
        # per-segment distal: base gravity from the sensed proximal pose
        g_act = distal_gravity_base(cfg, kin_p, torch.zeros(b, dtype=F64),
                                    prox_p.gravity_base.expand(b, 3))
        kin_d = node_kinematics(qdist, dist_p.psi_mid, dist_p.arc_len, dist_p.gauss)
        # β should hold −G(q, g_act); the plugin used −G(q, g_fixed): extra term −ΔG
        d_g = dyn.gravity_from_kinematics(dist_p, kin_d, g_act - g_fixed)
        rd = gmo_d.step(tk, qdist, tk_tau[:, 2:4], vd).force - grav_f.step(-d_g)
        jd = kin_d.jacobian[:, dist_p.disk_nodes[0]]
        tr.distal[k] = np.linalg.norm(solver_d.localize(rd, jd).wrench[:, :3], axis=-1)
    return tr


def _identification(chain: ChainParams, s_c: torch.Tensor, seg_named: np.ndarray,
                    active: np.ndarray) -> tuple[float, dict[str, float]]:
    """The identification trials' (runs 1…) fraction of loaded samples where the coupled
    localization names the touched segment, over all trials and per disk (NaN and none
    without trials)."""
    b = s_c.shape[0]
    disks = chain.disk_positions
    trial_seg = (s_c[1:] > chain.proximal.length[0]).numpy().astype(int)
    named = seg_named[:, 1:][active]
    identified = float((named == trial_seg[None, :]).mean()) if b > 1 else math.nan
    per_disk = {}
    for d in range(len(disks) if b > 1 else 0):
        cols = [i for i in range(len(trial_seg)) if abs(float(s_c[1 + i]) - float(disks[d])) < 1e-9]
        per_disk[f"{'proximal' if d < 6 else 'distal'}_{d % 6 + 1}"] = float(
            (seg_named[:, 1:][active][:, cols] == trial_seg[cols][None, :]).mean())
    return identified, per_disk


def _write_replica(path: Path, t: np.ndarray, truth: np.ndarray, tr: _Traces, rep: int,
                   umax_p: np.ndarray, umax_d: np.ndarray, beta_p: np.ndarray,
                   beta_d: np.ndarray) -> None:
    """The replica run's time series (run ``rep``) as a CSV at ``path``."""
    with path.open("w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["t", "true_force_n", "coupled_force_n", "per_segment_distal_force_n",
                     "per_segment_proximal_phantom_n", "coupled_segment",
                     "proximal_max_curvature_per_m", "distal_max_curvature_per_m",
                     "proximal_noncircularity", "distal_noncircularity"])
        for k in range(len(t)):
            wr.writerow([f"{t[k]:.4f}", truth[k], tr.coupled[k, rep], tr.distal[k, rep],
                         tr.phantom[k, rep], "distal" if tr.segment[k, rep] else "proximal",
                         umax_p[k], umax_d[k], beta_p[k], beta_d[k]])


def _plots(out: Path, t: np.ndarray, truth: np.ndarray, coupled: np.ndarray, per: np.ndarray,
           phantom: np.ndarray, umax_p: np.ndarray, umax_d: np.ndarray, beta_p: np.ndarray,
           beta_d: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, truth, "k-", lw=2, label="true (distal disk 4)")
    ax.plot(t, coupled, label="coupled chain GMO")
    ax.plot(t, per, label="per-segment distal GMO")
    ax.plot(t, phantom, "--", label="per-segment proximal GMO (phantom)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|f| (N)")
    ax.legend()
    ax.set_title("Two-segment replica: estimated vs true contact force")
    fig.tight_layout()
    fig.savefig(out / "multisegment_force.png", dpi=120)
    plt.close(fig)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    a1.plot(t, umax_p, label="proximal")
    a1.plot(t, umax_d, label="distal")
    a1.set_ylabel("max |u| (1/m)")
    a1.legend()
    a2.plot(t, beta_p, label="proximal")
    a2.plot(t, beta_d, label="distal")
    a2.set_ylabel("non-circularity β")
    a2.set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(out / "multisegment_curvature.png", dpi=120)
    plt.close(fig)


def format_table(summary: dict[str, Any]) -> str:
    return "\n".join([
        "estimator                         | force RMSE (N) | notes",
        "----------------------------------|----------------|------",
        f"per-segment (distal GMO)          | {summary['per_segment_rmse_n']:14.2f} | "
        f"proximal phantom up to {summary['proximal_phantom_force_max_n']:.1f} N",
        f"coupled chain GMO                 | {summary['coupled_rmse_n']:14.2f} | "
        f"segment named in {100 * summary['segment_identified_fraction']:.1f} % of samples",
    ])


def main(argv: list[str] | None = None) -> int:
    """``crguard study multisegment [--robot R] [--out DIR] [--duration S] [--directions N]``."""
    import argparse
    import json

    from crguard.configs import shipped
    from crguard.segments import load_robot_config

    ap = argparse.ArgumentParser(prog="crguard study multisegment",
                                 description="two-segment replica: per-segment vs coupled")
    ap.add_argument("--robot", type=Path, default=shipped("robots", "reference.yaml"))
    ap.add_argument("--out", type=Path, default=Path("study-out"))
    ap.add_argument("--directions", type=int, default=1,
                    help="force directions per disk in the segment-identification trials")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="robot config override (repeatable)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = load_robot_config(args.robot, args.overrides)
    summary = multisegment_study(cfg, args.out, ReplicaSettings(trial_directions=args.directions))
    print(format_table(summary))
    print(f"wrote {args.out / 'multisegment_replica.csv'}, multisegment_force.png, "
          "multisegment_curvature.png")
    print(json.dumps(summary))
    return 0
