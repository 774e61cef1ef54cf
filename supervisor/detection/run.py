"""Run the detection suite: one batched plant, every estimator setting watching it.

:func:`run_suite` draws the plant's parameters per scenario, builds the plant
(:mod:`.plant`) and one :class:`~.watch.Watcher` per estimator setting (a service config with
``--set`` overrides, validated like the service's; settings that differ only after the
observer share one :class:`~.watch.ChainObserver`), then steps them together at the loop's
rate: references → contact forces → plant → sensors → shape sensing ``q`` (each segment's
least-squares map, as the service) → every watcher. Each row is one run of the suite.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from crguard.segments.config import RobotConfig
from crguard.segments.draws import draw_chains
from crguard.segments.robot import Robot
from crguard.supervisor.config import LoadedConfig, load_service_config

from .plant import ChainPlant, SensorModel, gravity_for
from .suite import Scenario, capstan_reference
from .watch import ChainObserver, Outcome, Watcher

#: contact disks and directions are judged this long after the onset, s
ISOLATION_S = 0.25


@dataclass(frozen=True)
class Setting:
    """An estimator setting of the service: a name and its ``--set`` overrides."""

    name: str
    overrides: tuple[str, ...] = ()


#: the settings the suite knows: the config as given ("shipped"), and the GMO on each velocity
#: source (the backward difference keeps the config's residual filter)
SETTINGS = (Setting("shipped"),
            Setting("gmo_backward", ("estimators.gmo.velocity.source=backward",)),
            Setting("gmo_kalman", ("estimators.gmo.velocity.source=kalman",)))
#: what the suite compares by default
DEFAULT_SETTINGS = ("shipped", "gmo_kalman")


@dataclass
class SuiteRun:
    """What :func:`run_suite` returns: the scenarios, each setting's outcome, timings."""

    scenarios: list[Scenario]
    outcomes: dict[str, Outcome]
    rate_hz: float
    duration_s: float
    substeps: int
    wall_s: float
    compile_s: float
    #: observers stepped per cycle (settings differing only after the observer share one)
    observers: int = 1
    #: seconds settling the plant's rows before t = 0 (not in ``compile_s``)
    preroll_s: float = 0.0


def observer_key(loaded: LoadedConfig) -> str:
    """What a setting's observer depends on: the service's estimator settings other than the
    thresholds and the contact fit, the segments' estimators, the loop rate, the model and the
    robot file the service sees. Settings with the same key share one observer."""
    cfg = loaded.service
    return json.dumps([
        cfg.estimators.model_dump(mode="json", exclude={"thresholds", "wrench"}),
        {name: seg.estimator for name, seg in cfg.segments.items()},
        cfg.loop.rate_hz, cfg.model.model_dump(mode="json"),
        loaded.service_robot.model_dump(mode="json")], sort_keys=True, default=str)


def _contact_force(plant: ChainPlant, scenarios: Sequence[Scenario], t: float,
                   chain_disk: np.ndarray, local: np.ndarray, active: np.ndarray,
                   kappa: torch.Tensor) -> None:
    """κ = J(disk)ᵀ w for every row in contact at ``t`` into ``kappa`` (B, n)."""
    kappa.zero_()
    scale = np.array([s.contact_scale(t) if a else 0.0
                      for s, a in zip(scenarios, active, strict=True)])
    rows = np.flatnonzero(scale > 0)
    if rows.size == 0:
        return
    jac = plant.disk_jacobians()  # (B, D, 6, n)
    idx = torch.from_numpy(rows)
    j = jac[idx, torch.from_numpy(chain_disk[rows])]  # (R, 6, n)
    w = torch.zeros(rows.size, 6, dtype=kappa.dtype)
    w[:, :2] = torch.from_numpy(local[rows] * scale[rows, None])
    kappa[idx] = (j.transpose(-1, -2) @ w.unsqueeze(-1)).squeeze(-1)


def run_suite(config: str | Path, scenarios: list[Scenario],
              duration_s: float, rate_hz: float = 1000.0,
              settings: Sequence[Setting] | None = None, overrides: Sequence[str] = (),
              sensors: SensorModel | None = None, compile: bool = True,
              progress: bool = True, seed: int = 0, shortcuts: bool = True,
              plant_robot: RobotConfig | None = None) -> SuiteRun:
    """Simulate every scenario for ``duration_s`` at ``rate_hz`` under each setting (default:
    :data:`DEFAULT_SETTINGS`). The plant is ``plant_robot`` (default: the config's robot
    file) under each scenario's model-error factors; the estimators see the config's file."""
    t_start = time.perf_counter()
    if settings is None:
        settings = [s for s in SETTINGS if s.name in DEFAULT_SETTINGS]
    base = [*overrides, f"loop.rate_hz={rate_hz:g}"]
    loaded = {s.name: load_service_config(config, [*base, *s.overrides]) for s in settings}
    first = next(iter(loaded.values()))
    names = list(first.service.segments)
    b = len(scenarios)
    plant_file = plant_robot if plant_robot is not None else first.robot
    plant_params = draw_chains(plant_file, [s.factors for s in scenarios])
    robot_file = Robot(plant_file)  # the plant's geometry, sensors and actuators
    gravity = torch.cat([gravity_for(robot_file, s.base, 1) for s in scenarios])
    plant = ChainPlant(robot_file, plant_params, (names[0], names[1]), gravity,
                       1.0 / rate_hz, compile=compile, sensors=sensors, seed=seed)
    onset = np.array([s.onset_s for s in scenarios])
    service_robot = Robot(first.service_robot)
    observers, watchers = _watchers(settings, loaded, service_robot, b, gravity, onset,
                                    shortcuts)
    loop = _SuiteLoop(plant, scenarios, names, service_robot, rate_hz)
    compile_s, preroll_s = loop.start(observers.values())
    loop.run(observers.values(), watchers, int(round(duration_s * rate_hz)), progress)
    return SuiteRun(scenarios, {w.name: w.outcome for w in watchers}, rate_hz, duration_s,
                    plant.substeps, time.perf_counter() - t_start, compile_s, len(observers),
                    preroll_s)


def _watchers(settings: Sequence[Setting], loaded: dict[str, LoadedConfig],
              service_robot: Robot, b: int, gravity: torch.Tensor, onset: np.ndarray,
              shortcuts: bool) -> tuple[dict[str, ChainObserver], list[Watcher]]:
    """One observer per :func:`observer_key` of the settings (keyed by it) and one watcher
    per setting, on its key's observer."""
    groups: dict[str, list[Setting]] = {}
    for s in settings:
        groups.setdefault(observer_key(loaded[s.name]), []).append(s)
    observers: dict[str, ChainObserver] = {}
    watchers = []
    for key, members in groups.items():
        inertia = any(loaded[o.name].service.estimators.thresholds.model_uncertainty.inertia
                      for o in members)  # tracked when one of its settings uses it
        observers[key] = ChainObserver(loaded[members[0].name], service_robot, b, gravity,
                                       inertia)
    for s in settings:
        watchers.append(Watcher(s.name, loaded[s.name], service_robot, b, gravity, onset,
                                ISOLATION_S, shortcuts,
                                observers[observer_key(loaded[s.name])]))
    return observers, watchers


class _SuiteLoop:
    """The suite's loop at ``rate_hz``: references → contact forces → plant → sensors → shape
    sensing ``q`` (each segment's least-squares map, as the service) → every observer and its
    watchers."""

    def __init__(self, plant: ChainPlant, scenarios: list[Scenario], names: list[str],
                 service_robot: Robot, rate_hz: float) -> None:
        self.plant = plant
        self.scenarios = scenarios
        # shape sensing per segment, as the service: q = pinv(A) · readings
        self.pinv = [np.ascontiguousarray(service_robot.segments[n].sensor.solve(
            torch.eye(service_robot.segments[n].sensor.matrix.shape[0], dtype=torch.float64)
        ).numpy().T) for n in names]
        self.n = service_robot.segments[names[0]].n_coords
        self.ns = service_robot.segments[names[0]].sensor.n_strings
        n_disks = plant.n_disks
        self.active = np.array([s.has_contact for s in scenarios])
        self.chain_disk = np.array([(names.index(s.segment) * n_disks if s.segment else 0)
                                    + max(s.disk, 1) - 1 for s in scenarios], dtype=np.int64)
        self.local = np.array([[s.force_n * math.cos(s.direction_rad),
                                s.force_n * math.sin(s.direction_rad)] for s in scenarios])
        self.kappa = torch.zeros(len(scenarios), 2 * self.n, dtype=torch.float64)
        self.period = 1.0 / rate_hz

    def start(self, observers: Iterable[ChainObserver]) -> tuple[float, float]:
        """Make the plant's and each observer's first model calls (which compile or load
        their packages; the observers are reset after), then settle the plant at the
        references of t = 0; returns the seconds of each part."""
        b, n = len(self.scenarios), self.n
        theta0, _ = capstan_reference(self.scenarios, 0.0)
        t_compile = time.perf_counter()
        self.plant.warm_up()
        for obs in observers:
            obs.estimator.step(0.0, torch.zeros(b, 2 * n, dtype=torch.float64),
                               torch.zeros(b, 4, dtype=torch.float64))
            obs.estimator.reset()
            if obs.standalone is not None:
                obs.standalone.restart()
        t_preroll = time.perf_counter()
        self.plant.start(theta0)
        return t_preroll - t_compile, time.perf_counter() - t_preroll

    def run(self, observers: Iterable[ChainObserver], watchers: list[Watcher], steps: int,
            progress: bool, observed: Callable[[int, ChainObserver], None] | None = None
            ) -> None:
        """Step the loop ``steps`` cycles; each observer's watchers judge every cycle, after
        ``observed(k, observer)`` where given (a measurement of the observers' outputs)."""
        plant, scenarios, pinv, n, ns = self.plant, self.scenarios, self.pinv, self.n, self.ns
        shared = [(obs, [w for w in watchers if w.observer is obs]) for obs in observers]
        q = torch.zeros(len(scenarios), 2 * n, dtype=torch.float64)
        qn = q.numpy()
        bar = tqdm(total=steps, desc="detection suite", unit="cycle", disable=not progress,
                   leave=False)
        for k in range(steps):
            t = k * self.period
            ref, rate = capstan_reference(scenarios, t)
            _contact_force(plant, scenarios, t, self.chain_disk, self.local, self.active,
                           self.kappa)
            plant.step(ref, rate, self.kappa)
            readings, tau = plant.sense()
            for i in range(2):
                qn[:, i * n:(i + 1) * n] = readings[:, i] @ pinv[i].T
            tau_t = torch.from_numpy(tau)
            for obs, judges in shared:
                _raw_sensors(obs.z.numpy(), readings, ns)
                obs.step(t, q, tau_t)
                if observed is not None:
                    observed(k, obs)
                for w in judges:
                    w.judge(t)
            bar.update()
        bar.close()


def _raw_sensors(z: np.ndarray, readings: np.ndarray, ns: int) -> None:
    """An observer's raw sensor vector ``z`` (B, ·) from the plant's readings (B, 2, ns + 2),
    in place: [strings p; strings c; capstans p; capstans c]."""
    z[:, :ns], z[:, ns:2 * ns] = readings[:, 0, :ns], readings[:, 1, :ns]
    z[:, 2 * ns:2 * ns + 2], z[:, 2 * ns + 2:] = readings[:, 0, ns:], readings[:, 1, ns:]
