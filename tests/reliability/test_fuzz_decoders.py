"""Every decoder under hypothesis-generated and mutated input (CI sizes): nothing but the
documented refusal escapes, bad inputs are reached and refused or counted by the drivers."""

from __future__ import annotations

from pathlib import Path

import pytest

from crguard.configs import ConfigError
from crguard.drivers.sim.scenario import ScenarioError, load_scenario
from crguard.supervisor.config import check_overrides, load_robot_file, load_service_config
from crguard.supervisor.reliability.fuzz import FuzzTarget, decoder_targets, fuzz

#: hypothesis examples per target: the wire decoders cost ~1 ms an input, the file loaders
#: 10-25 ms (they validate a whole robot)
EXAMPLES = {"udp_string_packet": 1500, "udp_command_packet": 1500, "can_frames": 1500,
            "can_drivers": 500, "udp_driver": 500, "service_config": 150, "robot_config": 150,
            "service_overrides": 150, "scenario": 200, "replay_csv": 400}
DRIVERS = ("can_drivers", "udp_driver")


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_decoder_refuses_bad_input_with_its_documented_error_only(name: str) -> None:
    with decoder_targets() as targets:
        target: FuzzTarget = next(t for t in targets if t.name == name)
        tally = fuzz(target, EXAMPLES[name], derandomize=True)
    assert tally.uncaught == 0 and tally.miscounted == 0, tally.examples
    assert tally.inputs >= EXAMPLES[name] // 2
    if name in DRIVERS:  # drivers raise nothing; they count what they drop
        c = tally.driver_counters
        assert c["malformed"] > 0 and c["accepted"] > 0
        assert c["received"] == c["accepted"] + c["dropped"]
        assert c["dropped"] == c["malformed"] + c["late"]
    else:  # the inputs reach both outcomes: refused, and valid ones decoded
        assert tally.refused > 0 and tally.accepted > 0


@pytest.mark.parametrize("text", ["x: 2020-13-01\n", "[" * 5000 + "\n"])
def test_yaml_text_that_yaml_cannot_build_is_a_config_error(tmp_path: Path, text: str) -> None:
    """An impossible date (PyYAML raises ValueError) or nesting deeper than the stack
    (RecursionError) is a refusal of the loader, not a traceback."""
    path = tmp_path / "f.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_service_config(path)
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_robot_file(path)
    with pytest.raises(ScenarioError, match="not valid YAML"):
        load_scenario(path)
    with pytest.raises(ConfigError, match="not valid YAML"):
        check_overrides(["loop.rate_hz=2020-13-01"])


def test_unreadable_scenario_is_a_scenario_error(tmp_path: Path) -> None:
    path = tmp_path / "s.yaml"
    path.write_bytes(b"scenario:\n  name: \xff\xfe\n")
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match="is a directory; give a YAML file"):
        load_scenario(tmp_path)
