"""The observer's contact-free residual per coordinate, and the residual floors it allows.

Runs the detection suite's contact-free runs (its plant: the nonlinear coupled chain with
tendon friction, drawn model error, the simulated robot's sensors; the torque read as the
period's mean) through the service's chain observer at each loop rate, records the residual
``r`` (N·m²) and the contact stage's model-error threshold without its floor (``terms``), and
per coordinate of each segment picks the smallest floor ``f`` of the grid with

    max over runs and cycles of |r| / (terms + f) ≤ MARGIN

at every rate (cycles before the loop's settle time left out). A coordinate that no grid value
fits keeps the config's floor. Half the runs are at the robot file's exact parameters, half
with drawn model error. Use a training seed (1), not the suite's held-out one (2).

    python benchmarks/residual_noise.py [--seed 1] [--runs 128] [--duration 3] [--rates 1000,200]

The last line is one JSON object: per rate and segment the residual's standard deviation and
largest magnitude per coordinate; ``floors`` by segment (the value for
``estimators.thresholds.residual_noise``); per rate and segment also ``ratio_at_config``, the
same largest ratio at the config's own floors (``config_floor``); ``wall_s``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from crguard.estimators.thresholds import model_error_threshold
from crguard.segments.draws import draw_chains
from crguard.segments.robot import Robot
from crguard.supervisor.config import load_service_config
from crguard.supervisor.detection.plant import ChainPlant, SensorModel, gravity_for
from crguard.supervisor.detection.run import Setting, _SuiteLoop, _watchers
from crguard.supervisor.detection.suite import SuiteSpec, build_suite
from crguard.supervisor.detection.watch import ChainObserver

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "service" / "sim.yaml"
#: candidate floors, N·m² (the shipped uniform floor last)
GRID = (0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.1)
#: the largest share of a floor plus model-error threshold the contact-free residual may
#: reach on the training runs: headroom for the longer held-out suite's tails
MARGIN = 0.6


def record(rate_hz: float, seed: int, runs: int, duration_s: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str], int, np.ndarray]:
    """|r| and the threshold's model-error part (T, B, 2n) after the settle time, the exact
    rows' mask, the chain's segment names (parent first), n and the config's floors (2n,)."""
    spec = SuiteSpec(contact_free=runs, with_contact=0, duration_s=duration_s,
                     exact_runs=runs // 2)
    scenarios = build_suite(spec, seed)
    loaded = load_service_config(CONFIG, [f"loop.rate_hz={rate_hz:g}"])
    names = list(loaded.service.segments)
    plant_file = Robot(loaded.robot)
    gravity = torch.cat([gravity_for(plant_file, s.base, 1) for s in scenarios])
    plant = ChainPlant(plant_file, draw_chains(loaded.robot, [s.factors for s in scenarios]),
                       (names[0], names[1]), gravity, 1.0 / rate_hz,
                       compile=True, sensors=SensorModel(torque_interval_mean=True), seed=seed)
    service_robot = Robot(loaded.service_robot)
    onset = np.array([s.onset_s for s in scenarios])
    observers, watchers = _watchers([Setting("shipped")], {"shipped": loaded}, service_robot,
                                    len(scenarios), gravity, onset, True)
    loop = _SuiteLoop(plant, scenarios, names, service_robot, rate_hz)
    loop.start(observers.values())
    watch = watchers[0]
    n = watch.n
    steps = int(round(duration_s * rate_hz))
    settle = int(np.ceil(loaded.service.loop.settle_s * rate_hz))
    mag = np.zeros((steps, len(scenarios), 2 * n), np.float32)
    terms = np.zeros_like(mag)
    zero_floor = np.zeros(2 * n)

    def observed(k: int, obs: ChainObserver) -> None:
        mag[k] = np.abs(obs.force)
        assert obs.stiffness is not None and obs.gravity is not None
        assert obs.friction is not None
        terms[k] = model_error_threshold(zero_floor, watch._uncertainty, obs.stiffness,
                                         obs.gravity, obs.friction, inertia=obs.inertia)

    loop.run(observers.values(), [], steps, False, observed)  # contact-free: no judging
    exact = np.array([s.factors == scenarios[0].factors for s in scenarios])
    p, c = watch.chain_rows.rows
    return mag[settle:], terms[settle:], exact, [names[p], names[c]], n, watch.floor.copy()


def _r(x: np.ndarray, digits: int) -> list[float]:
    return [round(float(v), digits) for v in x]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--runs", type=int, default=128)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--rates", default="1000,200")
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    out: dict[str, object] = {"seed": args.seed, "runs": args.runs,
                              "duration_s": args.duration, "margin": MARGIN}
    need: np.ndarray | None = None
    chain_names: list[str] = []
    n = 0
    for rate in (float(x) for x in args.rates.split(",")):
        mag, terms, exact, chain_names, n, config_floor = record(rate, args.seed, args.runs,
                                                                 args.duration)
        ratio = np.array([(mag / (terms + f)).max((0, 1)) for f in GRID])  # (G, 2n)
        at_config = (mag / (terms + config_floor)).max((0, 1))
        fits = ratio <= MARGIN
        pick = np.array([np.flatnonzero(fits[:, j])[0] if fits[:, j].any() else len(GRID) - 1
                         for j in range(2 * n)])
        need = pick if need is None else np.maximum(need, pick)
        stats = {}
        for i, seg in enumerate(chain_names):
            sl = slice(i * n, (i + 1) * n)
            stats[seg] = {
                "std_exact": _r(mag[:, exact, sl].std((0, 1)), 4),
                "max_exact": _r(mag[:, exact, sl].max((0, 1)), 4),
                "max_model_error": _r(mag[:, ~exact, sl].max((0, 1)), 4),
                "ratio_at_pick": _r(ratio[pick[sl], np.arange(2 * n)[sl]], 3),
                "config_floor": _r(config_floor[sl], 4),
                "ratio_at_config": _r(at_config[sl], 3)}
            print(f"{rate:g} Hz {seg}: max |r| exact {stats[seg]['max_exact']}, "
                  f"with model error {stats[seg]['max_model_error']}")
        out[f"{rate:g}_hz"] = stats
    assert need is not None
    out["floors"] = {seg: [GRID[j] for j in need[i * n:(i + 1) * n]]
                     for i, seg in enumerate(chain_names)}
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
