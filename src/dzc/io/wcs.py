"""FITS WCS (TAN, with SIP where needed) of an identified frame, from its fitted transform.

The frame's own model maps a raw pixel to the sky: tilt correction -> inverse
affine -> tangent plane of the observed places -> ENU direction -> ICRS
(``erfa.atoiq`` then ``erfa.aticq``, the exact inverse of the observed-place
chain). A TAN WCS is fitted to a noise-free grid of such pixel/sky pairs, so it
agrees with the frame's transform far below 0.01 px; SIP terms of degree 2 are
added only when the plain TAN leaves more than 1 mpx.

Sky coordinates are ICRS astrometric places at the epoch of the frame (the
catalog moved by proper motion to that date).

Time cards (FITS standard, WCS Paper VII): ``DATE-OBS`` is the exposure start
and ``EXPTIME`` its length (written only when the exposure is known: image
frames, or a manifest's ``exposure_s``), ``DATE-AVG`` / ``MJD-AVG`` the
mid-exposure instant the frame's model was computed for, ``TIMESYS = 'UTC'``.
All to the microsecond.
"""

from __future__ import annotations

import erfa
import numpy as np

from ..astrometry import Corrections, Instant, Site, astrom_for, enu_to_azzd
from ..camera import CameraModel, level_pixels
from ..identification import FrameSolution, tangent_basis


def pixels_to_icrs(xy_px: np.ndarray, solution: FrameSolution, camera: CameraModel, tilt_rad: tuple[float, float],
                   instant: Instant, site: Site, corrections: Corrections = Corrections()) -> tuple[np.ndarray, np.ndarray]:
    """ICRS (ra, dec) in radians of raw pixels through a frame's fitted model (0-based pixels)."""
    level = level_pixels(np.asarray(xy_px, float), tilt_rad[0], tilt_rad[1], camera.focal_length_px, camera.principal_px)
    tan = solution.transform.inverse_apply(level) / solution.field.focal_length_px
    local = np.column_stack([tan, np.ones(len(tan))])
    enu = local @ tangent_basis(solution.field.center_enu)
    az, zd = enu_to_azzd(enu)
    astrom = astrom_for(instant, site, corrections)
    ri, di = erfa.atoiq("A", az, zd, astrom)
    rc, dc = erfa.aticq(ri, di, astrom)
    return np.mod(rc, 2 * np.pi), dc


def frame_wcs(solution: FrameSolution, camera: CameraModel, tilt_rad: tuple[float, float], instant: Instant,
              site: Site, corrections: Corrections = Corrections(), grid: int = 12):
    """An ``astropy.wcs.WCS`` (1-based FITS pixels, as the standard wants) for an identified frame."""
    import astropy.units as u
    from astropy.coordinates import SkyCoord
    from astropy.wcs.utils import fit_wcs_from_points

    w, h = camera.width_px, camera.height_px
    gx, gy = np.meshgrid(np.linspace(0, w - 1, grid), np.linspace(0, h - 1, grid))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    # the grid and the sensor centre (the tangent point) through one ERFA chain
    ra, dec = pixels_to_icrs(np.vstack([xy, camera.center_px]), solution, camera, tilt_rad, instant, site, corrections)
    centre = SkyCoord(ra[-1] * u.rad, dec[-1] * u.rad, frame="icrs")
    ra, dec = ra[:-1], dec[:-1]
    world = SkyCoord(ra * u.rad, dec * u.rad, frame="icrs")
    # fit_wcs_from_points takes 0-based pixels (it adds 1 itself, whatever its docstring
    # says); the WCS it returns has 1-based CRPIX as FITS wants. Pinned by
    # tests/test_outputs.py with all_pix2world(..., origin=1).
    pix = (xy[:, 0], xy[:, 1])
    wcs = fit_wcs_from_points(pix, world, proj_point=centre, projection="TAN")
    back = np.column_stack(wcs.world_to_pixel_values(np.rad2deg(ra), np.rad2deg(dec)))
    if np.max(np.abs(back - xy)) > 1e-3:
        wcs = fit_wcs_from_points(pix, world, proj_point=centre, projection="TAN", sip_degree=2)
    return wcs


def wcs_header(wcs, extra: dict | None = None):
    """A FITS header with the WCS (relax=True keeps SIP keywords) and provenance cards.

    ``fit_wcs_from_points`` gives no inverse SIP polynomial, yet ``to_header``
    writes ``AP_ORDER`` / ``BP_ORDER`` for it: an order without coefficients,
    which some readers take as an identity inverse and others reject.  They
    are dropped (readers invert the forward SIP themselves).
    """
    header = wcs.to_header(relax=True)
    for axis in ("A", "B"):
        for prefix in (axis, f"{axis}P"):
            order = f"{prefix}_ORDER"
            if order in header and not any(k.startswith(f"{prefix}_") and k != order and
                                           k[len(prefix) + 1:len(prefix) + 2].isdigit() for k in header):
                del header[order]
    header["RADESYS"] = "ICRS"
    for key, value in (extra or {}).items():
        header[key] = value
    return header


def time_cards(mid_utc: str, start_utc: str | None = None, exposure_s: float | None = None) -> list[tuple]:
    """FITS time cards ``(keyword, value, comment)`` of a frame: DATE-OBS the start, DATE-AVG/MJD-AVG the middle.

    Parameters
    ----------
    mid_utc : str
        Mid-exposure, ISO 8601 UTC (the frame's ``time_utc``).
    start_utc, exposure_s : str and float, optional
        Exposure start and length; without them DATE-OBS and EXPTIME are left out
        rather than filled with the mid-exposure instant.
    """
    from ..astrometry import instant_from_iso

    instant = instant_from_iso(mid_utc)
    # two-part UTC quasi-JD from ERFA: MJD to ~1e-11 d (1 us), leap-second days honoured
    mjd = (instant.utc1 - 2400000.5) + instant.utc2
    cards = [("TIMESYS", "UTC", "time scale of the time cards")]
    if start_utc is not None and exposure_s is not None:
        cards += [("DATE-OBS", _iso6(start_utc), "UTC at exposure start"),
                  ("EXPTIME", float(exposure_s), "[s] exposure time")]
    cards += [("DATE-AVG", _iso6(mid_utc), "UTC at mid-exposure"),
              ("MJD-AVG", float(mjd), "[d] MJD (UTC) at mid-exposure")]
    return cards


def _iso6(time_utc: str) -> str:
    """``YYYY-MM-DDThh:mm:ss.ssssss``: the ISO string with exactly six decimals (no rounding of what it holds)."""
    text = str(time_utc).strip().rstrip("Z")
    date, _, clock = text.partition("T")
    whole, _, frac = clock.partition(".")
    if len(frac) > 6:  # more digits than a microsecond: round through astropy, once
        from astropy.time import Time

        t = Time(text, format="isot", scale="utc")
        t.precision = 6
        return t.isot
    return f"{date}T{whole}.{frac.ljust(6, '0')}"
