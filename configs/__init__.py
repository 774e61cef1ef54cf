"""The configuration files crguard ships, as package data: `crguard.configs`.

Robots (`robots/`), services (`service/`), scenarios (`scenarios/`), estimator defaults
(`estimators/`), the CAN database (`can/`) and the UDP protocol note (`protocols/`). Found
beside this file both in an editable install (the repository's `configs/`) and in a wheel (the
installed package), so every default path works from any working directory.
"""

from __future__ import annotations

from pathlib import Path

import yaml

CONFIG_DIR = Path(__file__).resolve().parent


def shipped(*parts: str) -> Path:
    """The shipped file `configs/<parts...>` (absolute; the caller's loader reports a missing
    file in its own words)."""
    return CONFIG_DIR.joinpath(*parts)


YAML_ERRORS: tuple[type[Exception], ...] = (yaml.YAMLError, ValueError, RecursionError)
"""What ``yaml.safe_load`` raises on bad text: its own errors, a ValueError for a date that
does not exist (``2020-13-01``) and a RecursionError for nesting deeper than Python's stack."""


def yaml_error_line(err: Exception) -> str:
    """A YAML parse error in one line: where (line, column) and what, without the excerpt."""
    mark = getattr(err, "problem_mark", None)
    at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    what = getattr(err, "problem", None) or (
        str(err) if not isinstance(err, yaml.YAMLError) else "") or "syntax error"
    return f"not valid YAML{at}: {what}"
