"""The strict base of every configuration model and the one error every loader raises.

Every room's pydantic config (robot, estimators, drivers, scenarios, the service) derives from
:class:`Strict` or :class:`StrictFrozen`, so a misspelt key fails at load instead of silently
keeping a default. :func:`format_validation_error` turns pydantic's error list into lines that
name the field, the refused value and the fix.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, ValidationError

__all__ = ["ConfigError", "Strict", "StrictFrozen", "format_validation_error"]


class ConfigError(ValueError):
    """A configuration is invalid; the message names the field and the fix."""


class Strict(BaseModel):
    """A config model that refuses unknown keys."""

    model_config = ConfigDict(extra="forbid")


class StrictFrozen(BaseModel):
    """A config model that refuses unknown keys and cannot be changed after validation."""

    model_config = ConfigDict(extra="forbid", frozen=True)


#: The shipped example of each kind of file, named in a "required; add it" message.
_EXAMPLES = {"service": "configs/service/robot.yaml", "robot": "configs/robots/reference.yaml",
             "scenario": "configs/scenarios/default.yaml"}
_MAX_SHOWN = 80  # characters of a refused value shown beside its field


def format_validation_error(err: ValidationError, source: str, what: str = "service") -> str:
    """``invalid <what> configuration <source>:`` and one line per refused field.

    Unknown keys point to ``crguard config schema --kind <what>``; missing ones to the shipped
    example; a refused value is shown (shortened) beside the reason; a positive-only physical
    quantity says so.
    """
    lines = [f"invalid {what} configuration {source}:" if source
             else f"invalid {what} configuration:"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        kind, msg = e["type"], e["msg"].replace("Value error, ", "")
        if kind == "extra_forbidden":
            msg = ("unknown key; remove it or check its spelling against "
                   f"`crguard config schema --kind {what}`")
        elif kind == "missing":
            example = _EXAMPLES.get(what, _EXAMPLES["service"])
            msg = f"required; add it (see {example} for an example)"
        elif kind != "value_error" and "input" in e:
            shown = repr(e["input"])
            shown = shown if len(shown) < _MAX_SHOWN else shown[:_MAX_SHOWN - 3] + "..."
            msg = f"{msg} (got {shown})"
            if kind == "greater_than" and what == "robot":
                msg += "; physical quantities here must be positive"
        lines.append(f"  {loc}: {msg}" if e["loc"] else f"  {msg}")
    return "\n".join(lines)
