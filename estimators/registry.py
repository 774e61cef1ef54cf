"""Estimator registry: name → "module:Class", built-ins merged with entry points.

Entry-point group ``crguard.estimators`` (any installed package) overrides built-ins of the same
name. Nothing is imported until a name is resolved; failures raise typed errors that name the
missing module or class and say how to fix it.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from importlib.metadata import entry_points
from typing import Any

from .base import Estimator, EstimatorError

ENTRY_POINT_GROUP = "crguard.estimators"

BUILTIN_ESTIMATORS: Mapping[str, str] = {
    "gmo": "crguard.estimators.gmo:MomentumObserver",
    "jfd": "crguard.estimators.jfd:JointForceDeviation",
}


class EstimatorNotFoundError(EstimatorError, LookupError):
    """No estimator is registered under the name."""


class EstimatorImportError(EstimatorError, ImportError):
    """A registered estimator's module or class could not be loaded."""


def available_estimators() -> dict[str, str]:
    """Every registered name → "module:Class" (built-ins, then entry points over them)."""
    table = dict(BUILTIN_ESTIMATORS)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        table[ep.name] = ep.value
    return table


def resolve_estimator(name: str) -> type[Estimator]:
    """Import and return the estimator class registered as ``name``."""
    table = available_estimators()
    target = table.get(name)
    if target is None:
        raise EstimatorNotFoundError(
            f"no estimator named {name!r}; known: {', '.join(sorted(table))}. Register one "
            f"under the entry-point group {ENTRY_POINT_GROUP!r} in your package's pyproject.toml"
        )
    module_name, _, class_name = target.partition(":")
    if not class_name:
        raise EstimatorImportError(f"estimator {name!r}: target {target!r} is not 'module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise EstimatorImportError(
            f"estimator {name!r}: cannot import module {module_name!r} ({exc}); is the package "
            "that provides it installed, or is the entry point stale?"
        ) from exc
    cls = getattr(module, class_name, None)
    if cls is None:
        raise EstimatorImportError(
            f"estimator {name!r}: module {module_name!r} has no class {class_name!r}")
    if not (isinstance(cls, type) and issubclass(cls, Estimator)):
        raise EstimatorImportError(
            f"estimator {name!r}: {target} is not a crguard.estimators.base.Estimator subclass")
    return cls


def importable_estimators() -> dict[str, type[Estimator]]:
    """Registered estimators whose module imports (the contract suite runs over these)."""
    out: dict[str, type[Estimator]] = {}
    for name in available_estimators():
        try:
            out[name] = resolve_estimator(name)
        except EstimatorImportError:
            continue
    return out


def create_estimator(name: str, robot: Any, segments: Sequence[str] | None = None,
                     config: Mapping[str, Any] | Any | None = None) -> Estimator:
    """Build estimator ``name`` over ``segments`` of ``robot`` (all by default)."""
    return resolve_estimator(name).for_robot(robot, segments, config)
