"""A separate inclinometer log (CSV): readings (m, n) at mid-exposure by linear interpolation.

Some cameras write the tilt into the FITS headers; others log the
inclinometer on its own clock into a CSV file.  :class:`TiltLog` reads such
logs (the format is the profile's ``[tilt_log]`` section,
:class:`dzc.io.instrument.TiltLogFormat`) and gives the readings at a frame's
mid-exposure, interpolating linearly between the two samples around it.  A
mid-exposure before the first or after the last sample, or between two
samples farther apart than ``max_step_s``, is an error: no extrapolation.
"""

from __future__ import annotations

import csv
import datetime as _dt
import glob
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .instrument import TILT_UNITS_ARCSEC, TiltLogFormat

__all__ = ["TiltLog", "load_tilt_log"]


@dataclass(frozen=True)
class TiltLog:
    """Samples of a tilt log, sorted by time.

    Attributes
    ----------
    files : tuple of Path
        The CSV files read.
    ref_utc : str
        ISO UTC of ``t_s == 0``.
    t_s : numpy.ndarray
        Sample times, SI seconds after ``ref_utc`` (leap seconds honoured).
    m_arcsec, n_arcsec : numpy.ndarray
        Readings in arcsec.
    max_step_s : float
        Largest sample spacing that may be interpolated across.
    """

    files: tuple[Path, ...]
    ref_utc: str
    t_s: np.ndarray
    m_arcsec: np.ndarray
    n_arcsec: np.ndarray
    max_step_s: float

    def at(self, mid_utc: str, frame: str | os.PathLike) -> tuple[float, float]:
        """Readings (m, n) in arcsec at ``mid_utc``, interpolated linearly.

        Raises
        ------
        InputError
            Naming the frame and the log when the instant is outside the log or in a gap.
        """
        from astropy.time import Time

        t = float((Time(mid_utc, format="isot", scale="utc") - Time(self.ref_utc, format="isot", scale="utc")).sec)
        logs = ", ".join(p.name for p in self.files)
        if not self.t_s[0] <= t <= self.t_s[-1]:
            raise InputError(frame, f"mid-exposure {mid_utc} lies outside the tilt log {logs} "
                             f"({_iso(self.ref_utc, self.t_s[0])} .. {_iso(self.ref_utc, self.t_s[-1])})")
        k = int(np.searchsorted(self.t_s, t, side="right"))
        k = min(max(k, 1), len(self.t_s) - 1)
        step = self.t_s[k] - self.t_s[k - 1]
        if step > self.max_step_s:
            raise InputError(frame, f"mid-exposure {mid_utc} falls in a {step:.1f} s gap of the tilt log {logs} "
                             f"(tilt_log.max_step_s = {self.max_step_s:g})")
        return (float(np.interp(t, self.t_s, self.m_arcsec)), float(np.interp(t, self.t_s, self.n_arcsec)))


def _iso(ref_utc: str, seconds: float) -> str:
    from astropy.time import Time, TimeDelta

    t = Time(ref_utc, format="isot", scale="utc") + TimeDelta(seconds, format="sec")
    t.precision = 6
    return t.isot


def _parse_times(values: list[str], fmt: str):
    from astropy.time import Time

    if fmt == "iso":
        return Time([v.strip().rstrip("Z").replace(" ", "T") for v in values], format="isot", scale="utc")
    if fmt in ("mjd", "unix"):
        return Time(np.array([float(v) for v in values]), format=fmt, scale="utc")
    return Time([_dt.datetime.strptime(v.strip(), fmt) for v in values], scale="utc")


def _times(values: list[str], fmt: str, path: Path, column: str, first_line: int):
    """Parse a column of times into an astropy Time (UTC); errors name the line."""
    try:
        return _parse_times(values, fmt)
    except ValueError:
        pass
    for i, v in enumerate(values):  # the slow way, to name the line
        try:
            _parse_times([v], fmt)
        except ValueError:
            raise InputError(path, f"line {first_line + i}: {v[:40]!r} is not a time in format {fmt!r}", column) from None
    raise InputError(path, f"times not readable in format {fmt!r}", column)


def _read_one(path: Path, fmt: TiltLogFormat) -> tuple[list[str], np.ndarray, np.ndarray]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read the tilt log ({getattr(exc, 'strerror', None) or exc})") from None
    reader = csv.DictReader(text.splitlines(), delimiter=fmt.delimiter)
    columns = [c.strip() for c in (reader.fieldnames or [])]
    reader.fieldnames = columns
    for col in (fmt.time_column, fmt.m_column, fmt.n_column):
        if col not in columns:
            raise InputError(path, f"no column {col!r} (columns: {', '.join(columns) or 'none'})")
    times, m, n = [], [], []
    scale = TILT_UNITS_ARCSEC[fmt.unit]
    for line, row in enumerate(reader, start=2):
        if not any((v or "").strip() for v in row.values()):
            continue  # blank line
        times.append(row[fmt.time_column] or "")
        for col, out in ((fmt.m_column, m), (fmt.n_column, n)):
            try:
                value = float(row[col])
            except (TypeError, ValueError):
                value = float("nan")
            if not np.isfinite(value):
                raise InputError(path, f"line {line}: {str(row[col])[:40]!r} is not a number", col)
            out.append(value * scale)
    if not times:
        raise InputError(path, "the tilt log has no samples")
    return times, np.array(m), np.array(n)


def load_tilt_log(fmt: TiltLogFormat, folder: str | os.PathLike) -> TiltLog:
    """Read every file matching ``fmt.path`` (a glob, relative to ``folder`` unless absolute).

    Raises
    ------
    InputError
        No file matches, a column is missing, a value is unreadable, two samples share a time.
    """
    pattern = fmt.path if os.path.isabs(fmt.path) else os.path.join(os.fspath(folder), fmt.path)
    files = tuple(Path(p) for p in sorted(glob.glob(pattern)))
    if not files:
        raise InputError(pattern, "no tilt log matches this path (profile tilt_log.path)")
    chunks = []
    for path in files:
        times, m, n = _read_one(path, fmt)
        t = _times(times, fmt.time_format, path, fmt.time_column, 2)
        chunks.append((t, m, n))
    ref = chunks[0][0][0]
    ref.precision = 6
    t_s = np.concatenate([(t - ref).sec for t, _, _ in chunks])
    m = np.concatenate([c[1] for c in chunks])
    n = np.concatenate([c[2] for c in chunks])
    order = np.argsort(t_s, kind="stable")
    t_s, m, n = t_s[order], m[order], n[order]
    if np.any(np.diff(t_s) <= 0):
        k = int(np.argmax(np.diff(t_s) <= 0))
        raise InputError(files[0] if len(files) == 1 else pattern,
                         f"two samples at the same time {_iso(ref.isot, t_s[k])}")
    return TiltLog(files, ref.isot, t_s, m, n, fmt.max_step_s)
