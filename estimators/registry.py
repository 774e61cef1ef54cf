"""Estimator registry: name → "module:Class", built-ins merged with entry points.

Entry-point group ``crguard.estimators`` (any installed package) overrides built-ins of the same
name. The table and the lazy import are the ground floor's (`crguard.configs.plugins`, shared
with the driver registry); failures raise typed errors that name the missing module or class.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from crguard.configs.plugins import import_target, plugin_table

from .base import Estimator, EstimatorError

ENTRY_POINT_GROUP = "crguard.estimators"

BUILTIN_ESTIMATORS: Mapping[str, str] = {
    "gmo": "crguard.estimators.gmo:MomentumObserver",
    "jfd": "crguard.estimators.jfd:JointForceDeviation",
    "skin_fusion": "crguard.estimators.skin_fusion:SkinFusion",
}


class EstimatorNotFoundError(EstimatorError, LookupError):
    """No estimator is registered under the name."""


class EstimatorImportError(EstimatorError, ImportError):
    """A registered estimator's module or class could not be loaded."""


def available_estimators() -> dict[str, str]:
    """Every registered name → "module:Class" (built-ins, then entry points over them)."""
    return plugin_table(BUILTIN_ESTIMATORS, ENTRY_POINT_GROUP)


def resolve_estimator(name: str) -> type[Estimator]:
    """Import and return the estimator class registered as ``name``."""
    table = available_estimators()
    target = table.get(name)
    if target is None:
        raise EstimatorNotFoundError(
            f"no estimator named {name!r}; known: {', '.join(sorted(table))}. Register one "
            f"under the entry-point group {ENTRY_POINT_GROUP!r} in your package's pyproject.toml"
        )
    cls = import_target("estimator", name, target, EstimatorImportError)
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
