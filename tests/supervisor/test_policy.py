"""Event policy: debounce, hysteresis, latching, acknowledgement and fail-safe faults."""

from __future__ import annotations

import math
import tracemalloc
from typing import Any, cast

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crguard.supervisor.events import EventKind, Fault, SegmentState
from crguard.supervisor.policy import (
    AckResult,
    Policy,
    PolicyError,
    RatioLevel,
    SegmentPolicy,
    Transition,
)
from crguard.supervisor.settings import PolicySettings, Reaction, Thresholds

LOW, HIGH = 5.0, 15.0
K, M, HYST = 3, 5, 0.8


def seg(reaction: Reaction = "stop") -> SegmentPolicy:
    return SegmentPolicy(
        "distal",
        Thresholds(low=LOW, high=HIGH),
        reaction=reaction,
        debounce_cycles=K,
        release_cycles=M,
        hysteresis_factor=HYST,
    )


def run(p: SegmentPolicy, level: float, n: int, faults: int = 0, age: float = 0.0) -> list[int]:
    return [p.step(level, faults, age) for _ in range(n)]


def test_contact_needs_k_consecutive_cycles() -> None:
    p = seg()
    assert run(p, 6.0, K - 1) == [0] * (K - 1)
    p.step(0.0)  # a gap resets the debounce
    assert run(p, 6.0, K - 1) == [0] * (K - 1)
    assert p.step(6.0) == Transition.CONTACT_ONSET
    assert p.state == SegmentState.CONTACT and p.contact


def test_release_uses_hysteresis_and_m_cycles() -> None:
    p = seg()
    run(p, 6.0, K)
    # Below low but above low·hysteresis (4.0): still in contact, however long.
    assert run(p, 4.5, 50) == [0] * 50
    assert p.state == SegmentState.CONTACT
    assert run(p, 3.9, M - 1) == [0] * (M - 1)
    assert p.step(3.9) == Transition.CONTACT_RELEASED
    assert p.state == SegmentState.RUN and not p.contact


def test_high_latches_stop_until_ack_and_ack_needs_clear_condition() -> None:
    p = seg()
    codes = run(p, 20.0, K)
    assert codes[-1] == Transition.STOP and p.state == SegmentState.STOP
    latch = p.latch_id
    assert latch > 0
    # The force goes away: still latched (no auto-release).
    run(p, 0.0, 2)
    assert p.state == SegmentState.STOP
    assert p.acknowledge(latch) is AckResult.CONDITION_ACTIVE  # contact not released yet
    assert p.state == SegmentState.STOP
    run(p, 0.0, M)
    assert p.acknowledge(latch + 1) is AckResult.SUPERSEDED
    assert p.acknowledge(latch) is AckResult.RELEASED
    assert p.state == SegmentState.RUN
    assert p.acknowledge(latch) is AckResult.NOT_LATCHED


def test_refused_ack_does_not_arm_a_later_release() -> None:
    p = seg()
    run(p, 20.0, K)
    assert p.acknowledge(p.latch_id) is AckResult.CONDITION_ACTIVE
    run(p, 0.0, 3 * M)
    assert p.state == SegmentState.STOP  # still needs a fresh ack
    assert "condition clear" in p.refusal_reason()


def test_compliance_reaction_and_fault_upgrades_it_to_stop() -> None:
    p = seg("compliance")
    assert run(p, 20.0, K)[-1] == Transition.COMPLIANCE
    assert p.state == SegmentState.COMPLIANCE
    first = p.latch_id
    assert p.step(20.0, Fault.ESTIMATOR_EXCEPTION) == Transition.STOP
    assert p.state == SegmentState.STOP and p.latch_id > first
    assert p.latched_faults == Fault.ESTIMATOR_EXCEPTION


@pytest.mark.parametrize(
    ("faults", "age", "level", "expected"),
    [
        (0, 0.0051, 0.0, Fault.SENSOR_STALE),
        (0, math.inf, 0.0, Fault.SENSOR_MISSING),
        (0, math.nan, 0.0, Fault.SENSOR_MISSING),
        (0, 0.0, math.nan, Fault.NON_FINITE_STATE),
        (0, 0.0, math.inf, Fault.NON_FINITE_STATE),
        (Fault.NON_FINITE_STATE, 0.0, 0.0, Fault.NON_FINITE_STATE),
        (Fault.ESTIMATOR_EXCEPTION, 0.0, 0.0, Fault.ESTIMATOR_EXCEPTION),
        (Fault.TENDON_SLACK, 0.0, 0.0, Fault.TENDON_SLACK),
    ],
)
def test_each_fault_stops_at_once_with_its_code(
    faults: int, age: float, level: float, expected: Fault
) -> None:
    p = seg()
    assert p.step(level, faults, age) == Transition.STOP  # no debounce for faults
    assert p.state == SegmentState.STOP
    assert p.latched_faults == expected


def test_sensor_age_at_the_limit_is_not_stale() -> None:
    p = seg()
    assert p.step(0.0, 0, 0.005) == Transition.NONE
    assert p.state == SegmentState.RUN


def test_new_fault_while_latched_is_reported_once() -> None:
    p = seg()
    p.step(0.0, Fault.SENSOR_STALE)
    assert p.step(0.0, Fault.SENSOR_STALE) == Transition.NONE
    assert p.step(0.0, Fault.SENSOR_STALE | Fault.TENDON_SLACK) == Transition.FAULT
    assert p.latched_faults == Fault.SENSOR_STALE | Fault.TENDON_SLACK


def test_fault_must_be_gone_for_m_cycles_before_ack() -> None:
    p = seg()
    p.step(0.0, Fault.TENDON_SLACK)
    run(p, 0.0, M - 1)
    assert p.acknowledge(p.latch_id) is AckResult.CONDITION_ACTIVE
    assert "fault" in p.refusal_reason()
    p.step(0.0)
    assert p.acknowledge(p.latch_id) is AckResult.RELEASED


def test_policy_overrun_streak_faults_every_segment() -> None:
    pol = Policy(PolicySettings(overrun_streak=3), ("proximal", "distal"))
    assert pol.step([0.0, 0.0], overrun=True) == 0
    assert pol.step([0.0, 0.0], overrun=True) == 0
    pol.step([0.0, 0.0], overrun=False)  # the streak is broken
    for _ in range(2):
        assert pol.step([0.0, 0.0], overrun=True) == 0
    assert pol.step([0.0, 0.0], overrun=True) == 2
    events = pol.events(0.1)
    assert [e.kind for e in events] == [EventKind.STOP, EventKind.STOP]
    assert all(e.faults == Fault.OVERRUN_STREAK for e in events)
    assert all(e.data["faults"] == ["OVERRUN_STREAK"] for e in events)


def test_policy_events_carry_context_and_latch_ids() -> None:
    pol = Policy(
        PolicySettings(default_thresholds=Thresholds(low=LOW, high=HIGH), debounce_cycles=1),
        ("proximal", "distal"),
    )
    assert pol.step([0.0, 20.0]) == 1
    # over both thresholds in one cycle: the contact's onset is reported with its STOP
    onset, ev = pol.events(1.0, [{}, {"disk": 4}])
    assert onset.kind is EventKind.CONTACT_ONSET and onset.segment == "distal"
    assert onset.data["disk"] == 4 and onset.latch_id == 0 and onset.t == 1.0
    assert ev.kind is EventKind.STOP and ev.segment == "distal" and ev.t == 1.0
    assert ev.data["disk"] == 4 and ev.data["level"] == 20.0 and ev.data["high"] == HIGH
    assert ev.latch_id == pol.latched()["distal"]
    result, message = pol.acknowledge("distal", ev.latch_id)
    assert result is AckResult.CONDITION_ACTIVE and "contact still detected" in message


def test_policy_validation() -> None:
    with pytest.raises(PolicyError):
        Policy(PolicySettings(), ())
    with pytest.raises(PolicyError):
        Policy(PolicySettings(), ("a", "a"))
    with pytest.raises(PolicyError, match="unknown segments"):
        Policy(PolicySettings(thresholds={"elbow": Thresholds(low=1, high=2)}), ("a",))
    pol = Policy(PolicySettings(), ("a",))
    with pytest.raises(PolicyError):
        pol.step([0.0, 0.0])
    with pytest.raises(KeyError, match="unknown segment"):
        pol.acknowledge("b", 1)
    with pytest.raises(PolicyError):
        pol.set_reaction(cast(Any, "explode"))


def test_set_thresholds_and_reaction() -> None:
    pol = Policy(PolicySettings(debounce_cycles=1), ("a", "b"))
    pol.set_thresholds({"b": Thresholds(low=1.0, high=2.0)})
    assert pol.thresholds()["b"] == Thresholds(low=1.0, high=2.0)
    pol.set_reaction("compliance")
    pol.step([0.0, 3.0])
    assert pol.segments[1].state == SegmentState.COMPLIANCE


def test_step_allocates_nothing_that_stays() -> None:
    pol = Policy(PolicySettings(), ("proximal", "distal"))
    levels = [1.0, 2.0]
    faults = [0, 0]
    for _ in range(1000):
        pol.step(levels, faults, 0.001)
    tracemalloc.start()
    try:
        snap0 = tracemalloc.take_snapshot()
        for _ in range(20_000):
            pol.step(levels, faults, 0.001)
        snap1 = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    grown = sum(
        s.size_diff
        for s in snap1.compare_to(snap0, "filename")
        if s.size_diff > 0 and "policy.py" in str(s.traceback)
    )
    assert grown < 1024, f"policy step retained {grown} bytes over 20000 cycles"


# -- properties -------------------------------------------------------------------------------

levels = st.one_of(
    st.floats(min_value=0.0, max_value=30.0),
    st.sampled_from([math.nan, math.inf, 0.0, LOW, HIGH, LOW * HYST]),
)
fault_bits = st.sampled_from(
    [0, 0, 0, 0, int(Fault.SENSOR_STALE), int(Fault.TENDON_SLACK), int(Fault.ESTIMATOR_EXCEPTION)]
)
actions = st.lists(
    st.tuples(levels, fault_bits, st.booleans(), st.booleans()), min_size=1, max_size=200
)


@settings(max_examples=300, deadline=None)
@given(actions, st.sampled_from(["stop", "compliance"]))
def test_latched_states_leave_only_by_ack_and_faults_always_stop(
    steps: list[tuple[float, int, bool, bool]], reaction: Reaction
) -> None:
    p = seg(reaction)
    for level, faults, try_ack, stale in steps:
        before = p.state
        code = p.step(level, faults, 0.01 if stale else 0.0)
        if faults or stale or not math.isfinite(level):
            assert p.state == SegmentState.STOP, "a fault must always yield STOP"
        if SegmentState(before).latched:
            assert SegmentState(p.state).latched, "left a latched state without an ack"
            assert code in (Transition.NONE, Transition.STOP, Transition.FAULT)
        if p.state == SegmentState.CONTACT:
            assert p.contact
        if try_ack:
            was = p.state
            clear = p.condition_clear
            result = p.acknowledge(p.latch_id)
            if result is AckResult.RELEASED:
                assert SegmentState(was).latched and clear
                assert p.state == SegmentState.RUN
            else:
                assert p.state == was


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(min_value=0.0, max_value=LOW * HYST * 0.999), min_size=1, max_size=100))
def test_levels_below_release_never_detect(values: list[float]) -> None:
    p = seg()
    for v in values:
        assert p.step(v) == Transition.NONE
    assert p.state == SegmentState.RUN


def test_ratio_level() -> None:
    import numpy as np

    ratio = RatioLevel(3)
    th = np.array([1.0, 2.0, 4.0])
    assert ratio(np.array([1.0, -4.0, 2.0]), th) == 2.0
    assert math.isnan(ratio(np.array([1.0, math.nan, 2.0]), th))
    assert math.isnan(ratio(np.zeros(3), np.array([0.0, 1.0, 1.0])))
    assert math.isnan(ratio(np.zeros(3), np.array([math.inf, 1.0, 1.0])))
    with pytest.raises(PolicyError):
        RatioLevel(0)
