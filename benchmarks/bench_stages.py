"""Benchmark of the service cycle's two big stages in isolation: no threads, no robot.

The real service is built from configs/service/sim.yaml (coupled chain, compiled model) at
1 kHz, without its API and recording, and two of its cycle stages are called directly on
sensor readings of the robot's straight pose plus encoder-size noise:

- ``estimators``: the state estimator, the observer (one compiled model call) and its update,
  timed with the GMO's numpy update, with its torch update, and with the numpy update but the
  base class's per-cycle checks and the backward difference as torch operators (what the
  numpy views of ``estimators/base.py`` and ``velocity.py`` replace), in rotating rounds;
- ``contact``: localization over the chain's 12 disks of a residual that is a 25 N point
  force at the distal 4th disk plus noise (the stage solves only while in contact), on
  alternate calls through the loop's point localizer (``estimators/point_localizer.py``)
  and through the wrench solver's general ``localize``;
- a full garbage collection of the built service, before and after its start-up objects are
  frozen out of the collector (``loop.freeze_gc``, ``crguard.configs.realtime``), ms;
- the whole numeric cycle (the sensing solve, the estimator and contact stages, in contact)
  against the compiled model call alone, call by call in one run (``cycle_numeric_p50_us``,
  ``model_call_p50_us``, ``cycle_over_model``);
- where the estimator stage's time goes: the compiled model call alone in a loop, the same
  with 4 MB of memory written between calls (how much it depends on the caches), and the
  stage with that call answered from a cache (its output at the stage's first call): what
  is left is the Python and numpy around it.

    python benchmarks/bench_stages.py [--cycles 2000] [--rounds 4]

Medians and 99th percentiles of per-call wall time, µs. Pin it for stable figures
(`taskset -c 1`). The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from crguard.configs.realtime import freeze_objects, keep_heap, unfreeze_objects
from crguard.estimators.gmo import MomentumObserver
from crguard.supervisor.config import load_service_config
from crguard.supervisor.service import Service

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "service" / "sim.yaml"
FORCE_N = (20.0, -15.0)
DISTAL_DISK = 4
L2_FLUSH_BYTES = 4 << 20  # this machine's L2 (lscpu)


def _p(samples: list[float], q: float) -> float:
    return round(float(np.percentile(samples, q)) * 1e6, 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=2000, help="calls per round")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="config override, as `crguard sim --set` (robot.… for the robot file)")
    args = ap.parse_args(argv)
    keep_heap()
    with tempfile.TemporaryDirectory(prefix="crguard-stages-") as tmp:
        loaded = load_service_config(CONFIG, [f"eventlog.path={Path(tmp) / 'ev.sqlite3'}",
                                              "recording.enabled=false", "loop.rate_hz=1000",
                                              # times the stages: no rate check at build
                                              "loop.max_cycle_share=null", *args.overrides])
        svc = Service(loaded, token=None)  # no REST front end (rest=None)
        try:
            result = _gc_pause()
            result.update(_run(svc, args.cycles, args.rounds))
        finally:
            svc.stop()
    result["malloc_tunables"] = os.environ.get("GLIBC_TUNABLES")
    print(json.dumps(result))
    return 0


def _gc_pause(repeats: int = 3) -> dict[str, Any]:
    """Median wall time of a full collection, ms, with the heap as built and frozen."""
    out: dict[str, Any] = {"gc_objects": len(gc.get_objects())}
    for key in ("gc_full_collection_ms", "gc_full_collection_frozen_ms"):
        if key.endswith("frozen_ms"):
            out["gc_frozen_objects"] = freeze_objects()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            gc.collect()
            times.append(time.perf_counter() - t0)
        out[key] = round(statistics.median(times) * 1e3, 3)
    unfreeze_objects()
    return out


def _run(svc: Service, cycles: int, rounds: int) -> dict[str, Any]:
    """The estimator and contact stages in rotating rounds, then where the estimator stage's
    time goes (:func:`_model_share`)."""
    rng = np.random.default_rng(0)
    observer = svc.groups[0].estimator
    assert isinstance(observer, MomentumObserver), "the benchmark needs the GMO (sim.yaml)"
    readings = np.stack([svc.robot.segments[n].sensor_readings(
        torch.zeros((1, svc.n_coords), dtype=torch.float64))[0].numpy() for n in svc.names])
    contact = svc.contact
    chain = contact.chain
    assert chain is not None, "the benchmark needs the coupled chain (configs/service/sim.yaml)"
    point = contact._chain_fast
    assert point is not None, "the benchmark needs a point contact without a track_window"

    def cycle(k: int, in_contact: bool, times_e: list[float], times_c: list[float],
              times_numeric: list[float] | None = None) -> None:
        svc.z[:] = readings + rng.normal(0.0, 1e-4, readings.shape)
        ts = time.perf_counter()
        for i, pinv in enumerate(svc.sensing.pinv):
            np.matmul(pinv, svc.z[i], out=svc.q[i])
        t0 = time.perf_counter()
        svc._estimate(k * svc.period)
        t1 = time.perf_counter()
        if in_contact:
            svc.residual[:] = kappa + rng.normal(0.0, 0.02, kappa.shape)
            svc.residual_valid[:] = True
            # the rounds alternate the two localizers; the numeric cycle runs the loop's own
            contact._chain_fast = point if k % 2 == 0 or times_numeric is not None else None
        geo = observer.geometry()
        if geo is not None:
            contact.set_disk_jacobians(geo.disk_jacobians.numpy())
        contact.update(svc.residual, svc.residual_valid, svc._observed_force)
        t2 = time.perf_counter()
        times_e.append(t1 - t0)
        times_c.append(t2 - t1)
        if times_numeric is not None:
            times_numeric.append(t2 - ts)

    warm_e: list[float] = []
    for k in range(200):  # the filters settle; the disk Jacobians exist
        cycle(k, False, warm_e, [])
    kappa = _chain_residual(svc)
    est, loc, loc_general, k = _rounds(svc, cycle, point, 200, cycles, rounds)
    out = _summary(svc, est, loc, loc_general, cycles, rounds)
    out.update(_model_share(svc, cycle, k, cycles))
    out.update(_numeric_cycle(svc, cycle, k + cycles, cycles))
    return out


def _model_call(svc: Service) -> tuple[Any, Any, tuple[torch.Tensor, ...]]:
    """The observer's evaluator, its compiled cycle function and arguments at the straight
    pose (zero rates and torques)."""
    observer = svc.groups[0].estimator
    assert isinstance(observer, MomentumObserver)
    ev = observer._terms._ev
    q = torch.zeros(1, svc.n_coords * len(svc.names), dtype=torch.float64)
    args = (q, q.clone(), torch.zeros(1, 2 * len(svc.names), dtype=torch.float64),
            ev._gravity)
    return ev, ev._cycle, args


def _numeric_cycle(svc: Service, cycle: Any, k: int, cycles: int) -> dict[str, float]:
    """The whole numeric cycle in contact (the sensing solve, the estimator stage, the contact
    stage through the point localizer) and the compiled model call alone, alternating call by
    call, so both see the same machine: their p50s, µs, and the ratio."""
    _, model, args = _model_call(svc)
    numeric: list[float] = []
    alone: list[float] = []
    for _ in range(cycles):
        cycle(k, True, [], [], numeric)
        k += 1
        with torch.no_grad():
            t0 = time.perf_counter()
            model(*args)
            alone.append(time.perf_counter() - t0)
    return {"cycle_numeric_p50_us": _p(numeric, 50),
            "cycle_numeric_p99_us": _p(numeric, 99),
            "model_call_p50_us": _p(alone, 50),
            "cycle_over_model": round(statistics.median(numeric) / statistics.median(alone), 2)}


def _chain_residual(svc: Service) -> np.ndarray:
    """The chain residual (the service's residual layout) of the force ``FORCE_N`` at the
    distal ``DISTAL_DISK``, from the contact stage's design (its disk Jacobians must exist)."""
    contact = svc.contact
    chain = contact.chain
    assert chain is not None
    n = svc.n_coords
    design = contact.chain_solver.design(contact._chain_jac)[0]  # (D, 2n, 2)
    numbers = list(contact.chain_solver.disk_numbers)  # chain disk numbers, parent's first
    candidate = numbers.index(chain.parent_disks + DISTAL_DISK)
    kappa_chain = design[candidate] @ np.array(FORCE_N)
    kappa = np.zeros_like(svc.residual)
    p_row, c_row = chain.rows
    kappa[p_row], kappa[c_row] = kappa_chain[:n], kappa_chain[n:]
    return kappa


def _rounds(svc: Service, cycle: Any, point: Any, k: int, cycles: int, rounds: int
            ) -> tuple[dict[str, list[float]], list[float], list[float], int]:
    """Rotating rounds of in-contact cycles from cycle number ``k``: the estimator stage's
    times per variant, the contact stage's through the point localizer and through the
    general ``localize``, s, and the next cycle number. Restores the observer and the
    contact stage's ``point`` localizer as built."""
    observer = svc.groups[0].estimator
    assert isinstance(observer, MomentumObserver)
    contact = svc.contact
    fast_update = observer.numpy_update
    variants = ("numpy_update", "torch_update", "torch_checks")
    est: dict[str, list[float]] = {key: [] for key in variants}
    loc: list[float] = []
    loc_general: list[float] = []
    flags, views = observer._flags, getattr(observer.velocity, "_views", None)
    for r in range(rounds):
        for key in variants[r % 3:] + variants[:r % 3]:
            observer.numpy_update = None if key == "torch_update" else fast_update
            observer._flags = None if key == "torch_checks" else flags
            if views is not None:
                observer.velocity._views = None if key == "torch_checks" else views  # type: ignore[attr-defined]
            times_c: list[float] = []
            for _ in range(cycles):
                cycle(k, True, est[key], times_c)
                k += 1
            first = k - cycles  # the round's first call: even k went to the point localizer
            loc += times_c[(first % 2)::2]
            loc_general += times_c[1 - (first % 2)::2]
    observer.numpy_update, observer._flags = fast_update, flags
    contact._chain_fast = point
    if views is not None:
        observer.velocity._views = views  # type: ignore[attr-defined]
    return est, loc, loc_general, k


def _summary(svc: Service, est: dict[str, list[float]], loc: list[float],
             loc_general: list[float], cycles: int, rounds: int) -> dict[str, Any]:
    """Percentiles (µs) and ratios of the rounds' stage times, and the contact stage's state."""
    contact = svc.contact
    assert contact.chain is not None
    disk = int(contact.disk[contact.chain.rows[1]])
    out: dict[str, Any] = {
        "estimators_p50_us": _p(est["numpy_update"], 50),
        "estimators_p99_us": _p(est["numpy_update"], 99),
        "estimators_torch_update_p50_us": _p(est["torch_update"], 50),
        "estimators_torch_update_p99_us": _p(est["torch_update"], 99),
        "estimators_torch_checks_p50_us": _p(est["torch_checks"], 50),
        "contact_p50_us": _p(loc, 50),
        "contact_p99_us": _p(loc, 99),
        "contact_general_localize_p50_us": _p(loc_general, 50),
        "contact_general_localize_p99_us": _p(loc_general, 99),
        "contact_disk": disk,
        "contact_qp_solves": contact.chain_solver.qp_solves,
        "contact_box_solves": contact.chain_solver.box_solves,
        "cycles_per_round": cycles,
        "rounds": rounds,
    }
    out["torch_over_numpy_update"] = round(
        statistics.median(est["torch_update"]) / statistics.median(est["numpy_update"]), 2)
    out["general_over_point_localizer"] = round(
        statistics.median(loc_general) / statistics.median(loc), 2)
    out["torch_checks_over_numpy_checks"] = round(
        statistics.median(est["torch_checks"]) / statistics.median(est["numpy_update"]), 2)
    return out


def _model_share(svc: Service, cycle: Any, k: int, cycles: int) -> dict[str, float]:
    """The model call alone, and the estimator stage with the model answered from a cache."""
    ev, model, args = _model_call(svc)
    alone: list[float] = []
    flushed: list[float] = []
    l2 = np.ones(L2_FLUSH_BYTES // 8)
    with torch.no_grad():
        for _ in range(cycles):
            t0 = time.perf_counter()
            model(*args)
            alone.append(time.perf_counter() - t0)
        for _ in range(cycles):
            l2 += 1.0  # write 4 MB (this machine's L2) between calls
            t0 = time.perf_counter()
            model(*args)
            flushed.append(time.perf_counter() - t0)
    cached: list[Any] = []

    def from_cache(*a: torch.Tensor) -> Any:
        if not cached:  # the real output at the stage's own state, then that one again
            cached.append(model(*a))
        return cached[0]

    ev._cycle = from_cache
    without: list[float] = []
    try:
        for _ in range(cycles):
            cycle(k, False, without, [])
            k += 1
    finally:
        ev._cycle = model
    return {"model_call_alone_p50_us": _p(alone, 50),
            "model_call_after_4mb_written_p50_us": _p(flushed, 50),
            "estimators_without_model_p50_us": _p(without, 50)}

if __name__ == "__main__":
    # as the `crguard` command does: glibc's malloc tunable, set by re-executing this script
    # once (crguard.configs.process_env; CRGUARD_MALLOC_TUNABLES=off runs without it)
    from crguard.configs.process_env import reexec_with_malloc_tunables

    reexec_with_malloc_tunables()
    raise SystemExit(main())
