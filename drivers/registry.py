"""Driver and robot I/O registries: name → "module:Class", built-ins merged with entry points
(`crguard.drivers`, `crguard.robot_io`).

The table and the lazy import are the ground floor's (`crguard.configs.plugins`, shared with
the estimator registry); failures raise this room's typed errors.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from pydantic import BaseModel

from crguard.configs.plugins import import_target, plugin_table

from .base import DriverError, Endpoint
from .robot_io import RobotIO

ENTRY_POINT_GROUP = "crguard.drivers"

BUILTIN_DRIVERS: Mapping[str, str] = {
    "can_motor": "crguard.drivers.can_motor:CanMotorDriver",
    "can_skin": "crguard.drivers.can_skin:CanSkinDriver",
    "udp_strings": "crguard.drivers.udp_strings:UdpStringEncoderDriver",
    "udp_commands": "crguard.drivers.commands:UdpCommandOutput",
    "can_commands": "crguard.drivers.commands:CanCommandOutput",
}


class DriverNotFoundError(DriverError, LookupError):
    """No driver is registered under the name."""


class DriverImportError(DriverError, ImportError):
    """A registered driver's module or class could not be loaded."""


def available_drivers() -> dict[str, str]:
    """Every registered name → "module:Class" (built-ins, then entry points over them)."""
    return plugin_table(BUILTIN_DRIVERS, ENTRY_POINT_GROUP)


def resolve_driver(name: str) -> type[Endpoint]:
    """Import and return the driver class registered as `name`."""
    table = available_drivers()
    target = table.get(name)
    if target is None:
        raise DriverNotFoundError(
            f"no driver named {name!r}; known: {', '.join(sorted(table))}. Register one under "
            f"the entry-point group {ENTRY_POINT_GROUP!r} in your package's pyproject.toml"
        )
    cls = import_target("driver", name, target, DriverImportError)
    if not (isinstance(cls, type) and issubclass(cls, Endpoint)):
        raise DriverImportError(
            f"driver {name!r}: {target} is not a crguard.drivers.base.Endpoint subclass"
        )
    return cls


def create_driver(name: str, config: BaseModel | Mapping[str, Any] | None = None,
                  **kwargs: Any) -> Endpoint:
    """Build (not open) the driver `name`; a mapping config is validated by its `config_model`."""
    cls = resolve_driver(name)
    if isinstance(config, Mapping):
        model = getattr(cls, "config_model", None)
        if model is None:
            raise DriverImportError(f"driver {name!r} has no config_model to validate a mapping")
        config = model.model_validate(dict(config))
    factory: Callable[..., Endpoint] = cls
    return factory(config, **kwargs)


# -- robot I/O plugins (crguard.drivers.robot_io) --------------------------------------------

ROBOT_IO_ENTRY_POINT_GROUP = "crguard.robot_io"

BUILTIN_ROBOT_IO: Mapping[str, str] = {
    "can_udp": "crguard.drivers.can_udp_io:CanUdpRobotIO",
    "playback": "crguard.drivers.playback:PlaybackRobotIO",  # a recording's raw inputs (replay)
}

#: plugins registered in this process (`register_robot_io`), over entry points and built-ins
_registered_robot_io: dict[str, type[RobotIO]] = {}


def available_robot_io() -> dict[str, str]:
    """Every robot I/O name → "module:Class" (built-ins, entry points, then this process's)."""
    table = plugin_table(BUILTIN_ROBOT_IO, ROBOT_IO_ENTRY_POINT_GROUP)
    for name, cls in _registered_robot_io.items():
        table[name] = f"{cls.__module__}:{cls.__qualname__}"
    return table


def register_robot_io(name: str, cls: type[RobotIO]) -> None:
    """Register ``cls`` as robot I/O ``name`` in this process (a package registers its plugin
    under the entry-point group ``crguard.robot_io`` instead)."""
    if not (isinstance(cls, type) and issubclass(cls, RobotIO)):
        raise DriverImportError(f"robot I/O {name!r}: {cls!r} is not a RobotIO subclass")
    _registered_robot_io[name] = cls


def unregister_robot_io(name: str) -> None:
    """Forget a plugin `register_robot_io` registered (no error when it is not there)."""
    _registered_robot_io.pop(name, None)


def resolve_robot_io(name: str) -> type[RobotIO]:
    """Import and return the robot I/O class registered as ``name``."""
    cls = _registered_robot_io.get(name)
    if cls is not None:
        return cls
    table = available_robot_io()
    target = table.get(name)
    if target is None:
        raise DriverNotFoundError(
            f"robot_io.plugin: no robot I/O named {name!r}; known: {', '.join(sorted(table))}. "
            f"Register one under the entry-point group {ROBOT_IO_ENTRY_POINT_GROUP!r} in your "
            "package's pyproject.toml")
    found = import_target("robot I/O", name, target, DriverImportError)
    if not (isinstance(found, type) and issubclass(found, RobotIO)):
        raise DriverImportError(
            f"robot I/O {name!r}: {target} is not a crguard.drivers.robot_io.RobotIO subclass")
    return found
