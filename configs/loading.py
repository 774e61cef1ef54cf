"""Reading a YAML configuration file into a mapping, with errors that say what went wrong.

One reader for every kind of file (service, robot, scenario, overlay, estimator defaults): a
missing file, a directory, unreadable or non-UTF-8 bytes, bad YAML (line and column) and a
top level that is not a mapping each become one line of the caller's error type.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from .strict import ConfigError

__all__ = ["YAML_ERRORS", "read_yaml_mapping", "yaml_error_line"]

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


def read_yaml_mapping(path: str | Path, what: str,
                      error: type[Exception] = ConfigError) -> dict[str, Any]:
    """The mapping at the top of YAML file ``path``; ``what`` names the file in errors
    ("robot configuration", "scenario file", ...), raised as ``error``."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise error(f"{what} {path} is a directory; give a YAML file") from None
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) else "not UTF-8 text"
        raise error(f"{what} {path} cannot be read: {reason}") from None
    except YAML_ERRORS as err:
        raise error(f"{what} {path} is {yaml_error_line(err)}") from None
    if not isinstance(data, dict):
        raise error(f"{what} {path}: expected a mapping at the top level")
    return data
