"""Driver registry: name → "module:Class", built-ins merged with entry points `crguard.drivers`.

Like python-can's interface table: nothing is imported until a name is resolved, entry points
(from any installed package) override built-ins of the same name, and failures raise typed
errors that say what is missing and how to fix it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from importlib.metadata import entry_points
from typing import Any

from pydantic import BaseModel

from .base import DriverError, Endpoint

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
    table = dict(BUILTIN_DRIVERS)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        table[ep.name] = ep.value
    return table


def resolve_driver(name: str) -> type[Endpoint]:
    """Import and return the driver class registered as `name`."""
    table = available_drivers()
    target = table.get(name)
    if target is None:
        raise DriverNotFoundError(
            f"no driver named {name!r}; known: {', '.join(sorted(table))}. Register one under "
            f"the entry-point group {ENTRY_POINT_GROUP!r} in your package's pyproject.toml"
        )
    module_name, _, class_name = target.partition(":")
    if not class_name:
        raise DriverImportError(f"driver {name!r} target {target!r} is not 'module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise DriverImportError(
            f"driver {name!r}: cannot import module {module_name!r} ({exc}); is the package "
            f"that provides it installed?"
        ) from exc
    cls = getattr(module, class_name, None)
    if cls is None:
        raise DriverImportError(
            f"driver {name!r}: module {module_name!r} has no class {class_name!r}"
        )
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
