"""Readers of star tables as users get them: the Gaia archive's CSV, ECSV, FITS and VOTable,
generic CSV with a column mapping, and Tycho-2's ``tyc2.dat``.

Each reader yields chunks: dicts of the canonical columns (``id``, ``ra``, ``dec``, ``pmra``,
``pmdec``, ``parallax``, ``epoch``, ``mag``) as numpy arrays, missing values as NaN (``id`` may
be an array of strings). CSV, Tycho-2 and FITS are read in chunks (memory bounded); ECSV and
VOTable are parsed whole by astropy (use CSV or FITS for tens of millions of stars).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import CatalogError

CANONICAL = ("id", "ra", "dec", "pmra", "pmdec", "parallax", "epoch", "mag")
REQUIRED = ("ra", "dec", "mag")

#: The Gaia archive's column names (``gaiadr3.gaia_source``), tried when no mapping is given.
GAIA_COLUMNS = {"id": "source_id", "ra": "ra", "dec": "dec", "pmra": "pmra", "pmdec": "pmdec",
                "parallax": "parallax", "epoch": "ref_epoch", "mag": "phot_g_mean_mag"}

#: Formats by file-name ending.
_SUFFIXES = {".csv": "csv", ".txt": "csv", ".tsv": "csv", ".ecsv": "ecsv", ".fits": "fits", ".fit": "fits",
             ".fts": "fits", ".vot": "votable", ".xml": "votable", ".votable": "votable"}
FORMATS = ("csv", "ecsv", "fits", "votable", "tycho2")


def detect_format(path: Path) -> str:
    """The format a file name says (``.gz`` stripped); ``tyc2.dat*`` is Tycho-2."""
    name = path.name.lower()
    if name.startswith("tyc2.dat"):
        return "tycho2"
    stem = name[:-3] if name.endswith(".gz") else name
    fmt = _SUFFIXES.get(Path(stem).suffix)
    if fmt is None:
        raise CatalogError(f"{path}: cannot tell the format from the name; give one of {', '.join(FORMATS)}")
    return fmt


def parse_columns(text: str | None) -> dict[str, str]:
    """``"id=ID,ra=RAJ2000,..."`` -> ``{"id": "ID", "ra": "RAJ2000", ...}`` (canonical keys checked)."""
    if not text:
        return {}
    out = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        key, value = key.strip().lower(), value.strip()
        if not sep or not value or key not in CANONICAL:
            raise CatalogError(f"column mapping {item.strip()!r}: use KEY=COLUMN with KEY one of {', '.join(CANONICAL)}")
        out[key] = value
    return out


def resolve_columns(available: list[str], mapping: dict[str, str], source: Path) -> dict[str, str]:
    """Canonical key -> the file's column name: the mapping given, else the Gaia archive's names.

    Names match case-insensitively; keys not mapped take the Gaia column of that name where the file
    has one. A mapped column that is missing is an error; ``ra``, ``dec`` and ``mag`` are required.
    """
    lower = {a.lower(): a for a in available}
    out = {}
    for key in CANONICAL:
        if key in mapping:
            col = lower.get(mapping[key].lower())
            if col is None:
                raise CatalogError(f"{source}: no column {mapping[key]!r} (for {key}); columns: {', '.join(available[:20])}")
            out[key] = col
        elif GAIA_COLUMNS[key] in lower:
            out[key] = lower[GAIA_COLUMNS[key]]
    for key in REQUIRED:
        if key not in out:
            raise CatalogError(f"{source}: no {key} column (columns: {', '.join(available[:20])}); "
                               f"map one with --columns {key}=NAME")
    return out


def _float(values) -> np.ndarray:
    """A column as float64 with missing values NaN (masked arrays, nulls)."""
    if np.ma.isMaskedArray(values):
        return np.ma.filled(values.astype(float), np.nan)
    return np.asarray(values, dtype=float)


def read_chunks(path: Path, fmt: str, mapping: dict[str, str], chunk_rows: int) -> Iterator[dict]:
    """Chunks of canonical columns from ``path`` (see the module docstring)."""
    if fmt == "csv":
        yield from _csv_chunks(path, mapping, chunk_rows)
    elif fmt == "fits":
        yield from _fits_chunks(path, mapping, chunk_rows)
    elif fmt in ("ecsv", "votable"):
        yield from _astropy_chunks(path, fmt, mapping, chunk_rows)
    elif fmt == "tycho2":
        yield from _tycho2_chunks(path, chunk_rows)
    else:
        raise CatalogError(f"{path}: unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")


def _csv_chunks(path: Path, mapping: dict[str, str], chunk_rows: int) -> Iterator[dict]:
    import pyarrow as pa
    from pyarrow import csv

    delimiter = "\t" if path.name.lower().removesuffix(".gz").endswith(".tsv") else ","
    parse = csv.ParseOptions(delimiter=delimiter)
    try:
        with csv.open_csv(path, read_options=csv.ReadOptions(block_size=1 << 20), parse_options=parse) as probe:
            schema = probe.schema
    except (pa.ArrowInvalid, OSError) as exc:
        raise CatalogError(f"{path}: not a readable CSV table ({str(exc).splitlines()[0]})") from None
    cols = resolve_columns(schema.names, mapping, path)
    # integer ids stay integers (a string column costs ~60 bytes a row as Python objects)
    int_ids = "id" in cols and pa.types.is_integer(schema.field(cols["id"]).type)
    types = {c: ((pa.int64() if int_ids else pa.string()) if k == "id" else pa.float64()) for k, c in cols.items()}
    convert = csv.ConvertOptions(include_columns=list(cols.values()), column_types=types,
                                 null_values=["", "null", "NULL", "NaN", "nan", "--"], strings_can_be_null=True)
    block = max(1 << 16, min(16 << 20, chunk_rows * 64))  # ~64 bytes a row, 16 MB at most: memory bounded
    try:
        for piece in _line_pieces(path, block):
            batch = csv.read_csv(pa.py_buffer(piece), parse_options=parse, convert_options=convert)
            yield {k: (batch.column(c).to_numpy() if k == "id" else
                       batch.column(c).to_numpy().astype(float)) for k, c in cols.items()}
    except pa.ArrowInvalid as exc:
        raise CatalogError(f"{path}: {str(exc).splitlines()[0]}") from None


def _line_pieces(path: Path, block: int, header_line: bool = True) -> Iterator[bytes]:
    """The file in pieces of about ``block`` bytes cut after a newline, each starting with the header
    line (``header_line``; else the file has none).

    pyarrow's streaming CSV reader keeps far more than a block alive (500 MB after 3e6 rows); a piece
    at a time is parsed with ``read_csv`` and freed. Compressed files (``.gz``) are read through
    ``pyarrow.input_stream``. Fields must not hold newlines (the archive's numeric tables do not).
    """
    import pyarrow as pa

    with pa.input_stream(str(path)) as f:
        first = f.read(block)
        cut = first.find(b"\n") + 1 if header_line else 0
        if header_line and cut == 0:
            yield first  # the header alone
            return
        header, rest = first[:cut], first[cut:]
        while True:
            more = f.read(block)
            data = rest + more
            if not more:
                if data.strip():
                    yield header + data
                return
            cut = data.rfind(b"\n") + 1
            if cut == 0:  # a line longer than the block: read on
                rest = data
                continue
            yield header + data[:cut]
            rest = data[cut:]


def _fits_chunks(path: Path, mapping: dict[str, str], chunk_rows: int) -> Iterator[dict]:
    from astropy.io import fits

    try:
        hdul = fits.open(path, memmap=True)
    except (OSError, ValueError) as exc:
        raise CatalogError(f"{path}: not a readable FITS file ({exc})") from None
    with hdul:
        tables = [h for h in hdul if isinstance(h, (fits.BinTableHDU, fits.TableHDU))]
        if not tables:
            raise CatalogError(f"{path}: no table extension in the FITS file")
        data = tables[0].data
        cols = resolve_columns(list(tables[0].columns.names), mapping, path)
        n = 0 if data is None else len(data)
        for start in range(0, n, chunk_rows):
            rows = data[start:start + chunk_rows]
            yield {k: (np.asarray(rows[c]) if k == "id" else _float(np.asarray(rows[c]))) for k, c in cols.items()}


def _astropy_chunks(path: Path, fmt: str, mapping: dict[str, str], chunk_rows: int) -> Iterator[dict]:
    import warnings

    from astropy.table import Table

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # unit strings astropy does not know (e.g. "mas.yr**-1")
            table = Table.read(path, format="ascii.ecsv" if fmt == "ecsv" else "votable")
    except Exception as exc:  # astropy raises many kinds for a malformed file
        raise CatalogError(f"{path}: not a readable {fmt} table ({str(exc).splitlines()[0][:200]})") from None
    cols = resolve_columns(list(table.colnames), mapping, path)
    for start in range(0, len(table), chunk_rows):
        part = table[start:start + chunk_rows]
        out = {}
        for k, c in cols.items():
            col = part[c]
            values = col.data if hasattr(col, "data") else np.asarray(col)
            if k == "id":
                out[k] = np.ma.filled(values, 0) if np.ma.isMaskedArray(values) else np.asarray(values)
            else:
                out[k] = _float(values)
        yield out


# Tycho-2 tyc2.dat (CDS I/259) fields, '|'-separated: 0 "TYC1 TYC2 TYC3", 1 pflag, 2 mRAdeg, 3 mDEdeg,
# 4 pmRA (mas/yr, times cos dec), 5 pmDE, ..., 17 BTmag, 19 VTmag, ..., 24 RAdeg, 25 DEdeg (observed).
TYCHO2_EPOCH_JYEAR = 2000.0


def _tycho2_chunks(path: Path, chunk_rows: int) -> Iterator[dict]:
    import pyarrow as pa
    from pyarrow import csv

    names = [f"f{i}" for i in range(32)]
    use = {"tyc": "f0", "mra": "f2", "mde": "f3", "pmra": "f4", "pmdec": "f5", "bt": "f17", "vt": "f19",
           "ora": "f24", "ode": "f25"}
    convert = csv.ConvertOptions(include_columns=list(use.values()), include_missing_columns=True,
                                 column_types={c: (pa.string() if k == "tyc" else pa.float64()) for k, c in use.items()},
                                 null_values=[""] + [" " * n for n in range(1, 16)], strings_can_be_null=True)
    read = csv.ReadOptions(column_names=names)
    try:
        for piece in _line_pieces(path, max(1 << 16, min(16 << 20, chunk_rows * 210)), header_line=False):
            batch = csv.read_csv(pa.py_buffer(piece), read_options=read, parse_options=csv.ParseOptions(delimiter="|"),
                                 convert_options=convert)
            col = {k: batch.column(c).to_numpy() for k, c in use.items()}
            mean = np.isfinite(col["mra"].astype(float))  # pflag X: no mean position, the observed one
            vt, bt = col["vt"].astype(float), col["bt"].astype(float)
            yield {"id": col["tyc"], "ra": np.where(mean, col["mra"], col["ora"]).astype(float),
                   "dec": np.where(mean, col["mde"], col["ode"]).astype(float),
                   "pmra": np.where(mean, col["pmra"], np.nan).astype(float),
                   "pmdec": np.where(mean, col["pmdec"], np.nan).astype(float),
                   "mag": np.where(np.isfinite(vt), vt, bt)}
    except pa.ArrowInvalid as exc:
        raise CatalogError(f"{path}: not a tyc2.dat file ({str(exc).splitlines()[0]})") from None


_GROUPS = re.compile(r"\d+")


def integer_ids(ids: np.ndarray, first_row: int) -> np.ndarray:
    """Catalog ids as int64: integers as they are; names with digit groups (Tycho-2 ``"1234 00567 1"``,
    ``"1234-567-1"``, UCAC4 ``"123-456789"``) as the groups joined with 6 digits each
    (``1234000567000001``); anything else as row numbers from ``first_row + 1``."""
    ids = np.asarray(ids)
    if ids.dtype.kind in "iu":
        return ids.astype(np.int64)
    if ids.dtype.kind == "f":  # an integer column with empty values comes as float
        if np.all(np.isfinite(ids)) and np.all(ids == np.round(ids)):
            return ids.astype(np.int64)
        return np.arange(first_row + 1, first_row + len(ids) + 1, dtype=np.int64)
    try:
        return np.asarray(ids, dtype=np.int64)
    except (ValueError, TypeError, OverflowError):
        pass
    out = np.empty(len(ids), np.int64)
    for i, text in enumerate(ids):
        groups = _GROUPS.findall(str(text)) if text is not None else []
        if not groups or len(groups) > 3 or any(len(g) > 6 for g in groups[1:]) or len(groups[0]) > 6:
            return np.arange(first_row + 1, first_row + len(ids) + 1, dtype=np.int64)
        value = 0
        for g in groups:
            value = value * 1_000_000 + int(g)
        out[i] = value
    return out
