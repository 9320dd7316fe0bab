"""Campaign tables as CSV and Parquet, with units.

A column's unit is in its name (``xi_arcsec``, ``lat_deg``, ``span_h``) and, in Parquet, also in the
field's metadata (``unit``) and in the schema's ``dzc.units`` entry (JSON), so that a reader of either
file knows what each number means. Three tables: ``nights`` (one row per station-night), ``cycles``
(one per cycle, used or rejected, with the reason) and ``frames`` (one per frame's plumb line).
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from ..atomic import atomic_write_text, atomic_write_with

__all__ = ["UNITS", "cycle_rows", "frame_rows", "night_rows", "unit_of", "write_table"]

#: Unit of a column from its name's suffix.
UNITS = {"_deg": "deg", "_arcsec": "arcsec", "_h": "h", "_utc": "UTC (ISO 8601)", "_s": "s"}

NIGHT_COLUMNS = ["station", "night", "n_cycles", "n_rejected", "lat_deg", "lon_deg", "lat_sigma_arcsec",
                 "lon_sigma_arcsec", "xi_arcsec", "eta_arcsec", "xi_sigma_arcsec", "eta_sigma_arcsec",
                 "between_cycle_north_arcsec", "between_cycle_east_arcsec", "first_utc", "last_utc", "span_h"]
CYCLE_COLUMNS = ["station", "night", "manifest", "mid_utc", "used", "reason", "quality", "lat_deg", "lon_deg",
                 "lat_sigma_arcsec", "east_sigma_arcsec", "xi_arcsec", "eta_arcsec", "xi_sigma_arcsec",
                 "eta_sigma_arcsec"]
FRAME_COLUMNS = ["station", "night", "manifest", "mid_utc", "used", "lat_deg", "lon_deg", "xi_arcsec", "eta_arcsec"]


def unit_of(column: str) -> str:
    """The unit a column's name states ('' for counts, names and flags)."""
    for suffix, unit in UNITS.items():
        if column.endswith(suffix):
            return unit
    return ""


def _clean(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def night_rows(nights) -> list[dict]:
    """One row per :class:`dzc.nights.NightResult`."""
    rows = []
    for n in nights:
        d = n.to_document()
        d["n_rejected"] = len(d["rejected_cycles"])
        rows.append({c: _clean(d.get(c)) for c in NIGHT_COLUMNS})
    return rows


def cycle_rows(nights) -> list[dict]:
    """One row per cycle of every night, in time order, with why a rejected one was left out."""
    rows = []
    for n in nights:
        why = dict(n.rejected)
        for c, used in zip(n.cycles, n.used):
            rows.append({"station": n.station, "night": n.night, "manifest": c.manifest, "mid_utc": c.mid_utc,
                         "used": bool(used), "reason": why.get(c.manifest), "quality": c.quality,
                         **{k: _clean(getattr(c, k)) for k in CYCLE_COLUMNS[7:]}})
    return rows


def frame_rows(nights) -> list[dict]:
    """One row per frame of every cycle: the frame's own plumb line (tilt-corrected zenith)."""
    return [{"station": n.station, "night": n.night, "manifest": c.manifest, "mid_utc": f.mid_utc, "used": f.used,
             "lat_deg": f.lat_deg, "lon_deg": f.lon_deg, "xi_arcsec": f.xi_arcsec, "eta_arcsec": f.eta_arcsec}
            for n in nights for c in n.cycles for f in c.frames]


def write_table(rows: list[dict], columns: list[str], base: Path) -> list[Path]:
    """``base.csv`` and ``base.parquet`` of ``rows`` (atomically); returns both paths."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow(["" if r.get(c) is None else (repr(r[c]) if isinstance(r[c], float) else r[c]) for c in columns])
    csv_path = atomic_write_text(base.with_suffix(".csv"), buf.getvalue())

    import pyarrow as pa
    import pyarrow.parquet as pq

    fields = []
    for c in columns:
        values = [r.get(c) for r in rows]
        kind = (pa.bool_() if c == "used" else pa.int64() if c.startswith("n_")
                else pa.float64() if unit_of(c) not in ("", UNITS["_utc"]) else pa.string())
        meta = {"unit": unit_of(c)} if unit_of(c) else None
        fields.append((pa.field(c, kind, metadata=meta), values))
    schema = pa.schema([f for f, _ in fields],
                       metadata={"dzc.units": json.dumps({c: unit_of(c) for c in columns if unit_of(c)})})
    table = pa.Table.from_arrays([pa.array(v, type=f.type) for f, v in fields], schema=schema)
    pq_path = atomic_write_with(base.with_suffix(".parquet"), lambda fh: pq.write_table(table, fh))
    return [csv_path, pq_path]
