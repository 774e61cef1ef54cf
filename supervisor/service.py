"""The supervisor service: build everything once, then run the fixed-rate safety loop.

Build (`Service(loaded_config, token=...)`): load the robot model; open the robot I/O plugin
the config names (`robot_io.plugin`, `crguard.drivers.robot_io`: the reference robot's
`can_udp` opens one string-encoder stream per segment, the CAN motor bus, optionally the skin,
and the command outputs); build the state estimator, the contact estimators (one instance per
estimator name, batched over the segments that use it), the contact stage (wrench,
localization, thresholds; supervisor/contact.py), the geometry stage (supervisor/geometry.py),
the event log and its writer, the policy, the reaction stage (commands out;
supervisor/reaction.py), the snapshot buffer, the rerun recorder and the REST front end that
the composition root passes (`rest=`, see `crguard.supervisor.composition`; the core never
imports the REST package). The loop then reuses preallocated numpy/torch buffers; what still
allocates per cycle is float boxing, the robot I/O's samples and the model's small tensors.

Loop (`supervisor/loop.py`: deadlines `t0 + k·dt`, absolute, and the watchdog), per cycle `k`:

  poll robot I/O → newest samples → staleness → shape sensing `q` → state estimator `q̇` →
  coupling forces → estimators (batched over segments) → wrench + contact disk → thresholds →
  policy → commands out (quick stop / compliance / heartbeat) → snapshot publish → recorder
  (decimated, and every cycle's raw inputs: `crguard replay RUN.rrd` runs on them)

Two-segment robots (`estimators.coupling`, docs/model.md §12): by default one observer on the
coupled chain ``[q_parent; q_child]`` and localization over the disks of both segments, which
names the touched segment; or the paper's per-segment observers (segments/coupling.py: the
parent's model carries the child lumped into its end disk, the child's gravity follows the
parent's pose, a contact on the child is removed from the parent's residual before the parent
is judged).

Fail-safe: a stale or missing sensor, non-finite state, an implausible shape, an estimator
exception, an overrun streak and a slack tendon all reach the policy as fault bits and latch
STOP there. A cycle that ends after the next deadline is an overrun; missed deadlines are
skipped and counted, never caught up. Units: SI; loop time `t` in s; cycle times in µs.
"""

from __future__ import annotations

import gc
import logging
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from crguard.configs.realtime import (
    SchedulingError,
    check_thread_scheduling,
    freeze_objects,
    keep_heap,
    unfreeze_objects,
)
from crguard.drivers.base import DriverError
from crguard.drivers.command_types import (
    Heartbeat,
    QuickStop,
    StopReason,
    SupervisorState,
)
from crguard.drivers.registry import resolve_robot_io
from crguard.drivers.robot_io import RobotIO
from crguard.estimators.base import Estimator
from crguard.segments.robot import Robot
from crguard.supervisor.config import LoadedConfig
from crguard.supervisor.contact import ContactStage
from crguard.supervisor.errors import RateError as RateError
from crguard.supervisor.errors import ServiceError as ServiceError
from crguard.supervisor.estimation_stage import EstimationStage, LoopState
from crguard.supervisor.eventlog import EventLog, EventWriter
from crguard.supervisor.events import Fault
from crguard.supervisor.geometry import GeometryStage
from crguard.supervisor.handle import LocalService, RestEndpoint, RestLauncher
from crguard.supervisor.loop import FixedRateLoop, LoopCounters
from crguard.supervisor.policy import Policy
from crguard.supervisor.publish import PublishStage, snapshot_layout
from crguard.supervisor.rate_check import check_rate, time_numeric_cycle
from crguard.supervisor.reaction import ReactionStage
from crguard.supervisor.recording import Recorder, default_path, events_path_beside, side_camera
from crguard.supervisor.recording_inputs import InputTap
from crguard.supervisor.sensing_stage import SensingStage
from crguard.supervisor.snapshot import SnapshotBuffer

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

_F_NON_FINITE = int(Fault.NON_FINITE_STATE)
_F_ESTIMATOR = int(Fault.ESTIMATOR_EXCEPTION)
_F_STALL = int(Fault.LOOP_STALL)

STAGES = ("poll", "sensing", "estimators", "contact", "publish")


def _no_geometry() -> None:
    """No observer geometry (the per-segment path evaluates its own kinematics)."""
    return None


class Service:
    """The built service. `start()` runs the loop on its own thread and serves the API;
    `stop()` shuts everything down in reverse order. Use as a context manager."""

    def __init__(
        self,
        loaded: LoadedConfig,
        *,
        token: str | None,
        estimator_classes: Mapping[str, type[Estimator]] | None = None,
        rest: RestLauncher | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.loaded = loaded
        cfg = loaded.service
        self.config = cfg
        self.token = token
        self._clock = clock
        self.names: tuple[str, ...] = cfg.segment_names
        self.period = cfg.loop.period_s
        self._settle_s = cfg.loop.settle_s
        self.counters = LoopCounters()
        #: timing, deadlines and the watchdog (supervisor/loop.py), stepping this service
        self.loop = FixedRateLoop(self, cfg.loop, clock, self.counters)
        self._opened: list[Any] = []
        self.api: RestEndpoint | None = None
        self.recorder: Recorder | None = None
        self._rest = rest  # None: no REST front end (benchmarks, tools)
        self.error: BaseException | None = None
        self.final_event_id = 0  # the newest event id when the service stopped
        self._started_noted = False  # "service started" is in the log: "stopped" goes too
        #: objects frozen out of the garbage collector at start (loop.freeze_gc; the freeze is
        #: process-wide: stopping one of several services in a process unfreezes all)
        self.frozen_objects = 0
        self.build_cycle_s = math.nan  # until the build has timed it
        try:
            self._build(estimator_classes or {})
        except BaseException:
            self._close_all()
            raise

    # -- build -------------------------------------------------------------------------------

    def _build(self, estimator_classes: Mapping[str, type[Estimator]]) -> None:
        cfg = self.config
        try:  # before anything is built: a setting the loop will not get fails here
            check_thread_scheduling(cfg.loop.realtime_priority, cfg.loop.cpus)
        except SchedulingError as exc:
            raise ServiceError(str(exc)) from exc
        torch.set_num_threads(cfg.loop.torch_threads)
        if cfg.loop.keep_heap and not keep_heap():
            log.warning("loop.keep_heap: this C library has no mallopt; freed memory goes "
                        "back to the OS and model calls may fault pages in")
        robot = Robot(self.loaded.service_robot)  # the model settings applied
        self.robot = robot
        names = list(self.names)
        n = robot.segments[names[0]].n_coords
        if any(robot.segments[s].n_coords != n for s in names):
            raise ServiceError("every segment needs the same number of modal coordinates")
        self.n_coords = n
        self.params = robot.stacked_params(names)
        self._build_robot_io(robot, names)
        self._build_state(robot, names)
        self.estimation = EstimationStage(
            robot, cfg, self.channels, self.params,
            LoopState(self.q, self._q_prev, self.qd, self.tau, self.q_t, self.tau_t, self.period),
            self.robot_io, self.counters, estimator_classes)
        est = self.estimation  # its buffers, read by the loop and the snapshot (same memory)
        self.z, self.z_t = est.z, est.z_t
        self.groups, self.coupling, self.chain_rows = est.groups, est.coupling, est.chain_rows
        self.residual, self.residual_valid = est.residual, est.residual_valid
        self.estimator_error, self._observed_force = est.estimator_error, est.observed_force
        # Contact stage: thresholds, wrench QP and localization, built once.
        self.contact = ContactStage(robot, names, cfg.estimators, cfg.policy.unit, self.period,
                                    self.coupling, self.chain_rows)
        chain_geometry = (self.groups[0].estimator.geometry if self.chain_rows is not None
                          else _no_geometry)
        self.geometry = GeometryStage(robot, names, self.params, self.contact, self.coupling,
                                      self.chain_rows, chain_geometry)
        self._geometry_every = cfg.geometry_every
        self.geometry.update(self.q, self.q_t)
        #: median numeric cycle (estimators and contact stage) timed at build, s
        self.build_cycle_s = time_numeric_cycle(self.estimation, self.contact, self.period,
                                                self._clock)
        check_rate(cfg.loop, self.build_cycle_s)
        self._build_events(robot, names)

    def _build_robot_io(self, robot: Robot, names: list[str]) -> None:
        """The robot I/O plugin the config names (robot_io.plugin), opened now so that a port
        in use fails the build, not the first cycle; the shape sensing it reads for."""
        cfg = self.config
        #: shape sensing and its faults (supervisor/sensing_stage.py)
        self.sensing = SensingStage(robot, names)
        self.channels = self.sensing.channels
        try:
            cls = resolve_robot_io(cfg.robot_io.plugin)
            io: RobotIO = cls(cfg, self.channels, clock=self._clock)
        except DriverError as exc:
            raise ServiceError(str(exc)) from exc
        self._open(io)
        self.robot_io = io

    def _build_state(self, robot: Robot, names: list[str]) -> None:
        """The loop's state buffers."""
        p, n = len(names), self.n_coords
        dtype = self.params.stiffness.dtype
        # State buffers (numpy, with torch views on the same memory for the estimators).
        self.q: FloatArray = np.zeros((p, n))
        self.qd: FloatArray = np.zeros((p, n))
        self.tau: FloatArray = np.zeros((p, 2))
        self._q_prev: FloatArray = np.zeros((p, n))
        self.q_t = torch.from_numpy(self.q)
        self.qd_t = torch.from_numpy(self.qd)
        self.tau_t = torch.from_numpy(self.tau)
        if dtype != torch.float64:
            raise ServiceError("the service runs the model in float64 (robot dtype float64)")

    def _build_events(self, robot: Robot, names: list[str]) -> None:
        """Events, policy, snapshot, the API handle and front end, the recorder."""
        cfg = self.config
        p, n = len(names), self.n_coords
        k_nodes = int(self.params.nodes.shape[-1])
        # Events, policy, snapshot, API handle, recorder. One timestamp names this run's
        # recording and, unless eventlog.path is set, its own event log beside it.
        run_recording = default_path(cfg.recording)
        recording = cfg.recording.model_copy(update={"path": run_recording})
        self.event_log = EventLog(cfg.eventlog.path or events_path_beside(run_recording))
        self._opened.append(self.event_log)
        self.writer = EventWriter(self.event_log)
        self.policy = Policy(cfg.policy, names)
        layout, self._diagnostics = snapshot_layout(
            cfg, names, self.groups if self.chain_rows is None else [], self.robot_io, n,
            k_nodes, self.geometry.n_disks)
        self.layout = layout
        self.buffer = SnapshotBuffer(layout, stats_window=cfg.loop.stats_window)
        self.handle = LocalService(self.policy, self.event_log, self.writer, self.buffer,
                                   stale_after_s=max(0.1, 20 * self.period), clock=self._clock)
        self._ages: FloatArray = np.full(len(self.robot_io.source_names), math.inf)
        if self._rest is not None:
            # launched now, so a server process's imports and its bind overlap the rest of the
            # build: a started robot does not wait for them (start() only checks that it serves)
            self.api = self._rest(self.handle, cfg.api, self.token)
            self._opened.append(self.api)
            self.handle.add_health_check(self.api.health_reason)
        if cfg.recording.enabled:
            root = self.geometry.parent.index(None)  # the view frames the straight pose
            camera = side_camera(self.geometry.mount_p[root], self.geometry.mount_r[root][:, 2],
                                 sum(robot.segments[s].length for s in names))
            tap = InputTap(self.z, self.tau, self._ages, self.robot_io, self.loop, self.channels,
                           cfg.loop.rate_hz) if cfg.recording.raw else None  # every cycle's inputs
            self.recorder = Recorder(recording, layout, camera=camera, inputs=tap)
            self._opened.append(self.recorder)
            self.writer.add_listener(self.recorder.log_events)
            self.handle.add_health_check(self.recorder.health_reason)
            self.handle.add_queue("recording", self.recorder.queued, self.recorder.peak_depth)
        self._levels = [0.0] * p
        self._faults = [0] * p
        #: commands out (quick stop, compliance, heartbeat) through the robot I/O
        self.reaction = ReactionStage(self.robot_io, self.policy, cfg.commands, self.counters,
                                      self.contact_force_base, self._contact_disk)
        self.t = 0.0
        self.cycle = 0
        self.stage_s: FloatArray = np.zeros(len(STAGES))
        #: the snapshot frame and the events' context, from the stages' buffers
        self.publish = PublishStage(
            layout, self.buffer, self.robot_io, self.contact, self.geometry, self.q, self.qd,
            self.counters, self._diagnostics, [cfg.segments[s].estimator for s in names],
            self.estimator_error, self._ages)
        self._context = self.publish.contexts()
        self._stale_limit = cfg.policy.stale_limit_s
        if cfg.loop.freeze_gc:
            # The build's full collection (0.15–0.46 s on a 2-core machine), here: `start` then
            # freezes in 0.04 s, and a robot started before it (`crguard sim`'s) does not run
            # that long unwatched (its scenario clock would eat into `loop.settle_s`).
            gc.collect()

    def _open(self, endpoint: Any) -> None:
        endpoint.open()
        self._opened.append(endpoint)

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> Service:
        """Start the event writer, the API server and the loop thread."""
        if self.loop.thread is not None:
            raise ServiceError("the service is already started")
        self.writer.start()
        if self.api is not None:
            try:
                self.api.wait_serving()  # launched at build
            except BaseException:  # no API (a port in use, …): nothing of the service stays,
                self.stop()        # and its log gets no start or stop of a run that never ran
                raise
        self.handle.note(
            "service started",
            robot=self.robot.config.name,
            rate_hz=self.config.loop.rate_hz,
            segments=list(self.names),
            recording=str(self.recorder.path) if self.recorder and self.recorder.path else None,
        )
        self._started_noted = True
        if self.config.loop.freeze_gc:  # the start-up heap out of the collector's sight
            self.frozen_objects = freeze_objects(full_collection=False)
        self.loop.start(self.buffer.stats.record)
        return self

    @property
    def running(self) -> bool:
        return self.loop.running

    @property
    def url(self) -> str | None:
        return self.api.url if self.api is not None else None

    @property
    def recording_path(self) -> Path | None:
        return self.recorder.path if self.recorder is not None else None

    def request_stop(self) -> None:
        """Ask the loop to end after its current cycle (safe from a signal handler)."""
        self.loop.request_stop()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the loop ends (True) or `timeout` passes (False)."""
        return self.loop.wait(timeout)

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the loop, the API, the writer (committing queued events), the recorder and
        close every driver. Idempotent."""
        self.loop.stop(timeout)
        if self.api is not None:
            try:
                self.api.stop()
            finally:
                self.api = None
        if self.writer.running:
            if self._started_noted:
                try:
                    self.handle.note("service stopped", cycles=self.counters.cycles,
                                     missed_deadlines=self.counters.missed_deadlines)
                except Exception:  # the log may be the thing that failed
                    log.exception("could not log the service stop")
            self.handle.close(timeout)
        if not self.event_log.closed:
            self.final_event_id = self.event_log.last_id()
        self._close_all()
        if self.frozen_objects:  # the loop has ended: the collector may have them back
            unfreeze_objects()
            self.frozen_objects = 0

    def _close_all(self) -> None:
        while self._opened:
            item = self._opened.pop()
            try:
                item.close()
            except Exception:
                log.exception("closing %r failed", item)

    def __enter__(self) -> Service:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the loop: its target (supervisor/loop.py, CycleTarget) -------------------------------

    def loop_started(self, t0: float) -> None:
        # here, in the loop's thread: the intra-op count is kept per thread, and a pool sized
        # from the CPU count would spin beside the loop (tests/service/test_loop_threads.py)
        torch.set_num_threads(self.config.loop.torch_threads)
        self.handle.loop_started(t0)

    def poll_startup(self, start: float, t: float) -> bool:
        ready = self._poll_startup(start) or t >= self.config.loop.startup_timeout_s
        if ready:
            newest = self.robot_io.sensor_time_s(0)
            self.handle.note("sensors ready" if self.robot_io.all_seen() else
                             "sensors missing at start-up; failing safe", t=t,
                             # the robot's clock then, and when scoring begins
                             sensor_time_s=newest if math.isfinite(newest) else None,
                             settle_s=self._settle_s)
        return ready

    def on_stall(self) -> None:
        self.reaction.send(QuickStop(StopReason.FAULT))

    def on_failure(self, exc: BaseException) -> None:
        self.error = exc
        log.exception("the supervisor loop failed; sending quick stop")
        self.reaction.send(QuickStop(StopReason.FAULT))

    def on_exit(self) -> None:
        self.reaction.send(Heartbeat(SupervisorState.STOPPED))

    def _poll_startup(self, now: float) -> bool:
        self.robot_io.poll(now)
        self.reaction.heartbeat_due(now, SupervisorState.STARTING)
        return self.robot_io.all_seen()

    def step(self, t: float, now: float) -> None:
        """One loop cycle at loop time `t` (s), monotonic time `now` (s)."""
        self.t = t
        faults = self._faults
        for i in range(len(faults)):
            faults[i] = 0
        clock = self._clock
        stage = self.stage_s
        # 1. poll the robot I/O; 2. newest samples; 3. staleness.
        io = self.robot_io
        io.poll(now)
        t1 = clock()
        stage[0] += t1 - now
        age = io.ages(now, self._ages)
        if not age <= self._stale_limit:
            # Fast path: a stale or missing sensor stops the robot before this cycle's model
            # evaluation; the policy latches the STOP below in the same cycle.
            self.reaction.stale_stop(now)
        io.read(self.z, self.tau)
        # 4. shape sensing: q per segment.
        q = self.q
        self.sensing.shape(self.z, q)
        sensor_faults = self.sensing.faults(q, self.tau)  # slack tendon, implausible shape
        # 5. filtered q̇; 6. estimators, batched.
        finite_q: npt.NDArray[np.bool_] = np.asarray(np.isfinite(q).all(axis=1))
        t2 = clock()
        # The estimators' discrete filters assume samples dt apart: they get the executed
        # cycle's index × dt. A skipped deadline then costs one sample of model error instead
        # of a filter restart (which would forget a contact); overruns fault by policy.
        self._estimate(self.cycle * self.period)
        if self.cycle * self.period < self._settle_s:
            self.residual_valid[:] = False  # observer and state estimator still settling
        t3 = clock()
        # 7. wrench, disk, thresholds → policy levels (disk Jacobians at this cycle's state
        # where the observer's model call provides them, else from the last geometry update).
        levels = self._levels
        if self.chain_rows is not None:
            geo = self.groups[0].estimator.geometry()
            if geo is not None:
                self.contact.set_disk_jacobians(geo.disk_jacobians.numpy())
        if self.contact.uses_model_terms:
            self.estimation.model_terms_to_contact(self.contact)
        self.contact.update(self.residual, self.residual_valid, self._observed_force)
        t4 = clock()
        stage[1] += t2 - t1
        stage[2] += t3 - t2
        stage[3] += t4 - t3
        loop = self.loop
        stalled = loop.stall_pending  # the watchdog caught a stall: latched below, cleared
        for i in range(len(levels)):
            levels[i] = float(self.contact.level[i])
            f = int(sensor_faults[i])
            if not finite_q[i] or not math.isfinite(float(self.qd[i].sum())):
                f |= _F_NON_FINITE
            if self.estimator_error[i] is not None:
                f |= _F_ESTIMATOR
            if stalled:
                f |= _F_STALL
            faults[i] = f
        loop.stall_pending = False
        # 8. policy (events queued for the writer thread).
        frame = self.buffer.begin()
        handle = self.handle
        changed = handle.step_policy(frame, t, levels, faults, age, loop.last_overrun,
                                     self._context, self.contact.stop_level)
        # 9. commands out.
        self.reaction.step(now, changed, handle.hold)
        # 10. snapshot.
        if self.cycle % self._geometry_every == 0:
            self.geometry.update(self.q, self.q_t)
        self.publish.fill(frame, t, self.cycle)
        self.buffer.publish()
        # 11. recording.
        if self.recorder is not None:
            self.recorder.log_cycle(t, frame)
        stage[4] += clock() - t4
        self.cycle += 1

    def stage_means_us(self) -> dict[str, float]:
        """Mean time per cycle stage, µs, since start (poll, sensing, estimators, contact,
        policy + commands + snapshot + recording)."""
        n = max(1, self.cycle)
        return {name: float(v) / n * 1e6 for name, v in zip(STAGES, self.stage_s, strict=True)}

    # -- cycle stages ------------------------------------------------------------------------

    def _estimate(self, t: float) -> None:
        """q̇ and every estimator once (the estimation stage; benchmarks time it alone)."""
        self.estimation.step(t)

    def contact_force_base(self, i: int) -> FloatArray:
        """Estimated contact force on segment i in the robot base frame, N."""
        return self.geometry.to_base(i, self._contact_disk(i), self.contact.force_local[i])

    def _contact_disk(self, i: int) -> int:
        """Segment i's contact disk (1…; 0: none)."""
        return int(self.contact.disk[i])
