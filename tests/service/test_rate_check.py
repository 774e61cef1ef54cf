"""The start-up rate check: the build times the numeric cycle and refuses a rate it cannot hold.

After warm-up the service times a few cycles of its estimators and contact stage at the
straight pose (`Service.build_cycle_s`, their median) and refuses a `loop.rate_hz` whose period
leaves that cycle less than `loop.max_cycle_share` of it, with one line naming the cost and the
highest rate that fits. The refused case runs the eager coupled chain (~20 ms a cycle on a
2-core x86 machine) at 1 kHz: 40 times over its 0.5 ms share, on any machine of this class.
"""

from __future__ import annotations

import math
import re
from typing import Any

import pytest

from crguard.configs.realtime import SchedulingError, check_thread_scheduling
from crguard.supervisor import cli
from crguard.supervisor.cli_parser import build_parser
from crguard.supervisor.cli_service import SIM_FIFO_PRIORITY, _sim_realtime
from crguard.supervisor.config_sections import LoopSettings
from crguard.supervisor.errors import RateError
from crguard.supervisor.rate_check import RATE_CHECK_CYCLES

EAGER_1KHZ = ("loop.rate_hz=1000", "estimators.gmo.compile=false")


def test_a_rate_the_machine_cannot_hold_is_refused_with_one_line(rig_factory: Any) -> None:
    with pytest.raises(RateError) as caught:
        rig_factory(*EAGER_1KHZ)
    exc = caught.value
    message = str(exc)
    assert "\n" not in message
    match = re.fullmatch(
        r"loop\.rate_hz=1000 cannot be held here: the numeric cycle \(estimators and contact "
        r"stage\) takes ([0-9.]+) ms \(median of (\d+) cycles at build\), more than 50% of the "
        r"1 ms period \(loop\.max_cycle_share\); the highest rate that fits is (\d+) Hz: set "
        r"loop\.rate_hz at or below it, or make the cycle cheaper "
        r"\(estimators\.<name>\.compile=true\)", message)
    assert match, message
    cost_ms, cycles, highest = float(match[1]), int(match[2]), int(match[3])
    assert cycles == RATE_CHECK_CYCLES
    assert cost_ms == pytest.approx(exc.cycle_s * 1e3, abs=0.01)
    assert cost_ms > 0.5  # over its share of the 1 ms period
    assert highest == round(0.5 / exc.cycle_s) and highest < 1000
    # the same model at a rate with room to spare builds (a gain the slow rate allows)
    fits = rig_factory("estimators.gmo.compile=false", "estimators.gmo.gain_per_s=1",
                       f"loop.rate_hz={max(1, math.floor(exc.highest_rate_hz / 4))}")
    assert 0 < fits.service.build_cycle_s <= 0.5 * fits.service.period


def test_the_check_passes_the_rig_and_can_be_switched_off(rig_factory: Any) -> None:
    rig = rig_factory()
    cost, period = rig.service.build_cycle_s, rig.service.period
    assert 0 < cost <= 0.5 * period
    print(f"rig numeric cycle at build: {cost * 1e3:.2f} ms of a {period * 1e3:g} ms period")
    # None: no check (a benchmark that overruns on purpose); the cycle is still timed
    unchecked = rig_factory(*EAGER_1KHZ, "loop.max_cycle_share=null")
    assert unchecked.service.build_cycle_s > 0.5e-3


def test_sim_refuses_a_rate_it_cannot_hold_in_one_line(capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    """`crguard sim` steps down to the highest standard rate that fits, none below 200 Hz:
    the eager chain fits none of them, so the run is refused (exit 2) before it starts."""
    code = cli.main(["sim", "--set", "estimators.gmo.compile=false", "--set", "api.port=0",
                     "--no-recording", "--duration", "0.5"])
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "crguard sim: cannot start: loop.rate_hz=200 cannot be held here"), err
    assert "running at" not in out


def test_sim_steps_down_to_a_standard_rate_never_below_200_hz() -> None:
    assert cli.sim_fallback_rate(1000.0, 926.0) == 500.0
    assert cli.sim_fallback_rate(1000.0, 260.0) == 250.0
    assert cli.sim_fallback_rate(500.0, 499.9) == 250.0
    assert cli.sim_fallback_rate(250.0, 240.0) == 200.0
    assert cli.sim_fallback_rate(200.0, 190.0) is None  # the modes need ≥ 200 Hz: refused
    assert cli.sim_fallback_rate(1000.0, 150.0) is None


def test_sim_runs_its_loop_under_sched_fifo_where_the_process_may() -> None:
    """`crguard sim` asks for SCHED_FIFO where this process may (checked on this machine,
    either way), and keeps a configured priority, `--no-realtime` or an explicit
    `--set loop.realtime_priority=…`; the line it prints says which and why."""
    try:
        check_thread_scheduling(SIM_FIFO_PRIORITY)
        permitted = True
    except SchedulingError:
        permitted = False
    parse = build_parser().parse_args
    override, note = _sim_realtime(parse(["sim"]), LoopSettings())
    if permitted:
        assert override == f"loop.realtime_priority={SIM_FIFO_PRIORITY}"
        assert f"SCHED_FIFO at priority {SIM_FIFO_PRIORITY}" in note and "--no-realtime" in note
    else:
        assert override is None and "not permitted here" in note, note
    for argv in (["sim", "--no-realtime"], ["sim", "--set", "loop.realtime_priority=null"]):
        override, note = _sim_realtime(parse(argv), LoopSettings())
        assert override is None and "normal scheduler (as asked)" in note, argv
    override, note = _sim_realtime(parse(["sim"]), LoopSettings(realtime_priority=30))
    assert override is None and "priority 30 (loop.realtime_priority)" in note
