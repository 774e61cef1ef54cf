"""Registry (built-ins + entry points) and one contract every registered driver must pass."""

from __future__ import annotations

import uuid
from typing import Any

import pytest

from crguard.drivers import registry
from crguard.drivers.base import CommandOutput, Driver, DriverClosedError, Endpoint
from crguard.drivers.can_motor import CanMotorDriver
from crguard.drivers.commands import CanCommandOutput, UdpCommandOutput
from crguard.drivers.registry import (
    DriverImportError,
    DriverNotFoundError,
    available_drivers,
    create_driver,
    resolve_driver,
)

NAMES = ("can_motor", "can_skin", "udp_strings", "udp_commands", "can_commands")


def test_builtins_and_entry_points_agree() -> None:
    table = available_drivers()
    assert set(NAMES) <= set(table)
    for name in NAMES:
        assert table[name] == registry.BUILTIN_DRIVERS[name]
    assert resolve_driver("can_motor") is CanMotorDriver
    assert resolve_driver("udp_commands") is UdpCommandOutput
    assert resolve_driver("can_commands") is CanCommandOutput


def test_unknown_name_lists_the_known_ones() -> None:
    with pytest.raises(DriverNotFoundError, match="can_motor"):
        resolve_driver("lidar")


@pytest.mark.parametrize(
    ("target", "match"),
    [("crguard.drivers.nope:Thing", "cannot import module"),
     ("crguard.drivers.base:Nope", "has no class"),
     ("crguard.drivers.base:Malformation", "not a crguard.drivers.base.Endpoint"),
     ("no_colon_here", "module:Class")],
)
def test_broken_targets_raise_typed_errors(monkeypatch: pytest.MonkeyPatch, target: str,
                                           match: str) -> None:
    monkeypatch.setattr(registry, "BUILTIN_DRIVERS", {"broken": target})
    with pytest.raises(DriverImportError, match=match):
        resolve_driver("broken")


def _test_config(name: str) -> dict[str, Any]:
    bus = {"interface": "virtual", "channel": f"contract-{uuid.uuid4().hex}"}
    configs: dict[str, dict[str, Any]] = {
        "can_motor": {"bus": bus, "axes": [0, 1]},
        "can_skin": {"bus": bus},
        "udp_strings": {"bind_port": 0},
        "udp_commands": {"target": {"host": "127.0.0.1", "port": 9}},
        "can_commands": {"bus": bus},
    }
    return configs[name]


@pytest.mark.parametrize("name", NAMES)
def test_driver_contract(name: str) -> None:
    endpoint = create_driver(name, _test_config(name))
    assert isinstance(endpoint, Endpoint) and not endpoint.is_open
    with pytest.raises(DriverClosedError):
        endpoint.poll()
    with endpoint as opened:
        assert opened is endpoint and endpoint.is_open
        assert endpoint.poll() == 0
        counters = endpoint.counters_dict()
        for key in ("received", "malformed", "dropped", "sequence_gaps", "late"):
            assert counters[key] == 0
        if isinstance(endpoint, Driver):
            assert endpoint.latest() is None
            assert endpoint.is_stale(limit_s=1e9)
        else:
            assert isinstance(endpoint, CommandOutput)
    endpoint.close()
    assert not endpoint.is_open
    endpoint.open().close()  # reopenable


def test_mapping_config_is_validated() -> None:
    with pytest.raises(ValueError):
        create_driver("can_motor", {"efficiency": 2.0})
