"""``--set dotted.key=value`` overrides: checked, split between service and robot, applied.

A value is parsed as YAML (``--set loop.rate_hz=500``, ``--set 'x=[1, 2]'``). A dotted key
walks mappings by key and lists by index (``segments.distal.disks.3.mass_kg``). Keys that
start with ``robot.`` override the robot file a service configuration names.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import yaml

from .loading import YAML_ERRORS
from .strict import ConfigError

__all__ = ["ROBOT_OVERRIDE_PREFIX", "apply_overrides", "check_overrides", "override_key",
           "split_overrides"]

ROBOT_OVERRIDE_PREFIX = "robot."


def override_key(item: str) -> str:
    """The dotted key of a ``dotted.key=value`` override."""
    return item.partition("=")[0].strip()


def check_overrides(overrides: Sequence[str] | None) -> None:
    """ConfigError, in one line naming the item, for a `--set` that is not `key=YAML value`."""
    for item in overrides or ():
        key, eq, raw = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--set {item!r}: expected dotted.key=value")
        try:
            yaml.safe_load(raw)
        except YAML_ERRORS as err:
            problem = str(getattr(err, "problem", None) or err or "not valid YAML")
            raise ConfigError(f"--set {item!r}: the value is not valid YAML ({problem}); "
                              "quote it or fix its brackets") from None


def split_overrides(overrides: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """(service overrides, robot overrides): `robot.x.y=v` applies `x.y=v` to the robot file."""
    check_overrides(overrides)
    service: list[str] = []
    robot: list[str] = []
    for item in overrides or ():
        if item.startswith(ROBOT_OVERRIDE_PREFIX):
            robot.append(item[len(ROBOT_OVERRIDE_PREFIX):])
        else:
            service.append(item)
    return service, robot


def apply_overrides(data: dict[str, Any], overrides: Sequence[str] | None) -> dict[str, Any]:
    """Apply ``dotted.key=value`` overrides (values parsed as YAML) to a nested dict in place."""
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected dotted.key=value")
        raw = item.split("=", 1)[1]
        parts = override_key(item).split(".")
        node: Any = data
        for p in parts[:-1]:
            if isinstance(node, list):
                node = node[int(p)]
            else:
                node = node.setdefault(p, {})
        value = yaml.safe_load(raw)
        if isinstance(node, list):
            node[int(parts[-1])] = value
        else:
            node[parts[-1]] = value
    return data
