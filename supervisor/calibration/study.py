"""Calibration against robots that differ from their file: recordings and seeded fits.

:func:`chirp_recordings` records the chirp on plants whose parameters are the truths given:
the detection suite's batched plant (:class:`crguard.supervisor.detection.plant.ChainPlant`:
the full nonlinear coupled chain with tendon friction, the simulated robot's capstan PD
controller, string encoders with 0.1 mm noise and their quantization, motor encoders, motor
current noise), with each torque recomputed every plant substep and twice the substeps the
fit's own model uses; the shape is sensed from the noisy strings and capstan angles by the
segments' least-squares shape sensor, as the service senses it. What the fit sees is what a
logger on the robot records: ``t``, the sensed ``q`` and the measured torques.

:func:`coverage` draws ``runs`` robots (EI_x and EI_y each within ±``ei``, every fitted μ
within ±``mu``, seeded), records the chirp on each and fits all of them side by side: each fit
is scipy's own least squares in its own thread, and :class:`Lockstep` gathers the threads'
simulation requests into one batched simulation.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from crguard.segments import Robot
from crguard.segments.chain import chain_params
from crguard.segments.config import RobotConfig
from crguard.segments.draws import stack_chains
from crguard.supervisor.detection.plant import ChainPlant, SensorModel, gravity_for

from .chirp import ChirpSpec, trajectory
from .fit import FitResult, fit, window_samples, with_input_noise
from .parameters import Parameter, configure
from .simulate import CHUNK, ChirpSimulator, Recording, chain_segments

#: the hold before the chirp ends when no modal coefficient moved more than SETTLED_CHANGE
#: (1/m) over SETTLE_BLOCK_S (s), or after SETTLE_MAX_S (s). The smooth-Coulomb friction law
#: has no stiction: after the large first angle the chain creeps toward its frictionless
#: pose for tens of seconds (0.01–0.03 1/m per 0.1 s after 5 s), in the plant as in the fit's
#: model, so the record may start creeping; the fit starts the model there with zero rate,
#: which a friction-dominated creep forgets within milliseconds.
SETTLED_CHANGE, SETTLE_BLOCK_S, SETTLE_MAX_S = 2.0e-3, 0.1, 5.0
#: re-noised simulations per fit for the input-noise term (one compiled chunk)
INPUT_DRAWS = CHUNK
#: the simulated robot's capstan PD gains (configs/scenarios/chirp.yaml)
KP_NM_PER_RAD, KD_NM_S_PER_RAD = 20.0, 1.0


def chirp_recordings(cfg: RobotConfig, truths: Sequence[RobotConfig], segment: str,
                     spec: ChirpSpec, rate_hz: float = 400.0, seed: int = 0,
                     compile: bool = True, sensors: SensorModel | None = None,
                     oversample: int = 2) -> list[Recording]:
    """One chirp recording per truth (see the module docstring), on one time grid."""
    robot = Robot(cfg)
    names = chain_segments(cfg)
    rows = len(truths)
    chains = [chain_params(c) for c in truths]
    padded = chains + [chains[-1]] * (-rows % CHUNK)  # whole compiled chunks
    plant = ChainPlant(robot, stack_chains(padded), names,
                       gravity_for(robot, "mounted", len(padded)), 1.0 / rate_hz, compile,
                       kp=KP_NM_PER_RAD, kd=KD_NM_S_PER_RAD,
                       sensors=sensors or SensorModel(torque_interval_mean=True), seed=seed,
                       chunk=CHUNK)
    t, cols = trajectory(spec, names, segment, rate_hz)
    ref = np.stack([cols[f"{s}.theta{k}"] for s in names for k in range(2)], axis=1)
    rate = np.stack([cols[f"{s}.theta{k}_rate"] for s in names for k in range(2)], axis=1)
    b = len(padded)
    hold, zero = np.repeat(ref[:1], b, 0), np.zeros((b, 4))
    plant.start(hold, substeps=oversample * plant.substeps_for(plant.period))
    # held at the chirp's first angle before recording (the scenario's `start: equilibrium`):
    # the large first angle saturates the capstans, so the pre-roll alone leaves the chain
    # moving (see SETTLE_MAX_S)
    block = max(1, int(round(SETTLE_BLOCK_S * rate_hz)))
    for _ in range(int(SETTLE_MAX_S / SETTLE_BLOCK_S)):
        before = plant.q.clone()
        for _ in range(block):
            plant.step(hold, zero, torch.zeros_like(plant.q))
        if float((plant.q - before).abs().max()) < SETTLED_CHANGE:
            break
    half = plant.n // 2
    sensors_of = [robot.segments[n].sensor for n in names]
    q_log = np.empty((len(t), b, plant.n))
    tau_log = np.empty((len(t), b, 4))
    kappa = torch.zeros_like(plant.q)
    for k in range(len(t)):
        if k:
            plant.step(np.repeat(ref[k - 1:k], b, 0), np.repeat(rate[k - 1:k], b, 0), kappa)
        readings, torques = plant.sense()
        for j, sensor in enumerate(sensors_of):
            q_log[k, :, j * half:(j + 1) * half] = sensor.solve(
                torch.from_numpy(readings[:, j])).numpy()
        tau_log[k] = torques  # the mean over [t_{k-1}, t_k), as a logger's sample k holds it
    return [Recording(t=t.copy(), q=q_log[:, i].copy(), tau=tau_log[:, i].copy(),
                      segments=names, source=f"plant row {i} (seed {seed})")
            for i in range(rows)]


class Lockstep:
    """Simulation requests of ``active`` threads gathered into one batched run.

    Each thread calls :meth:`submit` with its parameter sets and recording index; the last of
    the live threads to submit runs everyone's rows in one :meth:`ChirpSimulator.run` and wakes
    the others. A thread that has finished calls :meth:`leave`."""

    def __init__(self, simulator: ChirpSimulator, active: int) -> None:
        self.sim = simulator
        self.active = active
        self._cond = threading.Condition()
        self._pending: list[tuple[int, list[RobotConfig], int]] = []
        self._results: dict[int, np.ndarray | BaseException] = {}
        self._next = 0

    def submit(self, cfgs: list[RobotConfig], group: int) -> np.ndarray:
        with self._cond:
            ticket = self._next
            self._next += 1
            self._pending.append((ticket, cfgs, group))
            self._maybe_run()
            while ticket not in self._results:
                self._cond.wait()
            out = self._results.pop(ticket)
        if isinstance(out, BaseException):
            raise out
        return out

    def leave(self) -> None:
        with self._cond:
            self.active -= 1
            self._maybe_run()

    def _maybe_run(self) -> None:
        if not self._pending or len(self._pending) < self.active:
            return
        batch, self._pending = self._pending, []
        cfgs = [c for _, cs, _ in batch for c in cs]
        groups = [g for _, cs, g in batch for _ in cs]
        try:
            out = np.concatenate([self.sim.run(cfgs[i:i + self.sim.rows],
                                               groups[i:i + self.sim.rows])
                                  for i in range(0, len(cfgs), self.sim.rows)])
            start = 0
            for ticket, cs, _ in batch:
                self._results[ticket] = out[start:start + len(cs)]
                start += len(cs)
        except BaseException as exc:  # every waiting fit gets the failure, none hangs
            for ticket, _, _ in batch:
                self._results[ticket] = exc
        self._cond.notify_all()


def fit_together(cfg: RobotConfig, params: Sequence[Parameter], recs: Sequence[Recording],
                 compile: bool = True, max_nfev: int = 30,
                 on_batch: Callable[[], None] | None = None,
                 input_draws: int = INPUT_DRAWS, seed: int = 0) -> list[FitResult]:
    """Fit ``params`` to each recording, all fits side by side (see :class:`Lockstep`), then
    account for the noise on each fit's inputs with ``input_draws`` re-noised simulations
    (:func:`~.fit.with_input_noise`; 0: not)."""
    rows_needed = len(recs) * (len(params) + 1)
    rows = max(CHUNK, min(rows_needed, 8 * CHUNK))
    sim = ChirpSimulator(cfg, recs, rows, compile=compile)
    lock = Lockstep(sim, len(recs))
    results: list[FitResult | BaseException | None] = [None] * len(recs)

    def one(i: int) -> None:
        def simulate(ratio_rows: np.ndarray) -> np.ndarray:
            return lock.submit([configure(cfg, params, r) for r in ratio_rows], i)

        try:
            results[i] = fit(params, simulate, recs[i].q, window=window_samples(recs[i].t),
                             max_nfev=max_nfev, on_simulation=on_batch if i == 0 else None)
        except BaseException as exc:
            results[i] = exc
        finally:
            lock.leave()

    threads = [threading.Thread(target=one, args=(i,), name=f"crguard-fit-{i}")
               for i in range(len(recs))]
    for th in threads:
        th.start()
    try:
        for th in threads:
            th.join()
    except KeyboardInterrupt:  # Ctrl-C: the running simulation stops at its next sample,
        sim.cancel.set()  # every fit gets the cancellation, and the threads end before we do
        for th in threads:
            th.join()
        raise
    out: list[FitResult] = []
    for r in results:
        if isinstance(r, BaseException) or r is None:
            raise RuntimeError(f"a calibration fit failed: {r}") from (
                r if isinstance(r, BaseException) else None)
        out.append(r)
    if input_draws < 2:
        return out
    cfgs = [configure(cfg, params, r.ratios) for r in out for _ in range(input_draws)]
    groups = [i for i in range(len(out)) for _ in range(input_draws)]
    renoised = np.concatenate([sim.run(cfgs[k:k + sim.rows], groups[k:k + sim.rows],
                                       noise_seed=seed + k)
                               for k in range(0, len(cfgs), sim.rows)])
    if on_batch is not None:
        on_batch()
    return [with_input_noise(r, renoised[i * input_draws:(i + 1) * input_draws])
            for i, r in enumerate(out)]


@dataclass(frozen=True)
class CoverageRun:
    truth: np.ndarray  # (p,) true values
    result: FitResult

    @property
    def error_pct(self) -> np.ndarray:
        return 100.0 * (self.result.values - self.truth) / self.truth

    @property
    def covered(self) -> np.ndarray:
        lo, hi = self.result.interval()
        return (lo <= self.truth) & (self.truth <= hi)


def draw_truths(cfg: RobotConfig, params: Sequence[Parameter], runs: int, ei: float,
                mu: float, seed: int) -> tuple[list[RobotConfig], np.ndarray]:
    """``runs`` robots with each parameter's ratio drawn uniformly within ±``ei`` (EI) or
    ±``mu`` (friction), seeded; (configs, true values (runs, p))."""
    rng = np.random.default_rng(seed)
    ratios = np.empty((runs, len(params)))
    for j, p in enumerate(params):
        half = mu if ".mu" in p.name else ei
        ratios[:, j] = 1.0 + half * rng.uniform(-1.0, 1.0, runs)
    truths = [configure(cfg, params, r) for r in ratios]
    values = np.array([[p.value(r) for p, r in zip(params, row, strict=True)]
                       for row in ratios])
    return truths, values


def coverage(cfg: RobotConfig, params: Sequence[Parameter], segment: str, runs: int = 20,
             ei: float = 0.30, mu: float = 0.50, seed: int = 0, spec: ChirpSpec | None = None,
             compile: bool = True, max_nfev: int = 30,
             on_batch: Callable[[], None] | None = None) -> tuple[list[CoverageRun], float]:
    """Seeded robots recorded and fitted (see the module docstring); the runs and the wall
    time of the fits (s, recordings excluded)."""
    spec = spec or ChirpSpec()
    truths, values = draw_truths(cfg, params, runs, ei, mu, seed)
    recs = chirp_recordings(cfg, truths, segment, spec, seed=seed, compile=compile)
    t0 = time.perf_counter()
    results = fit_together(cfg, params, recs, compile=compile, max_nfev=max_nfev,
                           on_batch=on_batch, seed=seed)
    wall = time.perf_counter() - t0
    return [CoverageRun(values[i], r) for i, r in enumerate(results)], wall
