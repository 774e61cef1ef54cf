"""The GMO's velocity source at the robot's rate: Kalman filter against a backward difference
with the residual filter, on simulated sensor readings.

One reference segment (distal by default) is simulated (RK4, capstan torques ramping) with a
[20, −15] N step at its 4th disk at 0.5 s. Its sensors are read every sample as the robot's
are: the four string encoders with Gaussian noise (σ 0.1 mm, docs/robot.md) and the capstan angles
quantized to motor-encoder counts (4096 per motor turn, 124:1). Shape sensing turns them into
q. Each observer runs on the same readings:

- ``kalman``: the service's Kalman filter on the sensors (string σ 0.1 mm, 1 count);
- ``filtered``: a backward difference, the residual through two sections of ``--tc`` s;
- ``backward``: a backward difference, unfiltered (the reference).

Reported per observer: the residual's largest norm and its per-coordinate σ at rest (the
0.1 s before the step), its angle from the true κ when it first reaches 20 % of |κ|, the
disk a localization over the segment's disks names when the fitted force first reaches 5 N
and 12 N (the sim config's thresholds), from when the true disk stays the best fit, and the
force error 0.25 s after the step.

    python benchmarks/velocity_sources.py                 # 1 kHz, distal
    python benchmarks/velocity_sources.py --rate 200

Units: residuals N·m², forces N, angles degrees, times ms after the step. The last line printed
is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROBOT = Path(__file__).resolve().parents[1] / "configs" / "robots" / "reference.yaml"
ONSET_S, T_START_S = 0.5, 0.2
FORCE_N = (20.0, -15.0, 0.0)
DISK = 4
STRING_STD_M = 1e-4
RAD_PER_COUNT = 2.0 * math.pi / (4096 * 124)
FLOOR = 0.1  # N·m² per coordinate: one floor for every coordinate (the comparison of sources)
REST_S = 0.1  # the rest window before the step, s (after the Kalman filter has settled)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=1000.0, help="sample rate, Hz")
    ap.add_argument("--segment", default="distal")
    ap.add_argument("--tc", type=float, default=0.015, help="residual filter T, s")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    from crguard.estimators.gmo import MomentumObserver
    from crguard.estimators.offline.scenarios import ramp_torque, simulate_contact
    from crguard.estimators.state_estimation import KalmanStateEstimator
    from crguard.estimators.wrench import WrenchSolver
    from crguard.segments import load_robot

    robot = load_robot(ROBOT)
    seg = robot.segments[args.segment]
    params = seg.params
    dt = 1.0 / args.rate
    run = simulate_contact(
        params, dt=dt, t_end=ONSET_S + 0.25 + 1e-9,
        torque=ramp_torque(torch.tensor([[1.2, -0.8]], dtype=torch.float64), 1.0),
        s_c=torch.tensor([seg.disk_positions[DISK - 1]], dtype=torch.float64),
        force=torch.tensor([FORCE_N], dtype=torch.float64), onset_s=ONSET_S,
        t_start=T_START_S, dt_sim=min(2e-3, dt), coarse_dt=7.5e-3)
    gen = torch.Generator().manual_seed(args.seed)
    z = seg.sensor_readings(run.q[:, 0]).clone()  # (T, 6): strings (m), capstan angles (rad)
    z[:, :4] += STRING_STD_M * torch.randn(z[:, :4].shape, generator=gen, dtype=z.dtype)
    z[:, 4:] = torch.round(z[:, 4:] / RAD_PER_COUNT) * RAD_PER_COUNT
    q_sensed = seg.shape_from_sensors(z)
    kappa = run.kappa[:, 0]

    base = {"gain_per_s": 20.0, "dt_s": dt}
    kalman_cfg = {"dt_s": dt, "noise": {"string_std_m": STRING_STD_M, "motor_counts": 1.0}}
    observers = {
        "kalman": MomentumObserver(params, base, velocity=KalmanStateEstimator(
            params, kalman_cfg, sensing_matrix=seg.sensor.matrix).as_velocity_source()),
        "filtered": MomentumObserver(params, {**base, "velocity": {"source": "backward"},
                                              "residual_filter": {"order": 2,
                                                                  "time_constant_s": args.tc}}),
        "backward": MomentumObserver(params, {**base, "velocity": {"source": "backward"}}),
    }
    solver = WrenchSolver(params, seg.disk_positions)
    # disk Jacobians at the sensed pose, per sample after the step (as the loop does)
    jac = {int(i): solver.jacobians(q_sensed[int(i):int(i) + 1])
           for i in np.flatnonzero(run.t >= ONSET_S - 1e-9)}
    out: dict[str, Any] = {"rate_hz": args.rate, "segment": args.segment, "tc_s": args.tc}
    for name, obs in observers.items():
        r = torch.empty_like(kappa)
        for k, t in enumerate(run.t):
            r[k] = obs.step(float(t), q_sensed[k:k + 1], run.tau[k]).force[0]
        out[name] = _summary(run.t, r.numpy(), kappa.numpy(), solver, jac)
    for name in observers:
        print(name, out[name])
    print(json.dumps(out))
    return 0


def _summary(t: np.ndarray, r: np.ndarray, kappa: np.ndarray, solver: Any,
             jac: dict[int, Any]) -> dict[str, Any]:
    onset = int(np.argmax(t >= ONSET_S - 1e-9))
    rest = slice(int(np.argmax(t >= ONSET_S - REST_S)), onset)
    norm = np.linalg.norm(r, axis=1)
    after = np.arange(onset, len(t))
    big = after[norm[after] > 0.2 * np.linalg.norm(kappa[after], axis=1)]
    angle = None
    if len(big):
        k = big[0]
        c = float(r[k] @ kappa[k]) / (norm[k] * float(np.linalg.norm(kappa[k])))
        angle = round(math.degrees(math.acos(max(-1.0, min(1.0, c)))), 1)
    disks, forces = np.zeros(len(t), dtype=int), np.zeros(len(t))
    present = (np.abs(r) > FLOOR).any(axis=1)
    for k in after[present[after]]:
        solver.reset()  # each sample's best fit on its own (no hysteresis)
        loc = solver.localize(r[k:k + 1], jac[int(k)])
        disks[k], forces[k] = int(loc.disk[0]), float(np.hypot(*loc.wrench[0, :2]))

    def first(level: float) -> dict[str, Any] | None:
        hit = after[present[after] & (forces[after] >= level)]
        return None if not len(hit) else {"ms": round((t[hit[0]] - ONSET_S) * 1e3, 1),
                                          "disk": int(disks[hit[0]])}

    right_from = None
    for k in after:
        if present[k:].all() and (disks[k:] == DISK).all():
            right_from = round((t[k] - ONSET_S) * 1e3, 1)
            break
    err = float(np.linalg.norm(r[-1] - kappa[-1]) / np.linalg.norm(kappa[-1]))
    return {
        "rest_max_norm": round(float(norm[rest].max()), 4),
        "rest_sigma_max": round(float(r[rest].std(0).max()), 4),
        "rest_over_floor": round(float(present[rest].mean()), 3),
        "first_angle_deg": angle,
        "at_5n": first(5.0), "at_12n": first(12.0),
        "true_disk_from_ms": right_from,
        "error_after_250ms": round(err, 4),
    }


if __name__ == "__main__":
    raise SystemExit(main())
