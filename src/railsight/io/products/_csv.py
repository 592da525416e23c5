"""Parsing and formatting shared by the product tables (the CSV dialect is ``io.table``'s)."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from railsight.errors import InputError
from railsight.io.atomic import atomic_path
from railsight.io.table import csv_text

#: Written for an integer column whose value is not known (read back from an empty cell).
MISSING_INT = -1


def read_rows(path: Path, required: str, missing_hint: str, missing: str, hint: str) -> list[dict[str, str]]:
    """The rows of a product CSV as dicts, after checking it exists and has the ``required`` column.

    Parameters
    ----------
    path
        The file.
    required
        A column the file must have.
    missing_hint, missing
        Hint and message (after the path) when the file does not exist.
    hint
        Hint when the file is unreadable or lacks ``required`` (which stage to rerun).

    Raises
    ------
    InputError
        If the file is missing, unreadable or lacks ``required``.
    """
    if not path.is_file():
        raise InputError(f"{path}: {missing}", hint=missing_hint)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None or required not in reader.fieldnames:
                raise InputError(f"{path}: has no {required!r} column", hint=hint)
            return list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read ({exc.__class__.__name__})", hint=hint) from None


def floats(rows: Sequence[dict[str, str]], column: str) -> NDArray[np.float64]:
    """A float column; an empty, absent or unparsable cell is NaN (the readers before these skipped such cells)."""

    def one(v: str | None) -> float:
        try:
            return float(v) if v not in (None, "") else math.nan
        except ValueError:
            return math.nan

    return np.array([one(r.get(column)) for r in rows], dtype=np.float64)


def ints(rows: Sequence[dict[str, str]], column: str, bad: str, path: Path, hint: str) -> NDArray[np.int64]:
    """An integer column; an empty or absent cell is :data:`MISSING_INT`.

    ``bad`` is the message after the path for an unparsable cell, formatted
    with ``value`` (the cell, repr'd) and ``frame`` (the row's frame cell).

    Raises
    ------
    InputError
        If a cell is not an integer.
    """
    out = np.empty(len(rows), dtype=np.int64)
    for i, r in enumerate(rows):
        v = r.get(column)
        if v in (None, ""):
            out[i] = MISSING_INT
            continue
        try:
            out[i] = int(v)
        except ValueError:
            raise InputError(f"{path}: " + bad.format(value=repr(v), frame=r.get("frame")), hint=hint) from None
    return out


def flags(rows: Sequence[dict[str, str]], column: str, default: bool) -> NDArray[np.bool_]:
    """A ``true``/``false`` column (also ``1``/``0``, ``yes``/``no``); an empty or absent cell is ``default``."""

    def one(v: str | None) -> bool:
        if v in (None, ""):
            return default
        return v.strip().lower() not in ("false", "0", "no")

    return np.array([one(r.get(column)) for r in rows], dtype=np.bool_)


def fmt_float(values: NDArray[np.float64], decimals: int) -> list[str]:
    """Values with ``decimals`` decimals; NaN as an empty cell."""
    return ["" if not math.isfinite(v) else f"{v:.{decimals}f}" for v in values.tolist()]


def fmt_int(values: NDArray[np.int64]) -> list[str]:
    """Integers; :data:`MISSING_INT` as an empty cell."""
    return ["" if v == MISSING_INT else str(v) for v in values.tolist()]


def fmt_flag(values: NDArray[np.bool_]) -> list[str]:
    """``true`` / ``false``."""
    return ["true" if v else "false" for v in values.tolist()]


def write_csv(path: Path, header: Sequence[str], columns: Iterable[list[str]]) -> Path:
    """Write the formatted ``columns`` under ``header`` atomically; return ``path``."""
    rows = list(zip(*columns, strict=True))
    with atomic_path(path) as tmp:
        tmp.write_text(csv_text(header, rows), encoding="utf-8")
    return path
