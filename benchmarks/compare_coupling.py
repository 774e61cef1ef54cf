"""Two-segment observers compared on the coupled robot: coupled chain vs the paper's per-segment.

The simulated robot's mechanism (drivers/sim/plant.CoupledPlant; `--plant linearized` by
default, `model` for the full nonlinear model, slower) holds both segments under gravity with
its capstan controller; from 1 s on a step force [20, −15] N (|f| = 25 N) presses on the distal
4th disk (configs/scenarios/default.yaml). The observers get the true state (noise-free, given
velocity): what differs is the model. Both localize with the service's own contact stage
(supervisor/contact.py) every cycle at 1 kHz, Jacobians refreshed every 5 cycles.

- coupled: one GMO on the chain, localization over the 12 disks of both segments;
- per_segment: the paper's (segments/coupling.py): the distal side lumped into the proximal
  end disk, distal gravity from the proximal pose, the distal contact removed from the
  proximal residual.

Prints per mode the proximal segment's largest reported force after start-up (a phantom: the
proximal segment is never touched), the distal force's range once settled (≥ 1.25 s) and the
share of settled cycles at the right disk. The last line is one JSON object.

    python benchmarks/compare_coupling.py [--plant linearized|model] [--duration 1.8]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from crguard.drivers.sim.robot import SimRobot, SimWiring
from crguard.drivers.sim.scenario import load_scenario
from crguard.estimators.gmo import MomentumObserver
from crguard.segments import dynamics as dyn
from crguard.segments import load_robot
from crguard.segments.chain import ChainRows
from crguard.segments.coupling import SegmentCoupling
from crguard.supervisor.config import EstimatorSettings
from crguard.supervisor.contact import ContactStage

REPO = Path(__file__).resolve().parents[1]
DT = 1e-3
GAIN = 20.0  # K_o, 1/s (the sim config's)
ONSET_S, SETTLED_S = 1.0, 1.25


def run(mode: str, plant: str, duration_s: float) -> dict[str, float]:
    robot = load_robot(REPO / "configs" / "robots" / "reference.yaml")
    scenario = load_scenario(REPO / "configs" / "scenarios" / "default.yaml")
    sim = SimRobot(robot, scenario, SimWiring.default_for(robot), plant=plant)
    names = sim.names
    prox, dist = names.index("proximal"), names.index("distal")
    est = EstimatorSettings.model_validate({"thresholds": {"residual_noise": 0.1}})
    gmo_cfg = {"gain_per_s": GAIN, "dt_s": DT, "velocity": {"source": "given"}}
    rows = coupling = None
    plain = robot.stacked_params(names)
    if mode == "coupled":
        rows = ChainRows(robot.chain(), prox, dist)
        gmo = MomentumObserver(rows.chain, gmo_cfg)  # type: ignore[arg-type]
    else:
        coupling = SegmentCoupling(robot, names)
        gmo = MomentumObserver(robot.observer_params(names), gmo_cfg)
    stage = ContactStage(robot, names, est, "N", DT, coupling, rows)
    q, qd = sim.q0.clone(), torch.zeros_like(sim.q0)
    ts, levels, disks = [], [], []
    t0 = time.perf_counter()
    for k in range(int(round(duration_s / DT))):
        t = k * DT
        theta = np.einsum("pij,pj->pi", sim._capstan_jac, q.numpy())
        theta_dot = np.einsum("pij,pj->pi", sim._capstan_jac, qd.numpy())
        ref, rate, tau_direct, is_pos = sim._reference(t)
        tau = np.clip(np.where(is_pos, sim._pd(ref, rate, theta, theta_dot), tau_direct),
                      -sim._torque_limit, sim._torque_limit)
        tau_t = torch.as_tensor(tau)
        with torch.no_grad():
            if k % 5 == 0:
                if rows is not None:
                    ck = rows.chain.kinematics(rows.to_chain(q))
                    stage.set_jacobians(ck.jacobian.numpy(), rows.chain.disk_nodes.numpy())
                else:
                    kin = dyn.kinematics(plain, q)
                    assert coupling is not None
                    coupling.update_pose(kin)
                    stage.set_jacobians(kin.jacobian.numpy(), plain.disk_nodes.numpy(),
                                        kin.rotation.numpy(), kin.position.numpy())
            if rows is not None:
                res = gmo.step(t, rows.to_chain(q), rows.to_chain(tau_t), rows.to_chain(qd))
                force = rows.from_chain(res.force).numpy()
                valid = np.repeat(res.valid.numpy(), 2)
            else:
                assert coupling is not None
                res = gmo.step(t, q, tau_t, qd, torch.as_tensor(coupling.compute(tau)))
                force, valid = res.force.numpy(), res.valid.numpy()
        stage.update(force, valid & (t > 0.5))  # after the observer's start-up
        ts.append(t)
        levels.append(stage.level.copy())
        disks.append(stage.disk.copy())
        sim._update_contacts(t)
        contacts = sim._contact_tensors if sim._wrench_np.any() else None
        q, qd = sim.plant(q, qd, tau_t, contacts, DT)
    t_arr, lv, dk = np.array(ts), np.array(levels), np.array(disks)
    settled = t_arr >= SETTLED_S
    return {
        "proximal_max_n": round(float(lv[t_arr > 0.5, prox].max()), 2),
        "distal_min_n": round(float(lv[settled, dist].min()), 2),
        "distal_max_n": round(float(lv[settled, dist].max()), 2),
        "distal_at_disk4": round(float((dk[settled, dist] == 4).mean()), 3),
        "before_onset_max_n": round(float(lv[(t_arr > 0.5) & (t_arr < ONSET_S)].max()), 2),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--plant", default="linearized", choices=["linearized", "model"])
    ap.add_argument("--duration", type=float, default=1.8)
    args = ap.parse_args()
    torch.set_num_threads(1)
    out: dict[str, object] = {"plant": args.plant, "true_force_n": 25.0}
    for mode in ("coupled", "per_segment"):
        out[mode] = run(mode, args.plant, args.duration)
        print(mode, out[mode], flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
