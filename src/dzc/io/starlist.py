"""Star lists: CSV with header ``x,y,flux`` (pixel convention of :mod:`dzc.camera`)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .errors import InputError

REQUIRED_COLUMNS = ("x", "y", "flux")


def _numbered_rows(path: Path, reader):
    """``(line number, row)`` of the data rows; a row the csv module cannot split is an InputError."""
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise InputError(path, f"line {reader.line_num}: {exc}") from None
        yield reader.line_num, row


def read_star_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a star list; returns ``xy_px`` (N, 2) and ``flux`` (N,), brightest first.

    Raises
    ------
    InputError
        For a missing file, a missing column, a non-numeric or non-finite value
        (with its line), or an empty list.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(path, "star list not found") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:  # ValueError: a NUL byte in the name
        raise InputError(path, f"cannot read star list ({exc.__class__.__name__})") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise InputError(path, "empty star list (expected a header x,y,flux)")
    reader = csv.reader(lines)
    try:
        header = [h.strip().lower() for h in next(reader)]
    except csv.Error as exc:  # a NUL byte, a field over the csv module's size limit
        raise InputError(path, f"line 1: {exc}", "header") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)} in header {','.join(header)!r}", "header")
    cols = [header.index(c) for c in REQUIRED_COLUMNS]
    rows = []
    for lineno, row in _numbered_rows(path, reader):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) < len(header):
            raise InputError(path, f"line {lineno} has {len(row)} fields, expected {len(header)}")
        values = []
        for name, c in zip(REQUIRED_COLUMNS, cols):
            raw = row[c].strip()
            try:
                v = float(raw)
            except ValueError:
                raise InputError(path, f"line {lineno}: {raw!r} is not a number", name) from None
            if not math.isfinite(v):
                raise InputError(path, f"line {lineno}: {raw!r} is not finite", name)
            values.append(v)
        rows.append(values)
    if not rows:
        raise InputError(path, "star list has no stars")
    arr = np.asarray(rows, float)
    order = np.argsort(-arr[:, 2], kind="stable")
    arr = arr[order]
    return arr[:, :2].copy(), arr[:, 2].copy()
