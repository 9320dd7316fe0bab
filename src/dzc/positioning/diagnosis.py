"""What was wrong with a prior that failed: the zenith the sky shows against the manifest's site and clock.

When no anchor of a cycle (no frame in independent mode) can be identified about the zenith the
manifest's site and times predict, :func:`lost_in_space_prior` identifies a few frames anywhere on
the sky (:mod:`dzc.identification.lost`) and measures, per frame, the site whose zenith at the
frame's time is the one seen. Their median is the corrected prior the cycle is solved with again;
the station is then still computed from the sky, with the frame times as written.

:func:`prior_warnings` words the offset for the quality gates (the run exits 3, "solved but
suspect"), from the solved station where there is one (arcsecond-exact), else from the frames:

* an offset in latitude is the site's latitude ("the site is 5.0 deg from the zenith seen");
* an offset in longitude alone is ambiguous between the site's longitude and the clock (the sky
  turns by 15.04" per second): both are stated; the clock comes first when the offset is a near
  whole number of half-hours (a time-zone slip: "frame times are 8 h 00 min 02 s ahead of the sky").
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..astrometry import Corrections, Instant, Site, zenith_icrs
from .quality import QualityWarning

#: the Earth's rotation: arcsec of longitude per SI second (as the deflection gate), and its period (s)
SIDEREAL_ARCSEC_PER_S = 15.0410686
SIDEREAL_DAY_S = 1296000.0 / SIDEREAL_ARCSEC_PER_S
#: an offset of the frame times within this of a whole number of half-hours is read as a clock error
CLOCK_SLIP_TOLERANCE_S = 90.0
#: frames identified lost-in-space for the diagnosis at most, and enough of them
MAX_LOST_TRIES = 6
ENOUGH_LOST_FRAMES = 3
#: frames whose measured site is further than this from the median are not counted (deg)
CONSISTENT_DEG = 0.5


@dataclass(frozen=True)
class PriorDiagnosis:
    """The corrected prior of a cycle whose prior failed, and what the frames identified without it show.

    Attributes
    ----------
    manifest_site : the site of the manifest
    site : a site whose zenith at the frame times (as written) is the zenith seen: the corrected prior
    positions : frames identified lost-in-space and consistent with it
    frame_sites_deg : per such frame (lat, lon) of the site its zenith shows
    n_tried : frames tried lost-in-space
    lost_ms : time of the lost-in-space identification (index load included)
    """

    manifest_site: Site
    site: Site
    positions: tuple[int, ...]
    frame_sites_deg: tuple[tuple[float, float], ...]
    n_tried: int
    lost_ms: float

    @property
    def d_lat_deg(self) -> float:
        return self.site.lat_deg - self.manifest_site.lat_deg

    @property
    def d_lon_deg(self) -> float:
        return wrap_deg(self.site.lon_deg - self.manifest_site.lon_deg)

    def to_document(self) -> dict:
        return {"lat_deg": round(self.site.lat_deg, 6), "lon_deg": round(self.site.lon_deg, 6),
                "offset_lat_deg": round(self.d_lat_deg, 6), "offset_lon_deg": round(self.d_lon_deg, 6),
                "frames": list(self.positions), "n_tried": self.n_tried, "lost_ms": round(self.lost_ms, 1),
                "message": describe_offset(self.d_lat_deg, self.d_lon_deg, self.manifest_site.lat_deg)}


@dataclass(frozen=True)
class LostFailure:
    """Falsy: no frame could be identified without a prior either, and why (the last frame's reason)."""

    reason: str
    n_tried: int
    lost_ms: float

    def __bool__(self) -> bool:
        return False


def wrap_deg(x: float) -> float:
    """An angle in degrees wrapped to [-180, 180)."""
    return float((x + 180.0) % 360.0 - 180.0)


def site_of_zenith(pointing_icrs: np.ndarray, instant: Instant, guess: Site,
                   corrections: Corrections = Corrections()) -> Site:
    """The site whose zenith at ``instant`` is ``pointing_icrs`` (ICRS unit vector), from ``guess``.

    The zenith's right ascension follows the longitude and its declination the latitude one to one
    (up to aberration and nutation, arcseconds): three corrections converge far below 0.01".
    """
    p = np.asarray(pointing_icrs, float)
    ra_p, dec_p = math.atan2(p[1], p[0]), math.asin(max(-1.0, min(1.0, p[2])))
    site = guess
    for _ in range(3):
        z = zenith_icrs(instant, site, corrections)
        d_ra = (ra_p - math.atan2(z[1], z[0]) + math.pi) % (2 * math.pi) - math.pi
        lat = max(-math.pi / 2, min(math.pi / 2, site.lat_rad + dec_p - math.asin(max(-1.0, min(1.0, z[2])))))
        site = Site(lat, (site.lon_rad + d_ra + math.pi) % (2 * math.pi) - math.pi, site.height_m)
    return site


def _median_site(sites: list[Site], reference: Site) -> tuple[Site, np.ndarray]:
    """The median offset of ``sites`` from ``reference`` (longitude wrapped), and which sites lie near it."""
    d_lat = np.array([s.lat_deg - reference.lat_deg for s in sites])
    d_lon = np.array([wrap_deg(s.lon_deg - reference.lon_deg) for s in sites])
    m_lat, m_lon = float(np.median(d_lat)), float(np.median(d_lon))
    cos_lat = math.cos(math.radians(reference.lat_deg + m_lat))
    near = np.hypot(d_lat - m_lat, np.array([wrap_deg(x) for x in d_lon - m_lon]) * cos_lat) <= CONSISTENT_DEG
    m_lat, m_lon = float(np.median(d_lat[near])), float(np.median(d_lon[near]))
    return Site.from_deg(reference.lat_deg + m_lat, wrap_deg(reference.lon_deg + m_lon), reference.height_m), near


def lost_in_space_prior(frames: list, camera, site: Site, catalog, mag_limit=None, config=None,
                        corrections: Corrections = Corrections()) -> PriorDiagnosis | LostFailure:
    """Identify up to ``MAX_LOST_TRIES`` frames without a prior and measure the site their zeniths show.

    ``frames`` holds ``(position, level_xy_px, flux, xy_err_px, instant)`` per frame, best first;
    ``config`` is the :class:`dzc.identification.IdentifyConfig`. Returns a falsy
    :class:`LostFailure` when no frame could be identified.
    """
    from ..identification import IdentifyConfig
    from ..identification.lost import LostOptions, identify_lost, pattern_index

    t0 = time.perf_counter()
    index = pattern_index(catalog, camera, mag_limit, site.lat_deg)
    found, tried, why = [], 0, "no frame to try"
    for position, level, flux, err, instant in frames[:MAX_LOST_TRIES]:
        tried += 1
        sol = identify_lost(level, catalog, camera, index,
                            LostOptions(instant.jyear, mag_limit, flux, err, config or IdentifyConfig()))
        if sol:
            found.append((position, site_of_zenith(sol.pointing_icrs, instant, site, corrections)))
            if len(found) >= ENOUGH_LOST_FRAMES:
                break
        else:
            why = sol.reason
    if not found:
        return LostFailure(f"no frame could be identified without the prior either ({tried} tried over the sky "
                           f"of catalog {catalog.name}; frame {frames[tried - 1][0] if tried else '-'}: {why})",
                           tried, (time.perf_counter() - t0) * 1000)
    median, near = _median_site([s for _p, s in found], site)
    kept = [(p, s) for (p, s), ok in zip(found, near) if ok]
    return PriorDiagnosis(site, median, tuple(p for p, _s in kept), tuple((s.lat_deg, s.lon_deg) for _p, s in kept),
                          tried, (time.perf_counter() - t0) * 1000)


def format_duration(seconds: float) -> str:
    """``8 h 00 min 02 s``, ``18 min 29 s``, ``42 s`` (rounded to the second)."""
    s = int(round(abs(seconds)))
    h, rest = divmod(s, 3600)
    m, sec = divmod(rest, 60)
    if h:
        return f"{h} h {m:02d} min {sec:02d} s"
    if m:
        return f"{m} min {sec:02d} s"
    return f"{sec} s"


def clock_offset_s(d_lon_deg: float) -> float:
    """How far the frame times are ahead of the sky (s) if a longitude offset of the zenith seen is the clock's."""
    return -d_lon_deg * 3600.0 / SIDEREAL_ARCSEC_PER_S


def _separation_deg(lat_deg: float, d_lat_deg: float, d_lon_deg: float) -> float:
    a, b = math.radians(lat_deg), math.radians(lat_deg + d_lat_deg)
    c = math.sin(a) * math.sin(b) + math.cos(a) * math.cos(b) * math.cos(math.radians(d_lon_deg))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _half_hours(dt_s: float) -> bool:
    """A clock offset within ``CLOCK_SLIP_TOLERANCE_S`` of a whole, non-zero number of half-hours."""
    slip = round(dt_s / 1800.0)
    return slip != 0 and abs(dt_s - 1800.0 * slip) <= CLOCK_SLIP_TOLERANCE_S


def describe_offset(d_lat_deg: float, d_lon_deg: float, lat_deg: float, tolerance_deg: float = 0.025) -> str:
    """The offset of the zenith seen (``d_*``: seen minus the manifest's site) in words: site or clock."""
    sep = _separation_deg(lat_deg, d_lat_deg, d_lon_deg)
    lat_off = abs(d_lat_deg) > tolerance_deg
    lon_off = abs(d_lon_deg) * math.cos(math.radians(lat_deg)) > tolerance_deg
    dt = clock_offset_s(d_lon_deg)
    # the sky repeats after a sidereal day: 13 h ahead looks like 10 h 56 min behind; time zones span -12 to +14 h
    other = dt - math.copysign(SIDEREAL_DAY_S, dt)
    if not _half_hours(dt) and _half_hours(other) and abs(other) <= 14 * 3600.0:
        dt = other
    clock_like = lon_off and _half_hours(dt)
    clock = f"frame times are {format_duration(dt)} {'ahead of' if dt > 0 else 'behind'} the sky"
    lon_words = f"site.lon_deg is {abs(d_lon_deg):.4f} deg {'west' if d_lon_deg > 0 else 'east'} of the zenith seen"
    lat_words = (f"site.lat_deg is {abs(d_lat_deg):.4f} deg {'south' if d_lat_deg > 0 else 'north'} of the "
                 f"zenith seen (latitude {lat_deg + d_lat_deg:.4f})")
    if not lat_off and not lon_off:
        return (f"the zenith seen is only {sep * 3600:.0f}\" from the site's at the frame times: the prior "
                f"was right, the frames failed for another reason")
    if clock_like and not lat_off:
        return f"{clock} (a time-zone slip? time_utc must be UTC), or else {lon_words}"
    if clock_like:
        return f"the site is {sep:.1f} deg from the zenith seen: {lat_words}, and {clock} (or {lon_words})"
    if lon_off and lat_off:
        return (f"the site is {sep:.1f} deg from the zenith seen: {lat_words} and {lon_words} "
                f"(or, for the longitude part, {clock})")
    if lon_off:
        return f"the site is {sep:.1f} deg from the zenith seen: {lon_words}, or else {clock}"
    return f"the site is {sep:.1f} deg from the zenith seen: {lat_words}"


def prior_warnings(prior: PriorDiagnosis | None, station=None, tolerance_deg: float = 0.025) -> list[QualityWarning]:
    """The quality warning of a prior that failed: the offset, from the station where it was solved.

    ``station`` is the :class:`dzc.positioning.StationResult` computed with the frame times as
    written (its astronomical latitude and longitude are the zenith seen); without it the frames'
    own measurement (:class:`PriorDiagnosis`) is worded.
    """
    if prior is None:
        return []
    ref = prior.manifest_site
    if station is not None and getattr(station, "lat_deg", None) is not None:
        d_lat, d_lon = station.lat_deg - ref.lat_deg, wrap_deg(station.lon_deg - ref.lon_deg)
    else:
        d_lat, d_lon = prior.d_lat_deg, prior.d_lon_deg
    sep = _separation_deg(ref.lat_deg, d_lat, d_lon)
    if sep <= tolerance_deg:
        return []
    text = (f"no frame could be identified about the manifest's zenith; frames {list(prior.positions)} identified "
            f"without a prior show that {describe_offset(d_lat, d_lon, ref.lat_deg, tolerance_deg)} "
            f"(the station is from the sky with the frame times as written)")
    return [QualityWarning("prior", text, sep, tolerance_deg)]


__all__ = ["LostFailure", "PriorDiagnosis", "clock_offset_s", "describe_offset", "format_duration", "lost_in_space_prior",
           "prior_warnings", "site_of_zenith"]
