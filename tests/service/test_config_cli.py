"""The service config (validation, overrides, refusals that name the field) and the CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from crguard.segments.config import ConfigError
from crguard.supervisor import cli
from crguard.supervisor.config import config_kind, load_service_config

REPO = Path(__file__).resolve().parents[2]
SIM = REPO / "configs" / "service" / "sim.yaml"
ROBOT_SERVICE = REPO / "configs" / "service" / "robot.yaml"
ROBOT = REPO / "configs" / "robots" / "reference.yaml"


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_shipped_configs_are_valid() -> None:
    for path in (SIM, ROBOT_SERVICE):
        loaded = load_service_config(path)
        assert loaded.service.segment_names == ("proximal", "distal")
        assert loaded.robot.name == "reference-two-segment"
        assert loaded.service.robot_file.is_absolute()
    sim = load_service_config(SIM).service
    # The estimators run at the loop's period.
    assert sim.estimators.gmo.dt_s == pytest.approx(1.0 / sim.loop.rate_hz)
    assert sim.estimators.state_estimator is not None
    assert sim.estimators.state_estimator.dt_s == pytest.approx(sim.loop.period_s)
    hw = load_service_config(ROBOT_SERVICE).service
    assert hw.loop.rate_hz == 1000.0 and hw.policy.stale_limit_s == 0.005
    assert config_kind(SIM) == "service" and config_kind(ROBOT) == "robot"


def test_overrides_apply_and_are_validated() -> None:
    loaded = load_service_config(SIM, ["loop.rate_hz=100", "policy.reaction=compliance",
                                       "robot.segments.distal.damping=0.01"])
    assert loaded.service.loop.rate_hz == 100.0
    assert loaded.service.estimators.gmo.dt_s == pytest.approx(0.01)
    assert loaded.service.policy.reaction == "compliance"
    assert loaded.robot.segments["distal"].damping == 0.01


def test_model_resolution_reaches_the_service_model_only() -> None:
    """``model.n_nodes`` sets the service's model (every segment), with the robot file's other
    values and overrides; the robot as written, which the simulated robot integrates, keeps
    its own intervals. Unset, the service models the robot file as written."""
    loaded = load_service_config(SIM, ["model.n_nodes=10", "robot.segments.distal.damping=0.01"])
    written = {n: s.n_nodes for n, s in loaded.robot.segments.items()}
    assert written == {"proximal": 24, "distal": 24}
    modelled = loaded.service_robot.segments
    assert {n: s.n_nodes for n, s in modelled.items()} == {"proximal": 10, "distal": 10}
    assert modelled["distal"].damping == 0.01
    plain = load_service_config(SIM, ["model.n_nodes=null"])
    assert plain.service_robot is plain.robot


@pytest.mark.parametrize(
    ("override", "names"),
    [
        ("loop.rate_hz=-1", ["loop.rate_hz", "greater than 0"]),
        ("loop.rate_hz_typo=5", ["loop.rate_hz_typo", "unknown key", "config schema"]),
        ("estimators.gmo.gain_per_s=200", ["estimators.gmo", "gain_per_s", "K_o·dt"]),
        ("segments.distal.capstan_axes=[0, 3]", ["segments.distal.capstan_axes", "axis 0"]),
        ("segments.distal.capstan_axes=[2, 9]", ["axis 9", "sensors.motors.axes"]),
        (("estimators.gmo.velocity={source: kalman}", "estimators.state_estimator=null"),
         ["velocity.source", "state_estimator"]),
        ("estimators.gmo.residual_filter.time_constant_s=0.03",
         ["estimators.gmo", "residual_filter", "time_constant_s", "delay"]),
        ("commands.udp=null", ["commands", "no output"]),
        ("api.host=0.0.0.0", ["api.host", "loopback"]),
        ("model.n_nodes=2", ["model.n_nodes", "greater than or equal to 4"]),
        ("policy.thresholds={elbow: {low: 1, high: 2}}", ["policy.thresholds", "elbow"]),
        ("robot.segments.distal.length_m=0", ["segments.distal.length_m"]),
        ("robot_file=nowhere.yaml", ["robot_file", "does not exist"]),
        ("not-a-setting", ["expected dotted.key=value"]),
        ("segments.distal.estimator=gmoo", ["segments.distal.estimator", "gmoo", "gmo"]),
        ("loop.realtime_priority=99", ["loop.realtime_priority", "less than or equal to 98"]),
        ("loop.cpus=[]", ["loop.cpus", "at least 1"]),
        ("loop.cpus=[-1]", ["loop.cpus", "greater than or equal to 0"]),
    ],
)
def test_bad_values_are_refused_naming_the_field(override: str | tuple[str, ...],
                                                names: list[str]) -> None:
    overrides = [override] if isinstance(override, str) else list(override)
    with pytest.raises(ConfigError) as info:
        load_service_config(SIM, overrides)
    message = str(info.value)
    for name in names:
        assert name in message, message


def test_config_check_and_schema(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(capsys, "config", "check", str(SIM))
    assert code == 0 and "valid service configuration" in out
    code, out, _ = run_cli(capsys, "config", "check", str(ROBOT))
    assert code == 0 and "valid robot configuration" in out
    code, _, err = run_cli(capsys, "config", "check", str(SIM), "--set", "loop.rate_hz=0")
    assert code == 2 and "loop.rate_hz" in err
    code, out, _ = run_cli(capsys, "config", "schema")
    robot = json.loads(out)  # the robot file as shipped: everything under `robot:`
    assert code == 0 and set(robot["properties"]) == {"robot"}
    assert "segments" in robot["$defs"]["RobotConfig"]["properties"]
    code, out, _ = run_cli(capsys, "config", "schema", "--kind", "service")
    schema = json.loads(out)
    assert {"robot_file", "loop", "segments", "policy", "api"} <= set(schema["properties"])


def test_model_summary_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(capsys, "model", "--config", str(SIM), "--json")
    assert code == 0
    seg = json.loads(out)["segments"]["distal"]
    assert len(seg["natural_frequencies_hz"]) == 6 and min(seg["natural_frequencies_hz"]) > 0
    assert len(seg["static_tip_position_m"]) == 3
    assert seg["sensing_condition_number"] > 1.0
    code, out, _ = run_cli(capsys, "model", "--config", str(ROBOT))
    assert code == 0 and "natural frequencies" in out


def test_run_refuses_to_start_without_a_token(capsys: pytest.CaptureFixture[str],
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CRGUARD_TOKEN", raising=False)
    monkeypatch.delenv("CRGUARD_TOKEN_FILE", raising=False)
    code, _, err = run_cli(capsys, "run", "--config", str(SIM))
    assert code == 2
    assert "refusing to start" in err and "--dev" in err


def test_delegated_commands_reach_their_tools(capsys: pytest.CaptureFixture[str]) -> None:
    for command, expected in (("simrobot", "scenario"), ("replay", "replay")):
        with pytest.raises(SystemExit) as info:
            cli.main([command, "--help"])
        assert info.value.code == 0
        out, _ = capsys.readouterr()
        assert expected in out.lower()


def test_console_script_is_declared() -> None:
    import tomllib

    data: dict[str, Any] = tomllib.loads((REPO / "pyproject.toml").read_text())
    # `entry`: the malloc tunable (a re-exec, crguard.configs.process_env), then `main`
    assert data["project"]["scripts"]["crguard"] == "crguard.supervisor.cli:entry"
    from importlib.metadata import entry_points

    from crguard.supervisor import cli

    installed = [e for e in entry_points(group="console_scripts") if e.name == "crguard"]
    assert installed and installed[0].load() is cli.entry  # the editable install agrees


def test_run_build_only_builds_everything_and_exits(capsys: pytest.CaptureFixture[str],
                                                    tmp_path: Path) -> None:
    """`run --build-only` (the deploy step that fills the model cache before the robot needs
    the service) builds the whole service, closes it and exits 0 without running the loop."""
    log = tmp_path / "events.sqlite3"
    code, out, _ = run_cli(
        capsys, "run", "--config", str(SIM), "--dev", "--build-only",
        "--set", "segments.proximal.strings.bind_port=0",
        "--set", "segments.distal.strings.bind_port=0", "--set", "api.port=0",
        "--set", f"eventlog.path={log}", "--set", "recording.enabled=false")
    assert code == 0, out
    assert "built in" in out and "not started" in out
    from crguard.supervisor.eventlog import EventLog

    assert log.is_file()  # the build opened the event log ...
    with EventLog(log) as events:  # ... and nothing ran: not even the start note was written
        assert events.since(0, 100) == []


def test_child_process_sim_refuses_skin_ids_it_does_not_send() -> None:
    """The child-process simulated robot sends skin ids 0… on the tip segment's disks first;
    other ids would never arrive (a SENSOR_MISSING stop at start-up), so they are refused
    at build with the ids that work."""
    from crguard.supervisor.service import ServiceError
    from crguard.supervisor.simulation import SimulatedRun

    loaded = load_service_config(REPO / "configs" / "service" / "sim.yaml", [
        "sensors.skin={disks: [8, 9, 10, 11, 12, 13]}",
        "segments.distal.skin_disks=[8, 9, 10, 11, 12, 13]"])
    segments = loaded.service.segments
    counts = {n: len(loaded.robot.segments[n].disks) for n in segments}
    refused = r"segments.distal.skin_disks must be \[0, 1, 2, 3, 4, 5\]"
    with pytest.raises(ServiceError, match=refused):
        SimulatedRun._check_default_wiring(segments, list(segments), counts)
    ok = load_service_config(REPO / "configs" / "service" / "sim.yaml", [
        "sensors.skin={disks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]}",
        "segments.distal.skin_disks=[0, 1, 2, 3, 4, 5]",
        "segments.proximal.skin_disks=[6, 7, 8, 9, 10, 11]"])
    SimulatedRun._check_default_wiring(ok.service.segments, list(ok.service.segments), counts)
