"""The commands a new user runs first, with bad input, through the real CLI in a subprocess
(issue 18): each refusal is one line on stderr, no traceback, and a non-zero exit code."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from crguard.configs import CONFIG_DIR, shipped

REPO = Path(__file__).resolve().parents[2]


def crguard(*argv: str, cwd: Path, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "crguard.supervisor", *argv], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def one_line_refusal(r: subprocess.CompletedProcess[str], *words: str) -> str:
    assert r.returncode != 0, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def test_shipped_configs_are_found_from_anywhere(tmp_path: Path) -> None:
    assert CONFIG_DIR == REPO / "configs"  # the editable install; a wheel ships them inside
    assert shipped("robots", "reference.yaml").is_file()
    from crguard.estimators.offline import studies

    assert studies.DEFAULT_ROBOT.is_absolute() and studies.DEFAULT_ROBOT.is_file()
    r = crguard("config", "check", str(shipped("service", "sim.yaml")), cwd=tmp_path)
    assert r.returncode == 0, r.stderr


def test_setup_ships_the_configs_as_package_data() -> None:
    text = (REPO / "setup.py").read_text()
    assert '"crguard.configs"' in text and "package_data" in text


# -- config check / schema --------------------------------------------------------------------


def test_config_check_on_a_directory_is_one_line(tmp_path: Path) -> None:
    one_line_refusal(crguard("config", "check", str(tmp_path), cwd=tmp_path), "is a directory")


def test_config_check_with_a_broken_set_value_is_one_line(tmp_path: Path) -> None:
    for target in (shipped("service", "sim.yaml"), shipped("robots", "reference.yaml")):
        r = crguard("config", "check", str(target), "--set", "k=[1", cwd=tmp_path)
        one_line_refusal(r, "--set 'k=[1'", "not valid YAML")


def test_config_check_validates_scenarios(tmp_path: Path) -> None:
    r = crguard("config", "check", str(shipped("scenarios", "default.yaml")), cwd=tmp_path)
    assert r.returncode == 0 and "valid scenario 'default'" in r.stdout, r.stderr
    bad = tmp_path / "bad.yaml"
    data = yaml.safe_load(shipped("scenarios", "default.yaml").read_text())
    data["scenario"]["duration_s"] = -3
    bad.write_text(yaml.safe_dump(data))
    r = crguard("config", "check", str(bad), "--kind", "scenario", cwd=tmp_path)
    assert r.returncode == 2 and "duration_s" in r.stderr and "Traceback" not in r.stderr


def test_robot_errors_show_the_value(tmp_path: Path) -> None:
    r = crguard("config", "check", str(shipped("robots", "reference.yaml")),
                "--set", "segments.distal.n_modes=abc", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "segments.distal.n_modes" in r.stderr and "(got 'abc')" in r.stderr, r.stderr


@pytest.mark.parametrize(("kind", "file", "key"), [
    ("robot", ("robots", "reference.yaml"), "robot"),
    ("scenario", ("scenarios", "default.yaml"), "scenario"),
])
def test_schema_describes_the_file_as_shipped(tmp_path: Path, kind: str,
                                              file: tuple[str, ...], key: str) -> None:
    r = crguard("config", "schema", "--kind", kind, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    schema = json.loads(r.stdout)
    shipped_file = yaml.safe_load(shipped(*file).read_text())
    assert set(shipped_file) == set(schema["properties"]) == {key}
    assert schema["required"] == [key]
    inner = schema["$defs"][schema["properties"][key]["$ref"].split("/")[-1]]
    assert set(shipped_file[key]) <= set(inner["properties"]), set(shipped_file[key])


# -- sim ----------------------------------------------------------------------------------------


def test_sim_with_a_missing_or_bad_scenario_is_one_line(tmp_path: Path) -> None:
    r = crguard("sim", "--scenario", str(tmp_path / "nope.yaml"), "--port", "0", cwd=tmp_path)
    one_line_refusal(r, "nope.yaml", "does not exist")
    bad = tmp_path / "bad.yaml"
    bad.write_text("scenario: [1, 2\n")
    one_line_refusal(crguard("sim", "--scenario", str(bad), "--port", "0", cwd=tmp_path),
                     "not valid YAML")


def test_sim_on_a_busy_port_says_so_before_building(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        started = time.monotonic()
        r = crguard("sim", "--port", str(port), cwd=tmp_path)
        elapsed = time.monotonic() - started
    one_line_refusal(r, f"127.0.0.1:{port}", "--port")
    assert "building" not in r.stdout and elapsed < 30.0, (elapsed, r.stdout)
    assert not list(tmp_path.rglob("*.sqlite3")), "a refused start wrote an event log"


def test_ctrl_c_during_start_up_is_one_line_and_130(tmp_path: Path) -> None:
    """SIGINT to the whole process group, as a terminal's Ctrl-C, while the service builds."""
    for delay_s in (1.5, 4.0):
        proc = subprocess.Popen(
            [sys.executable, "-m", "crguard.supervisor", "sim", "--port", "0",
             "--no-recording", "--set", f"eventlog.path={tmp_path / 'events.sqlite3'}"],
            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            start_new_session=True)
        time.sleep(delay_s)
        os.killpg(proc.pid, signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
        assert proc.returncode == 130, (delay_s, out, err)
        assert "Traceback" not in err and err.strip().splitlines() == ["crguard sim: interrupted"]


def test_interrupt_inside_a_string_exec_still_exits_130(tmp_path: Path) -> None:
    """A Ctrl-C that lands while a dataclass or namedtuple is being built (code run by a string
    exec) makes CPython re-kill a `python -m` process with SIGINT at exit unless the flag is
    cleared; the command's documented status stays 130."""
    (tmp_path / "interrupt_in_exec.py").write_text(
        "import runpy\n"
        "import crguard.supervisor.cli as cli\n"
        "def interrupted_in_exec():\n"
        "    exec('raise KeyboardInterrupt', {})\n"
        "cli.main = interrupted_in_exec\n"
        "runpy.run_module('crguard.supervisor', run_name='__main__')\n")
    env = {**os.environ, "CRGUARD_MALLOC_TUNABLES": "off"}
    r = subprocess.run([sys.executable, "-m", "interrupt_in_exec"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 130, (r.returncode, r.stderr)
    assert r.stderr.strip().splitlines() == ["crguard: interrupted"], r.stderr


# -- help ---------------------------------------------------------------------------------------


def test_help_lists_every_study(tmp_path: Path) -> None:
    from crguard.estimators.offline.studies import OWN_STUDIES, STUDY_COMMANDS

    top = crguard("--help", cwd=tmp_path)
    assert top.returncode == 0 and "multisegment" in top.stdout
    study = crguard("study", "--help", cwd=tmp_path)
    assert study.returncode == 0
    for name in (*OWN_STUDIES, *STUDY_COMMANDS):
        assert name in study.stdout, name


# -- replay -------------------------------------------------------------------------------------

HEADER = "t," + ",".join(f"distal.q{i}" for i in range(6)) + ",distal.tau0,distal.tau1"


def _row(t: float, q0: str = "0.1") -> str:
    return ",".join([f"{t:.3f}", q0, "0.2", "0", "0", "0", "0", "0", "0"])


@pytest.mark.parametrize(("body", "words"), [
    ("", ["empty"]),
    (HEADER + "\n", ["no data rows"]),
    ("t,distal.q0\n0,1\n", ["<segment>.tau0"]),
    (HEADER + "\n" + _row(0.0) + "\n" + _row(0.001) + ",7\n", ["row 3", "10 fields"]),
    (HEADER + "\n" + _row(0.0) + "\n" + _row(0.001, "abc") + "\n",
     ["row 3", "column distal.q0", "'abc'"]),
    (HEADER + "\n" + _row(0.002) + "\n" + _row(0.001) + "\n", ["row 3", "column t", "back"]),
    (HEADER + "\n" + _row(0.001) + "\n" + _row(0.001) + "\n", ["row 3", "column t", "repeats"]),
    (HEADER + "\n" + _row(0.0) + "\n" + "nan" + _row(0.001)[5:] + "\n",
     ["row 3", "column t", "not finite"]),
])
def test_replay_bad_input_is_one_line(tmp_path: Path, body: str, words: list[str]) -> None:
    data = tmp_path / "log.csv"
    data.write_text(body)
    r = crguard("replay", str(data), "--out", str(tmp_path / "out.csv"), "--estimators", "gmo",
                cwd=tmp_path)
    assert r.returncode == 2
    one_line_refusal(r, str(data), *words)


def test_replay_survives_a_nan_sample_and_says_so(tmp_path: Path) -> None:
    data = tmp_path / "log.csv"
    rows = [_row(k * 0.001) for k in range(6)]
    rows[3] = _row(0.003, "nan")
    data.write_text(HEADER + "\n" + "\n".join(rows) + "\n")
    r = crguard("replay", str(data), "--out", str(tmp_path / "out.csv"), "--estimators", "gmo",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "wrote 6 rows" in r.stdout
    assert "1 input rows held a NaN or infinite sample (rows 5)" in r.stdout
