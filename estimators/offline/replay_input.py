"""The replay CSV reader (:mod:`.replay`'s input format) and its checks.

Each refusal is a :class:`ReplayInputError` of one line naming the file, the row (its line in
the file, the header is line 1) and the column: an empty file, no data rows, a row with another
number of fields than the header, text in a column the estimators read, and time that is not
finite or does not increase strictly. A NaN or infinite sensor or torque value is not refused
here: the reader reports the rows that hold one.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..base import EstimatorConfigError


class ReplayInputError(EstimatorConfigError):
    """The input CSV cannot be replayed; the message names the file, row and column."""


def _float(v: str) -> float:
    try:
        return float(v)
    except ValueError:
        return math.nan


def _read_csv(path: Path) -> tuple[list[str], list[list[str]], np.ndarray, list[int]]:
    """Header, the raw rows (strings, for carried columns), all values as floats (NaN where
    a cell is not a number) and each row's line in the file."""
    try:
        with open(path, newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise ReplayInputError(f"{path}: the file is empty; expected a header row "
                                       "(t, <segment>.q0…, <segment>.tau0, …)")
            raw: list[list[str]] = []
            lines: list[int] = []
            for row in reader:
                if not row:
                    continue
                if len(row) != len(header):
                    raise ReplayInputError(
                        f"{path}: row {reader.line_num} has {len(row)} fields, the header "
                        f"has {len(header)}")
                raw.append(row)
                lines.append(reader.line_num)
    except FileNotFoundError:
        raise ReplayInputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ReplayInputError(f"{path}: cannot be read as CSV: {exc}") from None
    if not raw:
        raise ReplayInputError(f"{path}: a header but no data rows")
    values = np.asarray([[_float(v) for v in row] for row in raw], dtype=float)
    return header, raw, values.reshape(len(raw), len(header)), lines


def _check_values(path: Path, header: list[str], raw: list[list[str]], values: np.ndarray,
                  lines: list[int], used: Sequence[int], t_col: int) -> list[int]:
    """Refuse text in the used columns and time that is not finite or not increasing; return
    the lines of rows with a NaN/infinite sample (which the estimators fault on)."""
    cols = sorted(used)
    for k, row in enumerate(raw):
        for c in cols:
            if math.isnan(values[k, c]) and row[c].strip().lower() not in ("nan", "+nan", "-nan"):
                raise ReplayInputError(
                    f"{path}: row {lines[k]}, column {header[c]}: {row[c][:40]!r} is not a number")
    t = values[:, t_col]
    for k in range(len(t)):
        if not math.isfinite(t[k]):
            raise ReplayInputError(
                f"{path}: row {lines[k]}, column t: time {raw[k][t_col]!r} is not finite")
        if k and not t[k] > t[k - 1]:
            how = "repeats" if t[k] == t[k - 1] else "goes back from"
            raise ReplayInputError(
                f"{path}: row {lines[k]}, column t: time {raw[k][t_col]} {how} the previous "
                f"row's {raw[k - 1][t_col]}; time must increase strictly")
    bad = ~np.isfinite(values[:, cols]).all(axis=1)
    return [lines[k] for k in np.flatnonzero(bad).tolist()]


def load_columns(path: str | Path, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Sample times (T,) and the named columns (T, len(names)) of a log in this module's CSV
    format, with its checks (numbers, strictly increasing time); a missing column is a
    :class:`ReplayInputError` naming it and the columns the file has."""
    path = Path(path)
    header, raw, values, lines = _read_csv(path)
    missing = [c for c in ("t", *names) if c not in header]
    if missing:
        raise ReplayInputError(f"{path}: no column {', '.join(missing)} (the file has "
                               f"{', '.join(header[:12])}{', …' if len(header) > 12 else ''})")
    cols = [header.index(c) for c in names]
    t_col = header.index("t")
    bad = _check_values(path, header, raw, values, lines, cols, t_col)
    if bad:
        raise ReplayInputError(f"{path}: rows {bad[:5]} hold a NaN or infinite value in "
                               f"{', '.join(names[:4])}…")
    return values[:, t_col].copy(), values[:, cols].copy()


def _columns(header: list[str], names: Sequence[str]) -> list[int] | None:
    """The indices of ``names`` in ``header``, None when one is missing."""
    try:
        return [header.index(c) for c in names]
    except ValueError:
        return None
