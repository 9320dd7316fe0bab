"""Earth orientation (UT1-UTC, polar motion) and leap seconds from a binary cache.

astropy reads its bundled IERS tables (``astropy-iers-data``: the IERS-A
``finals2000A.all`` with the IERS-B ``eopc04`` values substituted, as
``astropy.utils.iers.IERS_Auto`` combines them) from text on first use in every
process, about a second. dzc asks astropy once, keeps the combined daily values
and the leap-second table (``Leap_Second.dat``) as one ``.npz`` under the catalog
cache directory (:func:`dzc.catalog.cache_dir`), and later loads it in about a
millisecond. The file name carries the CRC-32 of the arrays (a damaged file is
rebuilt) and a key made of the astropy-iers-data version and the size and
modification time of its data files and of astropy's ``iers.py`` (a new
astropy-iers-data or astropy rebuilds the cache).

The lookup is astropy's own: linear interpolation in the daily values, the
leap-second jump taken out of UT1-UTC differences, the source status per row
(``IERS_B`` 0, ``IERS_A`` 1, prediction 2, before / beyond the table -1 / -2);
see ``astropy.utils.iers.IERS._interpolate``. Nothing is downloaded.
"""

from __future__ import annotations

import importlib.util
import os
import time
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .atomic import atomic_write_with
from .catalog import cache_dir

_CACHE_FORMAT = 1
_MJD_ZERO = 2400000.5

#: Status values of astropy.utils.iers.
FROM_IERS_B, FROM_IERS_A, FROM_IERS_A_PREDICTION = 0, 1, 2
TIME_BEFORE_IERS_RANGE, TIME_BEYOND_IERS_RANGE = -1, -2

_EOP_KEYS = ("mjd", "ut1_utc_s", "pm_x_arcsec", "pm_y_arcsec", "ut1_status", "pm_status")
_LEAP_DTYPE = np.dtype([("year", "i4"), ("month", "i4"), ("tai_utc", "f8")])


@dataclass(frozen=True)
class EarthOrientation:
    """Daily Earth orientation values and the leap-second table.

    Attributes
    ----------
    mjd : ndarray
        UTC MJD of the daily rows (ascending).
    ut1_utc_s : ndarray
        UT1 - UTC (s).
    pm_x_arcsec, pm_y_arcsec : ndarray
        Polar motion (arcsec).
    ut1_status, pm_status : ndarray
        Source of each row (``FROM_IERS_B``, ``FROM_IERS_A``, ``FROM_IERS_A_PREDICTION``).
    leap_seconds : ndarray
        ``year``, ``month``, ``tai_utc`` (s) from ``Leap_Second.dat``.
    """

    mjd: np.ndarray
    ut1_utc_s: np.ndarray
    pm_x_arcsec: np.ndarray
    pm_y_arcsec: np.ndarray
    ut1_status: np.ndarray
    pm_status: np.ndarray
    leap_seconds: np.ndarray

    def _rows(self, utc1, utc2) -> tuple[np.ndarray, ...]:
        """astropy's ``IERS._interpolate`` set-up: the rows about two-part UTC JDs and the weight.

        Returns the index ``i`` (``self.mjd[i-1] <= mjd < self.mjd[i]``), the rows ``i0``, ``i1`` clipped
        to the table and the fraction ``(mjd - mjd_0 + utc) / (mjd_1 - mjd_0)``.
        """
        jd1, jd2 = np.atleast_1d(np.asarray(utc1, float)), np.atleast_1d(np.asarray(utc2, float))
        mjd = np.floor(jd1 - _MJD_ZERO + jd2)
        utc = jd1 - (_MJD_ZERO + mjd) + jd2
        i = np.searchsorted(self.mjd, mjd, side="right")
        i1 = np.clip(i, 1, len(self.mjd) - 1)
        i0 = i1 - 1
        mjd_0 = self.mjd[i0]
        return i, i0, i1, (mjd - mjd_0 + utc) / (self.mjd[i1] - mjd_0)

    def _column(self, rows: tuple[np.ndarray, ...], values: np.ndarray, ut1: bool = False) -> np.ndarray:
        """One column linearly interpolated, the last values held outside the table (as astropy does)."""
        i, i0, i1, w = rows
        val_0 = values[i0]
        d_val = values[i1] - val_0
        if ut1:
            d_val = d_val - np.round(d_val)  # a leap second between the two rows
        val = val_0 + w * d_val
        val[i == 0] = values[0]
        val[i == len(self.mjd)] = values[-1]
        return val

    def _status(self, rows: tuple[np.ndarray, ...], source: np.ndarray) -> np.ndarray:
        i, _i0, i1, _w = rows
        status = source[i1].astype(int)
        status[i == 0] = TIME_BEFORE_IERS_RANGE
        status[i == len(self.mjd)] = TIME_BEYOND_IERS_RANGE
        return status

    def ut1_utc(self, utc1, utc2) -> tuple[np.ndarray, np.ndarray]:
        """UT1 - UTC (s) and its status at two-part UTC Julian dates (arrays)."""
        rows = self._rows(utc1, utc2)
        return self._column(rows, self.ut1_utc_s, ut1=True), self._status(rows, self.ut1_status)

    def pm_xy(self, utc1, utc2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Polar motion x, y (arcsec) and its status at two-part UTC Julian dates (arrays)."""
        rows = self._rows(utc1, utc2)
        return self._column(rows, self.pm_x_arcsec), self._column(rows, self.pm_y_arcsec), \
            self._status(rows, self.pm_status)

    def at(self, utc1, utc2) -> tuple[np.ndarray, ...]:
        """``(ut1_utc_s, ut1_status, pm_x_arcsec, pm_y_arcsec, pm_status)`` in one look-up."""
        rows = self._rows(utc1, utc2)
        return (self._column(rows, self.ut1_utc_s, ut1=True), self._status(rows, self.ut1_status),
                self._column(rows, self.pm_x_arcsec), self._column(rows, self.pm_y_arcsec),
                self._status(rows, self.pm_status))

    def range_text(self) -> str:
        """``covers YYYY-MM-DD to YYYY-MM-DD``: the dates of the first and last rows."""
        import erfa

        dates = []
        for mjd in (self.mjd[0], self.mjd[-1]):
            y, m, d, _ = erfa.jd2cal(_MJD_ZERO, float(mjd))
            dates.append(f"{int(y):04d}-{int(m):02d}-{int(d):02d}")
        return f"covers {dates[0]} to {dates[1]}"


# --------------------------------------------------------------------------- sources
def _source_files() -> list[Path]:
    """The astropy-iers-data files and astropy's ``iers.py`` (found without importing astropy)."""
    import astropy_iers_data as aid

    files = [Path(aid.IERS_A_FILE), Path(aid.IERS_B_FILE), Path(aid.IERS_LEAP_SECOND_FILE)]
    spec = importlib.util.find_spec("astropy")
    if spec is not None and spec.origin:
        files.append(Path(spec.origin).parent / "utils" / "iers" / "iers.py")
    return files


def cache_key() -> str:
    """Key of the cache: astropy-iers-data version, size and mtime of its files and of astropy's iers.py."""
    import astropy_iers_data as aid

    h = zlib.crc32(str(aid.__version__).encode())
    for path in _source_files():
        st = path.stat()
        h = zlib.crc32(f"{path.name}:{st.st_size}:{st.st_mtime_ns}".encode(), h)
    return f"{h:08x}"


def parse_leap_seconds(path: str | os.PathLike) -> np.ndarray:
    """The rows of an IERS ``Leap_Second.dat`` (MJD, day, month, year, TAI-UTC) as ``year, month, tai_utc``."""
    rows = []
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) == 5 and not line.lstrip().startswith("#"):
            rows.append((int(parts[3]), int(parts[2]), float(parts[4])))
    if not rows:
        from .errors import DzcError

        raise DzcError(f"{path}: no leap seconds found")
    return np.array(rows, dtype=_LEAP_DTYPE)


def read_astropy_tables() -> EarthOrientation:
    """Earth orientation as astropy combines its bundled tables (the slow text parse, ~1 s)."""
    import astropy_iers_data as aid
    from astropy.utils import iers

    with iers.conf.set_temp("auto_download", False), iers.conf.set_temp("auto_max_age", None):
        table = iers.IERS_Auto.read(file=aid.IERS_A_FILE)
        n = len(table)
        rows = np.arange(n)
        eop = EarthOrientation(
            mjd=np.asarray(table["MJD"].to_value("d"), float),
            ut1_utc_s=np.asarray(table["UT1_UTC"].to_value("s"), float),
            pm_x_arcsec=np.asarray(table["PM_x"].to_value("arcsec"), float),
            pm_y_arcsec=np.asarray(table["PM_y"].to_value("arcsec"), float),
            ut1_status=np.asarray(table.ut1_utc_source(rows), np.int8),
            pm_status=np.asarray(table.pm_source(rows), np.int8),
            leap_seconds=parse_leap_seconds(aid.IERS_LEAP_SECOND_FILE),
        )
    return eop


# --------------------------------------------------------------------------- cache
def _arrays(eop: EarthOrientation) -> dict[str, np.ndarray]:
    out = {k: np.ascontiguousarray(getattr(eop, k)) for k in _EOP_KEYS}
    out["leap_seconds"] = np.ascontiguousarray(eop.leap_seconds)
    return out


def _checksum(arrays: dict[str, np.ndarray]) -> int:
    h = 0
    for key in (*_EOP_KEYS, "leap_seconds"):
        h = zlib.crc32(arrays[key].view(np.uint8), h)
    return h


def _read_cached(path: Path) -> EarthOrientation | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in (*_EOP_KEYS, "leap_seconds")}
    except Exception:  # unreadable, truncated, not a zip (BadZipFile), a member missing: rebuilt
        return None
    n = len(arrays["mjd"])
    if n < 2 or any(arrays[k].shape != (n,) for k in _EOP_KEYS) or arrays["leap_seconds"].dtype != _LEAP_DTYPE:
        return None
    if f"{_checksum(arrays):08x}" != path.stem.rsplit("-", 1)[-1]:
        return None
    return EarthOrientation(**arrays)


def _write_cache(path: Path, eop: EarthOrientation) -> None:
    """Write atomically (temporary file, then rename); a read-only cache directory works uncached."""
    try:
        atomic_write_with(path, lambda fh: np.savez(fh, **_arrays(eop)))
    except OSError:
        pass


def _remove(paths) -> None:
    for p in paths:
        try:
            p.unlink()
        except OSError:
            pass


def load_earth_orientation(rebuild: bool = False) -> EarthOrientation:
    """The Earth orientation tables: from the cache (~1 ms), else from astropy and cached.

    Parameters
    ----------
    rebuild : bool
        Ignore (and replace) an existing cache file.

    Returns
    -------
    EarthOrientation
    """
    folder = cache_dir()
    stem = f"eop-v{_CACHE_FORMAT}-{cache_key()}"
    try:
        candidates = sorted(folder.glob(f"{stem}-*.npz"))
    except OSError:
        candidates = []
    if not rebuild:
        for path in candidates:
            eop = _read_cached(path)
            if eop is not None:
                return eop
    _remove(candidates)
    try:  # temporaries of writes killed midway (files of other keys stay: another environment may use them)
        _remove(p for p in folder.glob(".eop-v*.tmp") if time.time() - p.stat().st_mtime > 600.0)
    except OSError:
        pass
    eop = read_astropy_tables()
    _write_cache(folder / f"{stem}-{_checksum(_arrays(eop)):08x}.npz", eop)
    return eop


@lru_cache(maxsize=1)
def earth_orientation() -> EarthOrientation:
    """The process's Earth orientation tables (loaded once), with ERFA's leap seconds brought up to date.

    If ``Leap_Second.dat`` lists a leap second that ERFA's built-in table lacks, ERFA's table is
    extended with it (what ``astropy.time.update_leap_seconds`` does).
    """
    eop = load_earth_orientation()
    _update_erfa_leap_seconds(eop.leap_seconds)
    return eop


def _update_erfa_leap_seconds(leap: np.ndarray) -> None:
    import erfa

    builtin = erfa.leap_seconds.get()
    last = (int(builtin["year"][-1]), int(builtin["month"][-1]))
    if (int(leap["year"][-1]), int(leap["month"][-1])) > last:
        erfa.leap_seconds.update(leap)


def tai_minus_utc_s(utc1: float, utc2: float) -> float:
    """TAI - UTC (s) at a two-part UTC quasi-JD, from ERFA's (up to date) leap-second table.

    During a leap second (23:59:60) the old value still holds; it changes at 00:00:00 of the next day.
    """
    import erfa

    earth_orientation()
    iy, im, iday, fd = erfa.jd2cal(utc1, utc2)
    return float(erfa.dat(iy, im, iday, fd))


# --------------------------------------------------------------------------- UTC without astropy.time
def utc_isot(utc1: float, utc2: float, precision: int = 6) -> str:
    """``YYYY-MM-DDTHH:MM:SS.ffffff`` of a two-part UTC quasi-JD, as astropy's ``Time.isot`` writes it."""
    import erfa

    iy, im, iday, ihmsf = erfa.d2dtf("UTC", precision, utc1, utc2)
    h, m, s, f = (int(v) for v in (ihmsf["h"], ihmsf["m"], ihmsf["s"], ihmsf["f"]))
    frac = f".{f:0{precision}d}" if precision > 0 else ""
    return f"{int(iy):04d}-{int(im):02d}-{int(iday):02d}T{h:02d}:{m:02d}:{s:02d}{frac}"


def utc_add_seconds(utc1: float, utc2: float, seconds: float) -> tuple[float, float]:
    """``utc + seconds`` of elapsed (SI, leap seconds honoured) time, through TAI as astropy does it."""
    import erfa

    tai1, tai2 = erfa.utctai(utc1, utc2)
    return tuple(float(v) for v in erfa.taiutc(tai1, tai2 + seconds / 86400.0))
