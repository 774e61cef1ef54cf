"""The loop's reaction stage: quick stop, compliance and heartbeat, out through the robot I/O.

Per cycle, after the policy (`ReactionStage.step`): a quick stop on a STOP transition and
repeated every ``commands.stop_repeat_s`` while a segment is stopped or an operator hold is on;
compliance (an admittance along the estimated force, robot base frame) on a COMPLIANCE
transition and its release when the segment leaves COMPLIANCE; a heartbeat with the supervisor
state every ``commands.heartbeat_period_s``. Between cycles the loop sends through `send` too
(the stale-sensor fast path, a stall, a failure, the exit). Times are monotonic seconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from crguard.drivers.command_types import (
    Command,
    ComplianceMode,
    Heartbeat,
    QuickStop,
    StopReason,
    SupervisorState,
)
from crguard.drivers.robot_io import RobotIO
from crguard.supervisor.config import CommandSettings
from crguard.supervisor.events import Fault, SegmentState
from crguard.supervisor.loop import LoopCounters
from crguard.supervisor.policy import Policy, Transition

FloatArray = npt.NDArray[np.float64]

_STOP = int(SegmentState.STOP)
_COMPLIANCE = int(SegmentState.COMPLIANCE)
_T_STOP = int(Transition.STOP)
_T_FAULT = int(Transition.FAULT)
_T_COMPLIANCE = int(Transition.COMPLIANCE)
_F_STALE = int(Fault.SENSOR_STALE)
_F_MISSING = int(Fault.SENSOR_MISSING)


def stop_reason(faults: int) -> int:
    """The quick stop's reason code for a segment's latched fault bits (none: force limit)."""
    if faults & (_F_STALE | _F_MISSING):
        return int(StopReason.SENSOR_STALE)
    if faults:
        return int(StopReason.FAULT)
    return int(StopReason.FORCE_LIMIT)


class ReactionStage:
    """Commands out, built once: the policy's states → quick stop, compliance, heartbeat.

    ``force_base(i)`` is segment i's estimated contact force in the robot base frame (N) and
    ``disk(i)`` its contact disk (1…, 0: none), read when compliance is commanded.
    """

    def __init__(self, io: RobotIO, policy: Policy, config: CommandSettings,
                 counters: LoopCounters, force_base: Callable[[int], FloatArray],
                 disk: Callable[[int], int]) -> None:
        self.io = io
        self.policy = policy
        self.config = config
        self.counters = counters
        self._force_base = force_base
        self._disk = disk
        self.stop_repeat_s = config.stop_repeat_s
        self.heartbeat_period_s = config.heartbeat_period_s
        self.last_stop_sent = -math.inf  # monotonic time of the newest quick stop, s
        self.last_heartbeat = -math.inf
        self.compliance_sent: list[bool] = [False] * len(policy.segments)

    def send(self, command: Command) -> None:
        """One command on every output of the robot I/O; sends and failures are counted."""
        sent, failed = self.io.send(command)
        self.counters.commands_sent += sent
        self.counters.command_errors += failed

    def heartbeat_due(self, now: float, state: SupervisorState) -> None:
        """A heartbeat with ``state`` when its period has passed."""
        if now - self.last_heartbeat >= self.heartbeat_period_s:
            self.last_heartbeat = now
            self.send(Heartbeat(state))

    def stale_stop(self, now: float) -> None:
        """The fast path of a stale or missing sensor: a quick stop before the model runs
        (repeated at most every ``stop_repeat_s``)."""
        if now - self.last_stop_sent >= self.stop_repeat_s:
            self.last_stop_sent = now
            self.send(QuickStop(StopReason.SENSOR_STALE))

    def step(self, now: float, changed: int, hold: bool) -> None:
        """This cycle's commands from the policy's states (``changed``: a transition
        happened; ``hold``: an operator hold is on)."""
        policy = self.policy
        reason = -1
        any_stop = any_compliance = any_fault = False
        for i, seg in enumerate(policy.segments):
            state = seg.state
            code = policy.transitions[i] if changed else 0
            if state == _STOP:
                any_stop = True
                if code == _T_STOP or code == _T_FAULT:
                    reason = stop_reason(seg.latched_faults)
            elif state == _COMPLIANCE:
                any_compliance = True
                if code == _T_COMPLIANCE or not self.compliance_sent[i]:
                    self._send_compliance(i)
            if state != _COMPLIANCE and self.compliance_sent[i]:
                self.compliance_sent[i] = False
                self.send(ComplianceMode(enable=False, segment=min(i + 1, 15)))
            if seg.active_faults or seg.latched_faults:
                any_fault = True
        repeat_due = now - self.last_stop_sent >= self.stop_repeat_s
        if hold:
            any_stop = True
            if reason < 0 and repeat_due:
                reason = int(StopReason.OPERATOR)
        if reason >= 0 or (any_stop and repeat_due):
            if reason < 0:
                reason = stop_reason(max((s.latched_faults for s in policy.segments), default=0))
            self.last_stop_sent = now
            self.send(QuickStop(reason))
        if any_stop:
            state_code = SupervisorState.FAULT if any_fault else SupervisorState.STOPPED
        elif any_compliance:
            state_code = SupervisorState.COMPLIANT
        else:
            state_code = SupervisorState.MONITORING
        self.heartbeat_due(now, state_code)

    def _send_compliance(self, i: int) -> None:
        """Admittance along the estimated force (robot base frame) at the contact disk."""
        c = self.config.compliance
        force = self._force_base(i)
        norm = float(np.linalg.norm(force))
        if not (math.isfinite(norm) and norm > 1e-9):
            # No usable direction: stopping is the safe reading of "comply".
            self.send(QuickStop(StopReason.FORCE_LIMIT))
            return
        direction = (float(force[0] / norm), float(force[1] / norm), float(force[2] / norm))
        self.compliance_sent[i] = True
        self.send(ComplianceMode(
            enable=True,
            virtual_mass_kg=c.virtual_mass_kg,
            damping_ns_per_m=c.damping_ns_per_m,
            stiffness_n_per_m=c.stiffness_n_per_m,
            direction=direction,
            segment=min(i + 1, 15),
            disk=min(max(self._disk(i), 0), 15),
        ))


