"""The ground floor: the configuration files crguard ships, and what every room shares.

Shared code (every other room may import it; it imports none of them): the strict config base
and the configuration error (`strict`), the YAML reader (`loading`), ``--set`` overrides
(`overrides`), the plugin table both registries use (`plugins`).

Shipped files, as package data: robots (`robots/`), services (`service/`), scenarios
(`scenarios/`), estimator defaults (`estimators/`), the CAN database (`can/`) and the UDP
protocol note (`protocols/`). Found beside this file both in an editable install (the
repository's `configs/`) and in a wheel (the installed package), so every default path works
from any working directory.
"""

from __future__ import annotations

from pathlib import Path

from .loading import YAML_ERRORS, read_yaml_mapping, yaml_error_line
from .strict import ConfigError, Strict, StrictFrozen, format_validation_error

__all__ = [
    "CONFIG_DIR", "YAML_ERRORS", "ConfigError", "Strict", "StrictFrozen",
    "format_validation_error", "read_yaml_mapping", "shipped", "yaml_error_line",
]

CONFIG_DIR = Path(__file__).resolve().parent


def shipped(*parts: str) -> Path:
    """The shipped file `configs/<parts...>` (absolute; the caller's loader reports a missing
    file in its own words)."""
    return CONFIG_DIR.joinpath(*parts)
