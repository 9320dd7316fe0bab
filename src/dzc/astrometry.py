"""Observed (topocentric apparent) places with ERFA, time and Earth orientation.

The chain for catalog stars at one site and one UTC instant:

1. space motion from the catalog epoch to the date (``erfa.pmsafe``: proper
   motion and parallax, radial velocity taken as 0);
2. star-independent parameters (``erfa.apco13``'s steps, those of the instant alone once per
   instant): precession-nutation, Earth position and velocity (annual aberration, parallax),
   light deflection, Earth rotation with UT1-UTC, polar motion, diurnal aberration; no
   refraction (pressure 0);
3. ``erfa.atciq`` (ICRS -> CIRS) and ``erfa.atioq`` (CIRS -> observed).

Earth orientation (UT1-UTC, polar motion) comes from astropy's bundled IERS
tables (``astropy-iers-data``), cached in binary by :mod:`dzc.eop`; nothing is downloaded.

Local frame: ENU unit vectors, x east, y north, z up (the plumb line of the
given astronomical latitude and longitude).
"""

from __future__ import annotations

import re
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache

import erfa
import numpy as np

from .errors import DzcError
from .units import ARCSEC, MAS


class TimeError(DzcError, ValueError):
    """A time string could not be understood or lies outside the IERS tables."""


@dataclass(frozen=True)
class Site:
    """A station: astronomical (or trial) latitude and longitude, height.

    Attributes
    ----------
    lat_rad, lon_rad : float
        Latitude north positive, longitude east positive (radians).
    height_m : float
        Height above the ellipsoid (metres).
    """

    lat_rad: float
    lon_rad: float
    height_m: float = 0.0

    @classmethod
    def from_deg(cls, lat_deg: float, lon_deg: float, height_m: float = 0.0) -> "Site":
        return cls(float(np.deg2rad(lat_deg)), float(np.deg2rad(lon_deg)), float(height_m))

    @property
    def lat_deg(self) -> float:
        return float(np.rad2deg(self.lat_rad))

    @property
    def lon_deg(self) -> float:
        return float(np.rad2deg(self.lon_rad))


@dataclass(frozen=True)
class Instant:
    """A UTC instant as an ERFA two-part quasi-JD with its Earth orientation.

    Attributes
    ----------
    utc1, utc2 : float
        Two-part UTC quasi Julian date (ERFA convention).
    dut1_s : float
        UT1 - UTC in seconds.
    xp_rad, yp_rad : float
        Polar motion (radians).
    jyear : float
        Julian epoch (TT) of the instant, for proper motion.
    """

    utc1: float
    utc2: float
    dut1_s: float
    xp_rad: float
    yp_rad: float
    jyear: float


@contextmanager
def _offline_iers():
    """astropy's IERS tables offline (the bundled ``astropy-iers-data``), for this block only.

    ``set_temp`` restores the caller's settings afterwards: importing or running dzc never changes
    astropy's configuration for the rest of the process.
    """
    from astropy.utils import iers

    with iers.conf.set_temp("auto_download", False), iers.conf.set_temp("auto_max_age", None):
        yield iers


@lru_cache(maxsize=256)
def instant_from_iso(time_utc: str, use_polar_motion: bool = True, use_dut1: bool = True) -> Instant:
    """Parse an ISO 8601 UTC string and look up its Earth orientation offline.

    Earth orientation comes from :mod:`dzc.eop` (astropy's bundled IERS tables, cached in binary), or
    from astropy itself where the caller has set ``astropy.utils.iers.earth_orientation_table``.

    Raises
    ------
    TimeError
        For an unparsable string or an instant outside the bundled IERS tables.
    """
    try:
        utc1, utc2 = utc_jd(time_utc)
    except ValueError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "unparsable"
        raise TimeError(f"time_utc {str(time_utc)[:60]!r} is not ISO 8601 UTC ({first})") from None
    dut1, xp_rad, yp_rad = _earth_orientation(time_utc, float(utc1), float(utc2))
    tai1, tai2 = erfa.utctai(utc1, utc2)
    tt1, tt2 = erfa.taitt(tai1, tai2)
    jyear = float(erfa.epj(tt1, tt2))
    return Instant(
        utc1=float(utc1),
        utc2=float(utc2),
        dut1_s=dut1 if use_dut1 else 0.0,
        xp_rad=xp_rad if use_polar_motion else 0.0,
        yp_rad=yp_rad if use_polar_motion else 0.0,
        jyear=jyear,
    )


_ISO_UTC = re.compile(r"(\d{4})-(\d\d)-(\d\d)T(\d\d):(\d\d):(\d\d(?:\.\d*)?)")


def utc_jd(time_utc) -> tuple[float, float]:
    """Two-part UTC quasi-JD (``erfa.dtf2d``) of an ISO 8601 UTC string; ValueError if not one.

    ``YYYY-MM-DDTHH:MM:SS[.fff]`` (seconds below 60) is read here; anything else (leap seconds, other
    forms, invalid dates, garbage) is left to astropy's ``isot`` parser, which accepts or words the error.
    """
    text = str(time_utc).replace("Z", "")
    m = _ISO_UTC.fullmatch(text)
    if m and float(m.group(6)) < 60.0:
        try:
            return erfa.dtf2d("UTC", *(int(g) for g in m.groups()[:5]), float(m.group(6)))
        except ValueError:
            pass  # an invalid date: astropy words the error
    from astropy.time import Time

    return erfa.dtf2d("UTC", *_calendar(Time(text, format="isot", scale="utc")))


def _earth_orientation(time_utc: str, utc1: float, utc2: float) -> tuple[float, float, float]:
    """UT1-UTC (s) and polar motion (rad) at a two-part UTC JD; TimeError outside the tables."""
    import sys

    iers_mod = sys.modules.get("astropy.utils.iers")
    if iers_mod is not None and getattr(iers_mod.earth_orientation_table, "_value", None) is not None:
        return _earth_orientation_astropy(time_utc, utc1, utc2)  # the caller chose a table
    from .eop import earth_orientation

    eop = earth_orientation()
    dut1, status, xp, yp, pm_status = eop.at(utc1, utc2)
    if int(np.min(status)) < 0 or int(np.min(pm_status)) < 0:
        raise TimeError(f"time_utc {time_utc!r} lies outside the bundled IERS tables "
                        f"(astropy-iers-data {eop.range_text()})")
    if not np.isfinite(dut1[0]):
        raise TimeError(f"time_utc {time_utc!r}: no UT1-UTC in the bundled IERS tables")
    return float(dut1[0]), float(xp[0]) * ARCSEC, float(yp[0]) * ARCSEC


def _earth_orientation_astropy(time_utc: str, utc1: float, utc2: float) -> tuple[float, float, float]:
    """:func:`_earth_orientation` through astropy's current ``earth_orientation_table``."""
    from astropy.time import Time

    t = Time(utc1, utc2, format="jd", scale="utc")
    with _offline_iers() as iers:
        table = iers.earth_orientation_table.get()
        try:
            ut1_utc, status = table.ut1_utc(t, return_status=True)
            xp, yp, pm_status = table.pm_xy(t, return_status=True)
            dut1 = float(ut1_utc.to_value("s"))
            xp_rad, yp_rad = float(xp.to_value("rad")), float(yp.to_value("rad"))
        except (IndexError, ValueError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else "lookup failed"
            raise TimeError(f"time_utc {time_utc!r} lies outside the bundled IERS tables ({first})") from None
    if int(np.min(status)) < 0 or int(np.min(pm_status)) < 0:
        raise TimeError(f"time_utc {time_utc!r} lies outside the bundled IERS tables "
                        f"(astropy-iers-data {_iers_range(table)})")
    if not np.isfinite(dut1):
        raise TimeError(f"time_utc {time_utc!r}: no UT1-UTC in the bundled IERS tables")
    return dut1, xp_rad, yp_rad


def _iers_range(table) -> str:
    mjd = np.asarray(table["MJD"].value if hasattr(table["MJD"], "value") else table["MJD"], float)
    from astropy.time import Time

    return f"covers {Time(mjd.min(), format='mjd').iso[:10]} to {Time(mjd.max(), format='mjd').iso[:10]}"


def _calendar(t) -> tuple[int, int, int, int, int, float]:
    ymdhms = t.ymdhms
    return (
        int(ymdhms["year"]),
        int(ymdhms["month"]),
        int(ymdhms["day"]),
        int(ymdhms["hour"]),
        int(ymdhms["minute"]),
        float(ymdhms["second"]),
    )


def seconds_between(time_a_utc: str, time_b_utc: str) -> float:
    """Elapsed SI seconds from ``time_a_utc`` to ``time_b_utc`` (leap seconds honoured)."""
    a, b = instant_from_iso(time_a_utc), instant_from_iso(time_b_utc)
    ta = erfa.utctai(a.utc1, a.utc2)
    tb = erfa.utctai(b.utc1, b.utc2)
    return float(((tb[0] - ta[0]) + (tb[1] - ta[1])) * 86400.0)


@dataclass(frozen=True)
class Corrections:
    """Switches for the terms of the observed-place chain (all on by default).

    Turning one off is how tests pin the sign of each correction.
    """

    polar_motion: bool = True
    diurnal_aberration: bool = True
    dut1: bool = True


def astrom_for(instant: Instant, site: Site, corrections: Corrections = Corrections()):
    """Star-independent ERFA parameters (``eraASTROM``) for a site and instant, no refraction.

    What ``erfa.apco13`` returns, computed as it does (``eraApco13`` is these same ERFA calls), with the
    part that depends on the instant alone (:func:`_instant_part`: Earth's ephemeris, precession-nutation,
    the Earth rotation angle) computed once per instant: a station fit asks for the same frames at
    several trial sites, and that part is ~95 % of the work.
    """
    xp = instant.xp_rad if corrections.polar_motion else 0.0
    yp = instant.yp_rad if corrections.polar_motion else 0.0
    dut1 = instant.dut1_s if corrections.dut1 else 0.0
    tt1, tt2, ebpv, ehp, x, y, s, theta, sp = _instant_part(instant.utc1, instant.utc2, dut1)
    refa, refb = _NO_REFRACTION
    astrom = erfa.apco(tt1, tt2, ebpv, ehp, x, y, s, theta, site.lon_rad, site.lat_rad, site.height_m,
                       xp, yp, sp, refa, refb)
    if not corrections.diurnal_aberration:
        astrom = _without_diurnal_aberration(astrom, instant, site, xp, yp, dut1)
    return astrom


#: ``erfa.refco`` at pressure 0 (no refraction), as ``astrom_for`` passes it to ``erfa.apco13``'s steps
_NO_REFRACTION = tuple(float(v) for v in erfa.refco(0.0, 0.0, 0.0, 0.55))


@lru_cache(maxsize=4096)
def _instant_part(utc1: float, utc2: float, dut1: float):
    """``eraApco13``'s steps before ``eraApco`` (which alone needs the site): TT, the Earth's barycentric
    position-velocity and heliocentric position (``epv00``), the CIP X, Y (``pnm06a``), the CIO locator s,
    the Earth rotation angle (UT1) and the TIO locator s'."""
    tai1, tai2 = erfa.utctai(utc1, utc2)
    tt1, tt2 = erfa.taitt(tai1, tai2)
    ut11, ut12 = erfa.utcut1(utc1, utc2, dut1)
    ehpv, ebpv = erfa.epv00(tt1, tt2)
    x, y = erfa.bpn2xy(erfa.pnm06a(tt1, tt2))
    s = erfa.s06(tt1, tt2, x, y)
    theta = erfa.era00(ut11, ut12)
    sp = erfa.sp00(tt1, tt2)
    ehp = np.array(ehpv["p"])
    ehp.flags.writeable = False  # shared by every caller of the cache
    return tt1, tt2, ebpv, ehp, x, y, s, theta, sp


def _without_diurnal_aberration(astrom, instant: Instant, site: Site, xp: float, yp: float, dut1: float):
    """``astrom`` with the observer's velocity from Earth rotation removed.

    ``erfa.apco13`` folds diurnal aberration into the observer velocity (and
    sets ``diurab`` to 0); this redoes its ICRS-GCRS step (``erfa.apcs``) with
    the observer's geocentric velocity set to zero, as ``eraApco`` does it
    otherwise.
    """
    tt1, tt2, ebpv, ehp, x, y, s, theta, sp = _instant_part(instant.utc1, instant.utc2, dut1)
    c2i = erfa.c2ixys(x, y, s)
    pv_cirs = erfa.pvtob(site.lon_rad, site.lat_rad, site.height_m, xp, yp, sp, theta)
    pv = erfa.trxpv(c2i, pv_cirs)
    pv = pv.copy()
    pv["v"] = 0.0
    still = erfa.apcs(tt1, tt2, pv, ebpv, ehp)
    out = astrom.copy()
    for key in ("pmt", "eb", "eh", "em", "v", "bm1"):
        out[key] = still[key]
    return out


def propagate(stars: np.ndarray, epoch_jyear: float, to_jyear: "float | np.ndarray") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Space motion of catalog rows (``catalog.STAR_DTYPE``) from ``epoch_jyear`` to ``to_jyear``
    (one epoch, or one per row: ERFA works element by element, so the rows of several frames move
    in one call with the numbers of one call per frame).

    Returns ICRS ``ra_rad``, ``dec_rad`` at the new epoch and the parallax (arcsec).
    """
    dec = np.asarray(stars["dec_rad"], float)
    pmr = np.asarray(stars["pm_ra_cosdec_mas_yr"], float) * MAS / np.cos(dec)
    pmd = np.asarray(stars["pm_dec_mas_yr"], float) * MAS
    px_arcsec = np.maximum(np.asarray(stars["parallax_mas"], float), 0.0) / 1000.0  # (np.clip's numbers)
    ep1a, ep1b = erfa.epj2jd(epoch_jyear)
    ep2a, ep2b = erfa.epj2jd(to_jyear)
    # erfa.ufunc.pmsafe with its status read here: erfa.pmsafe's wrapper decodes the status and formats a
    # warning for every parallax-0 row ("distance overridden"), which is dropped anyway: a third of the call
    with np.errstate(all="ignore"):
        ra2, dec2, _pmr2, _pmd2, px2, _rv2, status = erfa.ufunc.pmsafe(
            np.asarray(stars["ra_rad"], float), dec, pmr, pmd, px_arcsec, 0.0, ep1a, ep1b, ep2a, ep2b)
    if np.any(status < 0):  # what the wrapper raises on; let it (its warnings, status > 0, are ignored)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", erfa.ErfaWarning)
            ra2, dec2, _pmr2, _pmd2, px2, _rv2 = erfa.pmsafe(np.asarray(stars["ra_rad"], float), dec, pmr, pmd,
                                                            px_arcsec, 0.0, ep1a, ep1b, ep2a, ep2b)
    return ra2, dec2, px2


def observed_enu(
    stars: np.ndarray,
    epoch_jyear: float,
    instant: Instant,
    site: Site,
    corrections: Corrections = Corrections(),
) -> np.ndarray:
    """Observed places of catalog rows as local ENU unit vectors (N, 3).

    Proper motion and parallax from ``epoch_jyear``, precession-nutation,
    annual and diurnal aberration, light deflection, UT1-UTC and polar motion;
    no refraction.
    """
    ra, dec, px = propagate(stars, epoch_jyear, instant.jyear)
    return observed_enu_propagated(ra, dec, px, instant, site, corrections)


def observed_enu_propagated(
    ra_rad: np.ndarray,
    dec_rad: np.ndarray,
    parallax_arcsec: np.ndarray,
    instant: Instant,
    site: Site,
    corrections: Corrections = Corrections(),
    astrom=None,
) -> np.ndarray:
    """Observed places (ENU unit vectors) of ICRS positions already moved to the date.

    ``astrom`` (from :func:`astrom_for` for the same instant, site and corrections) saves recomputing it.
    """
    ra, dec, px = ra_rad, dec_rad, parallax_arcsec
    if astrom is None:
        astrom = astrom_for(instant, site, corrections)
    zeros = np.zeros_like(ra)
    ri, di = erfa.atciq(ra, dec, zeros, zeros, px, zeros, astrom)
    az, zd, _ha, _dec, _ra = erfa.atioq(ri, di, astrom)
    sz = np.sin(zd)
    return np.stack([sz * np.sin(az), sz * np.cos(az), np.cos(zd)], axis=-1)


def enu_to_azzd(enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth (from north through east) and zenith distance, radians, of ENU vectors."""
    enu = np.asarray(enu, float)
    az = np.mod(np.arctan2(enu[..., 0], enu[..., 1]), 2 * np.pi)
    zd = np.arctan2(np.hypot(enu[..., 0], enu[..., 1]), enu[..., 2])
    return az, zd


def zenith_icrs(instant: Instant, site: Site, corrections: Corrections = Corrections(), astrom=None) -> np.ndarray:
    """ICRS unit vector (astrometric place) of the site's zenith: the prior pointing of a DZC.

    ``astrom`` (from :func:`astrom_for` for the same instant and site) saves recomputing it.
    """
    if astrom is None:
        astrom = astrom_for(instant, site, corrections)
    ri, di = erfa.atoiq("A", 0.0, 0.0, astrom)
    rc, dc = erfa.aticq(ri, di, astrom)
    cd = np.cos(dc)
    return np.array([cd * np.cos(rc), cd * np.sin(rc), np.sin(dc)])


#: A safe margin for cone searches: annual aberration + proper motion + deflection.
CONE_MARGIN_RAD = 60.0 * ARCSEC
