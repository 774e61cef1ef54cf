"""The plugin table both registries use: name → ``"module:Class"``, built-ins first, then the
entry points of a group over them, and the lazy import of one target.

Like python-can's interface table: nothing is imported until a name is resolved, an entry point
(from any installed package) overrides a built-in of the same name, and a target that cannot be
loaded raises the caller's error type with what is missing and how to fix it.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from importlib.metadata import entry_points
from typing import Any

__all__ = ["import_target", "plugin_table"]


def plugin_table(builtins: Mapping[str, str], group: str) -> dict[str, str]:
    """Built-ins, then the entry points of ``group`` over them: name → "module:Class"."""
    table = dict(builtins)
    for ep in entry_points(group=group):
        table[ep.name] = ep.value
    return table


def import_target(kind: str, name: str, target: str,
                  error: type[Exception] = ImportError) -> Any:
    """The object a "module:Class" ``target`` names, registered as ``kind`` ``name``.

    Raises ``error`` (the registry's typed import error) for a malformed target, a module that
    does not import, or a module without the class.
    """
    module_name, _, class_name = target.partition(":")
    if not module_name or not class_name:
        raise error(f"{kind} {name!r}: target {target!r} is not 'module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise error(
            f"{kind} {name!r}: cannot import module {module_name!r} ({exc}); is the package "
            "that provides it installed, or is the entry point stale?") from exc
    found = getattr(module, class_name, None)
    if found is None:
        raise error(f"{kind} {name!r}: module {module_name!r} has no class {class_name!r}")
    return found
