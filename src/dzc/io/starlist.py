"""Star lists: CSV with header ``x,y,flux`` (pixel convention of :mod:`dzc.camera`)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .errors import InputError
from .inputs import excerpt, read_input_bytes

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


def read_star_csv(path: str | Path, max_bytes: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a star list; returns ``xy_px`` (N, 2) and ``flux`` (N,), brightest first.

    Only a regular file is read, up to ``max_bytes`` (default ``$DZC_MAX_INPUT_MIB``, 64 MiB; see
    :mod:`dzc.io.inputs`); messages quote at most a short printable excerpt of the file.

    Raises
    ------
    InputError
        For a missing file, a device, FIFO or directory, a file over the size limit, a missing
        column, a non-numeric or non-finite value
        (with its line), or an empty list.
    """
    path = Path(path)
    raw = read_input_bytes(path, "star list", max_bytes)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"cannot read star list (not UTF-8 text: byte {exc.start})") from None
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
        raise InputError(path, f"missing column(s) {', '.join(missing)} in header {excerpt(','.join(header))}",
                         "header")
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
                raise InputError(path, f"line {lineno}: {excerpt(raw)} is not a number", name) from None
            if not math.isfinite(v):
                raise InputError(path, f"line {lineno}: {excerpt(raw)} is not finite", name)
            values.append(v)
        rows.append(values)
    if not rows:
        raise InputError(path, "star list has no stars")
    arr = np.asarray(rows, float)
    order = np.argsort(-arr[:, 2], kind="stable")
    arr = arr[order]
    return arr[:, :2].copy(), arr[:, 2].copy()
