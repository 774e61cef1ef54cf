"""Fuzz inputs and targets of crguard's file formats: service and robot files, `--set`
overrides and scenario files (parsed YAML trees after structural edits, bytes after byte edits,
random text), each through the loader the CLI uses, and replay CSVs through `load_columns`."""

from __future__ import annotations

import copy
import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from hypothesis import strategies as st

from crguard.configs import shipped
from crguard.drivers.sim.scenario import ScenarioError, load_scenario
from crguard.estimators.offline.replay import ReplayInputError, load_columns
from crguard.segments.config import ConfigError
from crguard.supervisor.config import load_robot_file, load_service_config, overlay_settings

from .fuzz_runner import FuzzTarget
from .fuzz_wire import mutated_bytes


# -- YAML files -----------------------------------------------------------------------------
def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every node's path (dict keys and list indices) in a parsed YAML tree, root first."""
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


yaml_values: st.SearchStrategy[Any] = st.recursive(
    st.none() | st.booleans() | st.integers() | st.integers(-10, 10)
    | st.sampled_from((10**400, -(10**400), 2**63, 0, -1)) | st.floats()
    | st.text(max_size=12) | st.sampled_from(("", "nan", "inf", "-1e999", "1e999", "0x10")),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=3),
    max_leaves=6)
"""Any value a YAML file can hold, with the boundary cases of numbers and strings."""


@st.composite
def mutated_tree(draw: st.DrawFn, tree: Any, max_edits: int = 3) -> Any:
    """A parsed YAML tree after 1…`max_edits` structural edits: a node replaced by any value,
    a key or item removed, an unknown key added, a list emptied or an item repeated."""
    tree = copy.deepcopy(tree)
    for _ in range(draw(st.integers(1, max_edits))):
        path = draw(st.sampled_from(_paths(tree)))
        if not path:
            continue
        parent = tree
        for part in path[:-1]:
            parent = parent[part]
        leaf = path[-1]
        op = draw(st.sampled_from(("replace", "replace", "replace", "delete", "add", "dup",
                                   "empty")))
        if op == "replace":
            parent[leaf] = draw(yaml_values)
        elif op == "delete":
            del parent[leaf]
        elif op == "add" and isinstance(parent[leaf], dict):
            parent[leaf][draw(st.text(min_size=1, max_size=8))] = draw(yaml_values)
        elif op == "dup" and isinstance(parent[leaf], list) and parent[leaf]:
            parent[leaf].append(copy.deepcopy(parent[leaf][0]))
        elif op == "empty" and isinstance(parent[leaf], list | dict):
            parent[leaf] = type(parent[leaf])()
    return tree


def yaml_file_inputs(seed_text: str) -> st.SearchStrategy[bytes]:
    """File contents: the seed's tree after structural edits (dumped as YAML), the seed's
    bytes after byte edits (also invalid UTF-8), or random text."""
    tree = yaml.safe_load(seed_text)
    structural = mutated_tree(tree).map(
        lambda t: yaml.safe_dump(t, allow_unicode=True, sort_keys=False).encode())
    return st.one_of(structural, structural, mutated_bytes(seed_text.encode(), 6),
                     st.text(max_size=200).map(str.encode))


class _Scratch:
    """A temporary folder where each input is written as a file before it is loaded."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def write(self, name: str, data: bytes) -> Path:
        path = self.root / name
        path.write_bytes(data)
        return path


def _service_seed(name: str) -> str:
    """A shipped service file with its robot file's path made absolute (inputs are loaded
    from a temporary folder)."""
    text = shipped("service", name).read_text()
    robot = shipped("robots", "reference.yaml")
    return "\n".join(f"robot_file: {robot}" if line.startswith("robot_file:") else line
                     for line in text.splitlines())


def config_targets(scratch: _Scratch) -> list[FuzzTarget]:
    """Service files, robot files, `--set` overrides and scenario files, each through the
    loader the CLI uses."""
    service_seeds = st.sampled_from(("sim.yaml", "robot.yaml")).map(_service_seed)
    robot_seed = shipped("robots", "reference.yaml").read_text()
    scenarios = sorted(p.name for p in shipped("scenarios").glob("*.yaml"))
    scenario_seeds = st.sampled_from(scenarios).map(
        lambda n: shipped("scenarios", n).read_text())

    def service(data: bytes) -> None:
        load_service_config(scratch.write("service.yaml", data))

    def robot(data: bytes) -> None:
        load_robot_file(scratch.write("robot.yaml", data))

    def scenario(data: bytes) -> None:
        load_scenario(scratch.write("scenario.yaml", data))

    sim = shipped("service", "sim.yaml")
    sim_tree = yaml.safe_load(sim.read_text())
    keys = sorted({".".join(map(str, p)) for p in _paths(sim_tree) if p})
    robot_keys = sorted("robot." + ".".join(map(str, p))
                        for p in _paths(yaml.safe_load(robot_seed).get("robot", {})) if p)
    key = st.sampled_from(keys + robot_keys) | st.text(max_size=20)
    value = yaml_values.map(lambda v: yaml.safe_dump(v, default_flow_style=True).strip()
                            .removesuffix("\n...")) | st.text(max_size=20)
    # the seed's own settings (each valid as it stands) beside the mutated ones, so that
    # both outcomes, refused and accepted, are reached whatever the random draws
    item = st.builds(lambda k, sep, v: f"{k}{sep}{v}", key, st.sampled_from(("=", "=", "")),
                     value) | st.sampled_from(overlay_settings({"service": sim_tree}))

    def overrides(items: list[str]) -> None:
        load_service_config(sim, items)

    return [
        FuzzTarget("service_config", service_seeds.flatmap(yaml_file_inputs), service,
                   (ConfigError,)),
        FuzzTarget("robot_config", yaml_file_inputs(robot_seed), robot, (ConfigError,)),
        FuzzTarget("service_overrides", st.lists(item, min_size=1, max_size=3), overrides,
                   (ConfigError,)),
        FuzzTarget("scenario", scenario_seeds.flatmap(yaml_file_inputs), scenario,
                   (ScenarioError,)),
    ]


# -- replay CSV -----------------------------------------------------------------------------
REPLAY_COLUMNS = ("distal.q0", "distal.q1", "distal.tau0", "distal.tau1")
"""The columns the replay CSV fuzz asks `load_columns` for."""


def _replay_seed() -> list[list[str]]:
    """A small valid replay CSV (header and six rows) as rows of cells."""
    header = ["t", *REPLAY_COLUMNS, "note"]
    rows = [[f"{0.001 * k:.3f}", "0.1", "-0.02", "0.5", "-0.3", f"s{k}"] for k in range(6)]
    return [header, *rows]


def _csv_text(rows: Sequence[Sequence[str]]) -> bytes:
    out = io.StringIO()
    csv.writer(out).writerows(rows)
    return out.getvalue().encode()


@st.composite
def mutated_csv(draw: st.DrawFn) -> bytes:
    """The seed CSV with 1…4 cell, row or header edits (any text, numbers, NaN, inf, empty
    cells, missing or repeated rows, renamed columns)."""
    rows = [list(r) for r in _replay_seed()]
    cell = st.sampled_from(("", "nan", "NaN", "inf", "-inf", "1e999", "0.0", "0.001", "-1",
                            "x", " 1", "1,2")) | st.text(max_size=8)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(("cell", "cell", "drop_row", "dup_row", "extra_cell",
                                   "drop_cell", "header")))
        r = draw(st.integers(0, len(rows) - 1)) if rows else 0
        if not rows:
            break
        if op == "cell" and rows[r]:
            rows[r][draw(st.integers(0, len(rows[r]) - 1))] = draw(cell)
        elif op == "drop_row":
            del rows[r]
        elif op == "dup_row":
            rows.insert(r, list(rows[r]))
        elif op == "extra_cell":
            rows[r].append(draw(cell))
        elif op == "drop_cell" and rows[r]:
            rows[r].pop()
        elif op == "header" and rows[0]:
            rows[0][draw(st.integers(0, len(rows[0]) - 1))] = draw(cell)
    return _csv_text(rows)


def replay_target(scratch: _Scratch) -> FuzzTarget:
    """Replay CSVs through `load_columns` (the replay's and the calibration's reader)."""
    seed = _csv_text(_replay_seed())
    inputs = st.one_of(mutated_csv(), mutated_csv(), mutated_bytes(seed, 6),
                       st.binary(max_size=120))

    def feed(data: bytes) -> None:
        load_columns(scratch.write("replay.csv", data), REPLAY_COLUMNS)

    return FuzzTarget("replay_csv", inputs, feed, (ReplayInputError,))
