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

The WCS is a :class:`TanSipWcs` (numpy and ERFA only) and its file is written by
:func:`wcs_header_bytes`, the cards astropy.wcs ``to_header(relax=True)`` and
astropy.io.fits would write (values to at most 20 characters, as astropy.io.fits
writes them): importing those two costs ~0.4 s, more than writing a cycle's files.
``TanSipWcs.to_astropy()`` reads the cards back into an ``astropy.wcs.WCS``.

Time cards (FITS standard, WCS Paper VII): ``DATE-OBS`` is the exposure start
and ``EXPTIME`` its length (written only when the exposure is known: image
frames, or a manifest's ``exposure_s``), ``DATE-AVG`` / ``MJD-AVG`` the
mid-exposure instant the frame's model was computed for, ``TIMESYS = 'UTC'``.
All to the microsecond.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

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


@dataclass(frozen=True, eq=False)
class TanSipWcs:
    """A celestial TAN WCS with optional SIP terms, in FITS conventions, without astropy.

    ``crpix`` is 1-based (FITS pixels), ``cd_deg`` the CD matrix (degrees per pixel), ``crval_deg``
    the tangent point (ICRS); ``sip_a`` / ``sip_b`` the forward SIP coefficients ``A_p_q`` / ``B_p_q``
    as ``(order + 1, order + 1)`` arrays, or None.  Intermediate world coordinates are the gnomonic
    standard coordinates about ``crval_deg`` (``erfa.tpxes``; ``LONPOLE`` 180, as wcslib's default for
    TAN), so :meth:`pix2world` and :meth:`world2pix_tan` agree with astropy.wcs at round-off level.
    Written as FITS cards by :meth:`cards` (:func:`wcs_header_bytes`); :meth:`to_astropy` reads them
    back through astropy.wcs, as any FITS reader would.
    """

    crpix: np.ndarray
    cd_deg: np.ndarray
    crval_deg: np.ndarray
    sip_a: np.ndarray | None = None
    sip_b: np.ndarray | None = None

    def _sip(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The forward SIP offsets ``f(u, v), g(u, v)`` (pixels) at offsets from ``CRPIX``."""
        f, g = np.zeros_like(u), np.zeros_like(v)
        if self.sip_a is not None:
            for p, q in zip(*np.nonzero(self.sip_a)):
                f = f + self.sip_a[p, q] * u ** p * v ** q
            for p, q in zip(*np.nonzero(self.sip_b)):
                g = g + self.sip_b[p, q] * u ** p * v ** q
        return f, g

    def pix2world(self, x: np.ndarray, y: np.ndarray, origin: int) -> tuple[np.ndarray, np.ndarray]:
        """(ra, dec) in degrees of pixels ``x, y`` (``origin`` 1: FITS pixels; 0: 0-based), SIP included."""
        u = np.asarray(x, float) + (1 - origin) - self.crpix[0]
        v = np.asarray(y, float) + (1 - origin) - self.crpix[1]
        f, g = self._sip(u, v)
        xi, eta = np.deg2rad(self.cd_deg @ np.vstack([u + f, v + g]))
        ra, dec = erfa.tpsts(xi, eta, *np.deg2rad(self.crval_deg))
        return np.rad2deg(np.mod(ra, 2 * np.pi)), np.rad2deg(dec)

    def world2pix_tan(self, ra_deg: np.ndarray, dec_deg: np.ndarray, origin: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of sky places through the TAN part alone (the SIP terms are not inverted):
        ``wcs_world2pix`` of astropy.wcs for a WCS without SIP."""
        xi, eta = erfa.tpxes(np.deg2rad(ra_deg), np.deg2rad(dec_deg), *np.deg2rad(self.crval_deg))[:2]
        p = np.linalg.solve(self.cd_deg, np.rad2deg(np.vstack([xi, eta])))
        return p[0] + self.crpix[0] - (1 - origin), p[1] + self.crpix[1] - (1 - origin)

    def cards(self) -> list[tuple]:
        """The WCS as FITS cards ``(keyword, value, comment)``, those astropy.wcs ``to_header(relax=True)``
        writes (the CD matrix as ``PC`` with ``CDELT`` 1, SIP coefficients that are not zero, no inverse
        SIP: readers invert the forward SIP themselves)."""
        sip = self.sip_a is not None
        proj = ("TAN (gnomonic) projection + SIP distortions" if sip else "TAN (gnomonic) projection")
        out: list[tuple] = [("WCSAXES", 2, "Number of coordinate axes")]
        out += [(f"CRPIX{i + 1}", float(self.crpix[i]), "Pixel coordinate of reference point") for i in range(2)]
        out += [(f"PC{i + 1}_{j + 1}", float(self.cd_deg[i, j]), "Coordinate transformation matrix element")
                for i in range(2) for j in range(2)]
        out += [(f"CDELT{i + 1}", 1.0, "[deg] Coordinate increment at reference point") for i in range(2)]
        out += [(f"CUNIT{i + 1}", "deg", "Units of coordinate increment and value") for i in range(2)]
        out += [("CTYPE1", "RA---TAN-SIP" if sip else "RA---TAN", proj),
                ("CTYPE2", "DEC--TAN-SIP" if sip else "DEC--TAN", proj)]
        out += [(f"CRVAL{i + 1}", float(self.crval_deg[i]), "[deg] Coordinate value at reference point")
                for i in range(2)]
        out += [("LONPOLE", 180.0, "[deg] Native longitude of celestial pole"),
                ("LATPOLE", float(self.crval_deg[1]), "[deg] Native latitude of celestial pole"),
                ("MJDREF", 0.0, "[d] MJD of fiducial time"), ("RADESYS", "ICRS", "Equatorial coordinate system")]
        for axis, (name, coef) in enumerate((("A", self.sip_a), ("B", self.sip_b))):
            if coef is None:
                continue
            out.append((f"{name}_ORDER", coef.shape[0] - 1, f"SIP polynomial order, axis {axis}, detector to sky"))
            out += [(f"{name}_{p}_{q}", float(coef[p, q]), "SIP distortion coefficient")
                    for p in range(coef.shape[0]) for q in range(coef.shape[0] - p) if coef[p, q] != 0]
        return out

    def to_astropy(self):
        """An ``astropy.wcs.WCS`` read from :meth:`cards`, as a reader of the WCS file gets it."""
        import warnings

        from astropy.io import fits
        from astropy.wcs import WCS

        with warnings.catch_warnings():  # a header-only file: "more axes (2) than the image (0)" says nothing here
            warnings.filterwarnings("ignore", message=".*more axes.*")
            return WCS(fits.Header.fromstring(wcs_header_bytes(self).decode("ascii")))


def frame_wcs(solution: FrameSolution, camera: CameraModel, tilt_rad: tuple[float, float], instant: Instant,
              site: Site, corrections: Corrections = Corrections(), grid: int = 12) -> TanSipWcs:
    """The WCS (1-based FITS pixels, as the standard wants) of an identified frame (:class:`TanSipWcs`;
    ``.to_astropy()`` for an ``astropy.wcs.WCS``).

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
    back = np.column_stack(wcs.world2pix_tan(np.rad2deg(ra), np.rad2deg(dec), 0))
    if np.max(np.abs(back - xy)) > 1e-3:
        wcs = _with_lens_sip(wcs, xy, ra, dec, (w, h), 2)
    return wcs


def _tan_wcs(xy: np.ndarray, ra_rad: np.ndarray, dec_rad: np.ndarray, tangent_rad: tuple[float, float]) -> TanSipWcs:
    """The TAN WCS (ICRS, ``CRVAL`` at ``tangent_rad``) that best maps the 0-based pixels ``xy`` to
    ``ra_rad, dec_rad``: standard coordinates about the tangent point (``erfa.tpxes``) are linear in
    the pixels, so ``CD`` and ``CRPIX`` come from one linear least-squares fit (what astropy's
    ``fit_wcs_from_points`` finds iteratively, ~100x slower)."""
    xi, eta = erfa.tpxes(ra_rad, dec_rad, *tangent_rad)[:2]
    p1 = xy + 1.0  # FITS pixels are 1-based
    design = np.column_stack([np.ones(len(xy)), p1])
    coef, *_ = np.linalg.lstsq(design, np.rad2deg(np.column_stack([xi, eta])), rcond=None)
    cd = coef[1:].T  # (xi, eta) = c0 + CD @ p
    crval = np.array([np.rad2deg(tangent_rad[0]) % 360.0, np.rad2deg(tangent_rad[1])])
    return TanSipWcs(-np.linalg.solve(cd, coef[0]), cd, crval)


def _with_lens_sip(wcs: TanSipWcs, xy: np.ndarray, ra: np.ndarray, dec: np.ndarray, size: tuple[int, int],
                   degree: int) -> TanSipWcs:
    """The TAN ``wcs`` of the ideal camera with SIP terms (2 <= p + q <= ``degree``)
    taking the measured pixels ``xy`` (0-based) to the pixels the TAN part puts their sky places ``ra, dec`` at.

    Linear least squares in pixel offsets scaled by the sensor size (well conditioned at degree 5). A
    first pass with the constant and linear terms too moves them into ``CRPIX`` and the matrix (SIP has
    none); the second fits the polynomial about the new ``CRPIX``.
    """
    out = replace(wcs, sip_a=None, sip_b=None)
    for lowest in (0, 2):
        q = np.column_stack(out.world2pix_tan(np.rad2deg(ra), np.rad2deg(dec), 0))
        crpix = np.array(out.crpix, float)  # 1-based
        terms, coef = _sip_terms(xy, q, crpix, size, lowest, degree)
        if lowest == 0:  # fold the constant and linear terms into CRPIX and the matrix
            c0 = coef[terms.index((0, 0))]
            m = np.eye(2) + np.column_stack([coef[terms.index((1, 0))], coef[terms.index((0, 1))]])
            out = replace(out, cd_deg=np.asarray(out.cd_deg) @ m, crpix=crpix - np.linalg.solve(m, c0))
    a, b = np.zeros((degree + 1, degree + 1)), np.zeros((degree + 1, degree + 1))
    for (p, r), (ca, cb) in zip(terms, coef):
        a[p, r], b[p, r] = ca, cb
    return replace(out, sip_a=a, sip_b=b)


def _sip_terms(xy: np.ndarray, q: np.ndarray, crpix: np.ndarray, size, lowest: int, deg: int):
    """Exponents ``(p, q)`` with ``lowest <= p + q <= deg`` and the coefficients (pixel units)
    of the polynomial in ``u = x + 1 - CRPIX`` taking ``xy`` to ``q`` (``q - xy``)."""
    scale = 1.0 / max(size)
    uu, vv = (xy[:, 0] + 1 - crpix[0]) * scale, (xy[:, 1] + 1 - crpix[1]) * scale
    terms = [(p, r) for p in range(deg + 1) for r in range(deg + 1 - p) if p + r >= lowest]
    design = np.column_stack([uu**p * vv**r for p, r in terms])
    coef, *_ = np.linalg.lstsq(design, q - xy, rcond=None)
    return terms, coef * np.array([scale ** (p + r) for p, r in terms])[:, None]


# --------------------------------------------------------------------------- FITS header cards
def fits_card(key: str, value, comment: str = "") -> str:
    """One 80-character FITS card ``KEY = value / comment``, formatted as astropy.io.fits formats it
    (fixed format: strings quoted from column 11, numbers and logicals right-justified to column 30,
    floats in at most 20 characters)."""
    if not (len(key) <= 8 and key == key.upper() and all(c.isalnum() or c in "-_" for c in key)):
        raise ValueError(f"FITS keyword {key!r}: at most 8 characters, upper case, digits, '-' or '_'")
    if isinstance(value, (bool, np.bool_)):
        text = f"{'T' if value else 'F':>20}"
    elif isinstance(value, (int, np.integer)):
        text = f"{int(value):>20d}"
    elif isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            raise ValueError(f"FITS card {key}: {value!r} is not a finite number")
        text = f"{_fits_float(float(value)):>20}"
    elif isinstance(value, str):
        text = f"'{value.replace(chr(39), chr(39) * 2):8}'"
        text = f"{text:20}"
    else:
        raise TypeError(f"FITS card {key}: value of type {type(value).__name__}")
    card = f"{key:8}= {text}" + (f" / {comment}" if comment else "")
    if len(text) > 70 or not card.isascii() or not card.isprintable():
        raise ValueError(f"FITS card {key}: {value!r} is not printable ASCII of at most 68 characters")
    return card[:80].ljust(80)


def _fits_float(value: float) -> str:
    """``repr`` of ``value`` with ``E`` and at most 20 characters (digits of the significand cut, as
    astropy.io.fits does): ``1.0``, ``-3.6502936633906E-07``."""
    text = repr(value).upper()
    if "." not in text and "E" not in text:
        text += ".0"  # a float stays a float for the reader
    if len(text) > 20:
        e = text.find("E")
        text = text[:20] if e < 0 else text[:20 - (len(text) - e)] + text[e:]
    return text


def fits_header_bytes(cards) -> bytes:
    """A FITS primary header without data (``SIMPLE``, ``BITPIX`` 8, ``NAXIS`` 0, then ``cards``,
    ``(keyword, value[, comment])`` each, then ``END``), padded to whole 2880-byte blocks."""
    lines = [fits_card("SIMPLE", True, "conforms to FITS standard"), fits_card("BITPIX", 8, "array data type"),
             fits_card("NAXIS", 0, "number of array dimensions")]
    seen = {"SIMPLE", "BITPIX", "NAXIS"}
    for key, value, *comment in cards:
        if key in seen:
            raise ValueError(f"FITS keyword {key} twice in one header")
        seen.add(key)
        lines.append(fits_card(key, value, *comment))
    text = "".join(lines) + "END".ljust(80)
    return (text + " " * (-len(text) % 2880)).encode("ascii")


def wcs_header_bytes(wcs: TanSipWcs, extra=()) -> bytes:
    """The WCS file's bytes: a header-only FITS file with ``wcs``'s cards and then ``extra`` cards
    (``(keyword, value[, comment])``: provenance, time cards)."""
    return fits_header_bytes([*wcs.cards(), *extra])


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
