"""FITS WCS (TAN, with SIP where needed) of an identified frame, from its fitted transform.

The frame's own model maps a raw pixel to the sky: tilt correction -> inverse
affine -> tangent plane of the observed places -> ENU direction -> ICRS
(``erfa.atoiq`` then ``erfa.aticq``, the exact inverse of the observed-place
chain). A TAN WCS is fitted to a noise-free grid of such pixel/sky pairs (one linear
least-squares fit in the standard coordinates about the sensor centre), so it
agrees with the frame's transform far below 0.01 px; SIP terms of degree 2 are
added only when the plain TAN leaves more than 1 mpx. A camera with a lens
distortion (``camera.distortion``, undistorted first in the pixel -> sky chain)
gets the TAN WCS of its ideal (undistorted) camera and SIP terms of degree 5
fitted linearly on a 20 x 20 grid of measured pixels: the distortion travels in
the WCS file.

Sky coordinates are ICRS astrometric places at the epoch of the frame (the
catalog moved by proper motion to that date).

Time cards (FITS standard, WCS Paper VII): ``DATE-OBS`` is the exposure start
and ``EXPTIME`` its length (written only when the exposure is known: image
frames, or a manifest's ``exposure_s``), ``DATE-AVG`` / ``MJD-AVG`` the
mid-exposure instant the frame's model was computed for, ``TIMESYS = 'UTC'``.
All to the microsecond.
"""

from __future__ import annotations

from dataclasses import replace

import erfa
import numpy as np

from ..astrometry import Corrections, Instant, Site, astrom_for, enu_to_azzd
from ..camera import CameraModel, level_pixels, undistort_pixels
from ..identification import FrameSolution, tangent_basis


def pixels_to_icrs(xy_px: np.ndarray, solution: FrameSolution, camera: CameraModel, tilt_rad: tuple[float, float],
                   instant: Instant, site: Site, corrections: Corrections = Corrections()) -> tuple[np.ndarray, np.ndarray]:
    """ICRS (ra, dec) in radians of raw pixels through a frame's fitted model (0-based pixels).

    The camera's lens distortion (``camera.distortion``), when it has one, is taken out first.
    """
    ideal = undistort_pixels(xy_px, camera.distortion, camera.focal_length_px, camera.principal_px)
    level = level_pixels(ideal, tilt_rad[0], tilt_rad[1], camera.focal_length_px, camera.principal_px)
    tan = solution.transform.inverse_apply(level) / solution.field.focal_length_px
    local = np.column_stack([tan, np.ones(len(tan))])
    enu = local @ tangent_basis(solution.field.center_enu)
    az, zd = enu_to_azzd(enu)
    astrom = astrom_for(instant, site, corrections)
    ri, di = erfa.atoiq("A", az, zd, astrom)
    rc, dc = erfa.aticq(ri, di, astrom)
    return np.mod(rc, 2 * np.pi), dc


#: SIP degree and fitting grid (points per axis) of the WCS of a camera with a lens distortion
SIP_DEGREE_DISTORTED = 5
DISTORTED_GRID = 20


def frame_wcs(solution: FrameSolution, camera: CameraModel, tilt_rad: tuple[float, float], instant: Instant,
              site: Site, corrections: Corrections = Corrections(), grid: int = 12):
    """An ``astropy.wcs.WCS`` (1-based FITS pixels, as the standard wants) for an identified frame.

    A camera with a lens distortion gets SIP terms (``CTYPE`` ``-SIP``, ``A_p_q`` / ``B_p_q``) of
    degree :data:`SIP_DEGREE_DISTORTED` (:func:`_with_lens_sip`, on a grid of :data:`DISTORTED_GRID`
    points per axis) over the TAN WCS of the ideal camera, so the WCS carries the distortion.
    """
    w, h = camera.width_px, camera.height_px
    gx, gy = np.meshgrid(np.linspace(0, w - 1, grid), np.linspace(0, h - 1, grid))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    # the grid and the sensor centre (the tangent point) through one ERFA chain; with a lens the
    # TAN part is fitted to the ideal camera (its SIP terms then carry the distortion)
    ideal = replace(camera, distortion=None)
    ra, dec = pixels_to_icrs(np.vstack([xy, camera.center_px]), solution, ideal, tilt_rad, instant, site, corrections)
    wcs = _tan_wcs(xy, ra[:-1], dec[:-1], (ra[-1], dec[-1]))
    if camera.distortion:  # the lens: SIP terms up to the degree its inverse needs
        gx, gy = np.meshgrid(np.linspace(0, w - 1, DISTORTED_GRID), np.linspace(0, h - 1, DISTORTED_GRID))
        xy = np.column_stack([gx.ravel(), gy.ravel()])
        ra, dec = pixels_to_icrs(xy, solution, camera, tilt_rad, instant, site, corrections)
        return _with_lens_sip(wcs, xy, ra, dec, (w, h), SIP_DEGREE_DISTORTED)
    ra, dec = ra[:-1], dec[:-1]
    back = np.column_stack(wcs.wcs_world2pix(np.rad2deg(ra), np.rad2deg(dec), 0))
    if np.max(np.abs(back - xy)) > 1e-3:
        wcs = _with_lens_sip(wcs, xy, ra, dec, (w, h), 2)
    return wcs


def _tan_wcs(xy: np.ndarray, ra_rad: np.ndarray, dec_rad: np.ndarray, tangent_rad: tuple[float, float]):
    """The TAN WCS (ICRS, ``CRVAL`` at ``tangent_rad``) that best maps the 0-based pixels ``xy`` to
    ``ra_rad, dec_rad``: standard coordinates about the tangent point (``erfa.tpxes``) are linear in
    the pixels, so ``CD`` and ``CRPIX`` come from one linear least-squares fit (what astropy's
    ``fit_wcs_from_points`` finds iteratively, ~100x slower)."""
    from astropy.wcs import WCS

    xi, eta = erfa.tpxes(ra_rad, dec_rad, *tangent_rad)
    p1 = xy + 1.0  # FITS pixels are 1-based
    design = np.column_stack([np.ones(len(xy)), p1])
    coef, *_ = np.linalg.lstsq(design, np.rad2deg(np.column_stack([xi, eta])), rcond=None)
    cd = coef[1:].T  # (xi, eta) = c0 + CD @ p
    wcs = WCS(naxis=2)
    wcs.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    wcs.wcs.cunit = ["deg", "deg"]
    wcs.wcs.radesys = "ICRS"
    wcs.wcs.crval = [np.rad2deg(tangent_rad[0]) % 360.0, np.rad2deg(tangent_rad[1])]
    wcs.wcs.cd = cd
    wcs.wcs.crpix = -np.linalg.solve(cd, coef[0])
    wcs.wcs.set()
    return wcs


def _with_lens_sip(wcs, xy: np.ndarray, ra: np.ndarray, dec: np.ndarray, size: tuple[int, int], degree: int):
    """The TAN ``wcs`` of the ideal camera with SIP terms (2 <= p + q <= ``degree``)
    taking the measured pixels ``xy`` (0-based) to the pixels the TAN part puts their sky places ``ra, dec`` at.

    Linear least squares in pixel offsets scaled by the sensor size (well conditioned at degree 5). A
    first pass with the constant and linear terms too moves them into ``CRPIX`` and the matrix (SIP has
    none); the second fits the polynomial about the new ``CRPIX``.
    """
    from astropy.wcs import Sip

    out = wcs.deepcopy()
    out.sip = None
    for lowest in (0, 2):
        q = np.column_stack(out.wcs_world2pix(np.rad2deg(ra), np.rad2deg(dec), 0))
        crpix = np.array(out.wcs.crpix, float)  # 1-based
        terms, coef = _sip_terms(xy, q, crpix, size, lowest, degree)
        if lowest == 0:  # fold the constant and linear terms into CRPIX and the matrix
            c0 = coef[terms.index((0, 0))]
            m = np.eye(2) + np.column_stack([coef[terms.index((1, 0))], coef[terms.index((0, 1))]])
            if out.wcs.has_cd():
                out.wcs.cd = np.asarray(out.wcs.cd) @ m
            else:
                out.wcs.pc = np.asarray(out.wcs.get_pc()) @ m
            out.wcs.crpix = crpix - np.linalg.solve(m, c0)
            out.wcs.set()
    a, b = np.zeros((degree + 1, degree + 1)), np.zeros((degree + 1, degree + 1))
    for (p, r), (ca, cb) in zip(terms, coef):
        a[p, r], b[p, r] = ca, cb
    out.sip = Sip(a, b, None, None, np.array(out.wcs.crpix, float))
    for axis in range(2):
        out.wcs.ctype[axis] = out.wcs.ctype[axis].split("-SIP")[0] + "-SIP"
    return out


def _sip_terms(xy: np.ndarray, q: np.ndarray, crpix: np.ndarray, size, lowest: int, deg: int):
    """Exponents ``(p, q)`` with ``lowest <= p + q <= deg`` and the coefficients (pixel units)
    of the polynomial in ``u = x + 1 - CRPIX`` taking ``xy`` to ``q`` (``q - xy``)."""
    scale = 1.0 / max(size)
    uu, vv = (xy[:, 0] + 1 - crpix[0]) * scale, (xy[:, 1] + 1 - crpix[1]) * scale
    terms = [(p, r) for p in range(deg + 1) for r in range(deg + 1 - p) if p + r >= lowest]
    design = np.column_stack([uu**p * vv**r for p, r in terms])
    coef, *_ = np.linalg.lstsq(design, q - xy, rcond=None)
    return terms, coef * np.array([scale ** (p + r) for p, r in terms])[:, None]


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
