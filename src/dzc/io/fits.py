"""Read DZC frames from FITS files and write simulated frames.

Pixel convention: the returned ``data`` is indexed ``data[y, x]`` with
0-based x = column and y = row, (0, 0) the centre of the first pixel.  FITS
pixel (1, 1) (``NAXIS1`` counts x) is our (0, 0); WCS keywords in the header
(CRPIX etc.) stay 1-based and must be converted where they are used, once
(subtract 1).

Data are read memory-mapped with the raw values and scaled here
(``value = BZERO + BSCALE * raw``, integer ``BLANK`` -> NaN), so only the
selected image (or cube plane) is read and converted, once, to float32.

Time: ``time_utc`` is ISO 8601 UTC at mid-exposure (``YYYY-MM-DDThh:mm:ss.ssssss``).
Priority: ``DATE-MID`` (ISO), then ``MJD-MID``, then ``DATE-OBS`` (or
``MJD-OBS``): when ``EXPTIME`` (or ``EXPOSURE``) is present DATE-OBS is taken
as the exposure start and EXPTIME/2 is added; without it DATE-OBS is used as
is.  ``TIMESYS`` (default UTC) gives the scale of these keywords.
``time_note`` says which rule applied.  With an instrument profile the
keywords, the shutter delay and the start convention are the profile's:
:func:`exposure_time` (mid = start + shutter delay + EXPTIME/2).

Errors: every problem is a :class:`FitsError` naming the file, on one line.
A corrupt header card (astropy's ``VerifyError``, raised lazily when a value
is first used) is caught when the header is read, every card parsed there,
and becomes :class:`FitsHeaderError`: bad input (``dzc solve`` exit 2), where
unreadable pixel data make a failed frame.
"""

from __future__ import annotations

import contextlib
import os
import threading
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from astropy.io import fits
from astropy.io.fits.verify import VerifyError

from ..errors import DzcError
from ..atomic import atomic_write_with

__all__ = ["FitsError", "FitsHeaderError", "FitsFrame", "read_fits_image", "read_fits_header", "write_fits_image",
           "frame_time_utc", "ExposureTime", "exposure_time"]

_OPEN_LOCK = threading.RLock()
_IMAGE_HDUS = (fits.PrimaryHDU, fits.ImageHDU, fits.CompImageHDU)
_TIME_SCALES = {"UTC": "utc", "TT": "tt", "TAI": "tai", "TDB": "tdb", "TCG": "tcg", "TCB": "tcb", "UT1": "ut1"}


class FitsError(DzcError, ValueError):
    """A FITS file cannot be used as a frame; the message names the file and the problem."""


class FitsHeaderError(FitsError):
    """A header card is corrupt (astropy's ``VerifyError``) or a keyword the instrument needs is missing or bad.

    Bad input, not a bad frame: ``dzc solve`` stops with exit status 2.
    ``path`` is the file, ``problem`` the message without it.
    """

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = " ".join(str(problem).split())
        super().__init__(f"{self.path}: {self.problem}")


def _verify_message(exc: Exception) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    text = text.split(", fix it first")[0]  # astropy's advice is for its own API, not for a dzc user
    return text if len(text) <= 160 else text[:157] + "..."


def _parse_all_cards(header: fits.Header, name: str) -> None:
    """Parse every card now: astropy parses values lazily and raises ``VerifyError`` on first use."""
    for index, card in enumerate(header.cards):
        try:
            card.value  # noqa: B018 (the parse is the point)
        except VerifyError as exc:
            raise FitsHeaderError(name, f"corrupt FITS header card {index + 1} ({_verify_message(exc)})") from None


@dataclass(frozen=True)
class FitsFrame:
    """One image read from a FITS file.

    Attributes
    ----------
    data : numpy.ndarray
        2-D float32 array in physical units (BZERO/BSCALE applied), ``data[y, x]``.
    header : astropy.io.fits.Header
        Header of the HDU the image came from.
    time_utc : str or None
        Mid-exposure time, ISO 8601 UTC, or None when the header has no usable time.
    time_note : str
        How ``time_utc`` was obtained (or why it is None).
    """

    data: np.ndarray
    header: fits.Header
    time_utc: str | None
    time_note: str


def _select_hdu(hdul: fits.HDUList, hdu: int | str | None, name: str) -> fits.hdu.base._BaseHDU:
    if hdu is not None:
        try:
            chosen = hdul[hdu]
        except (KeyError, IndexError) as exc:
            raise FitsError(f"{name}: no HDU {hdu!r} ({len(hdul)} HDUs in file)") from exc
        if not isinstance(chosen, _IMAGE_HDUS) or chosen.header.get("NAXIS", 0) < 2:
            raise FitsError(f"{name}: HDU {hdu!r} holds no image of 2 or more dimensions")
        return chosen
    for candidate in hdul:
        if isinstance(candidate, _IMAGE_HDUS) and _naxis(candidate) >= 2:
            return candidate
    raise FitsError(f"{name}: no image HDU with 2-D data")


def _naxis(h: fits.hdu.base._BaseHDU) -> int:
    if isinstance(h, fits.CompImageHDU):
        return int(h.header.get("NAXIS", 0))
    shape = [int(h.header.get(f"NAXIS{i}", 0)) for i in range(1, int(h.header.get("NAXIS", 0)) + 1)]
    return len(shape) if shape and all(n > 0 for n in shape) else 0


def read_fits_image(path: str | os.PathLike, hdu: int | str | None = None, plane: int | None = None,
                    out: Callable[[tuple[int, ...]], np.ndarray] | None = None) -> FitsFrame:
    """Read one 2-D image (or one plane of a cube) from a FITS file.

    Parameters
    ----------
    path : str or os.PathLike
        FITS file (``.fits``, ``.fit``, ``.fz`` compressed, ...).
    hdu : int or str, optional
        HDU index or EXTNAME; default: the first image HDU with >= 2-D data.
    plane : int, optional
        Plane index for a 3-D cube (``data[plane]``, i.e. FITS NAXIS3 = plane + 1);
        required for cubes.  ``0`` is accepted for 2-D images.
    out : callable, optional
        Given the image's shape, returns a C-contiguous float32 array of that shape to convert the
        pixels into (a buffer reused from frame to frame saves the page faults of a fresh one); the
        returned ``data`` is then that array.  Default: a new array.

    Returns
    -------
    FitsFrame
        ``data`` float32 ``[y, x]`` with 0-based pixel indices, header, time.

    Raises
    ------
    FitsError
        Missing, empty, truncated or non-FITS file; no image HDU; cube
        without ``plane`` or plane out of range; all pixels zero or NaN.
    """
    name = os.fspath(path)
    with _opened(name, "image") as hdul:
        chosen = _select_hdu(hdul, hdu, name)
        header = chosen.header.copy()
        _parse_all_cards(header, name)
        raw = chosen.data
        if raw is None:
            raise FitsError(f"{name}: selected HDU has no data")
        data = _plane(np.asarray(raw), plane, name)
        data = _scale(data, header, None if out is None else out(data.shape))
    _check_not_empty(data, name)
    time_utc, note = frame_time_utc(header)
    return FitsFrame(data=data, header=header, time_utc=time_utc, time_note=note)


def read_fits_header(path: str | os.PathLike, hdu: int | str | None = None) -> fits.Header:
    """The header of the image HDU :func:`read_fits_image` would read, every card parsed (no pixel data read).

    Raises
    ------
    FitsHeaderError
        A corrupt card.
    FitsError
        Missing, non-FITS or truncated file, no image HDU.
    """
    name = os.fspath(path)
    with _opened(name, "file") as hdul:
        header = _select_hdu(hdul, hdu, name).header.copy()
        _parse_all_cards(header, name)
    return header


@contextlib.contextmanager
def _opened(name: str, what: str):
    """``fits.open`` read-only and memory-mapped, every astropy failure inside as one FitsError naming the file."""
    if not os.path.isfile(name):
        raise FitsError(f"{name}: no such file")
    try:
        # one file at a time: warnings.catch_warnings swaps the process's filters (not thread-safe),
        # and frames read on several threads (dzc.io.load) would leave them swapped
        with _OPEN_LOCK, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with fits.open(name, memmap=True, do_not_scale_image_data=True, mode="readonly") as hdul:
                yield hdul
    except FitsError:
        raise
    except VerifyError as exc:  # a mandatory card (NAXISn, BITPIX) that astropy cannot parse
        raise FitsHeaderError(name, f"corrupt FITS header ({_verify_message(exc)})") from None
    except Exception as exc:  # astropy raises OSError, TypeError, ValueError for broken files
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise FitsError(f"{name}: not a readable FITS {what} (truncated or corrupt?): {msg}") from exc


@dataclass(frozen=True)
class ExposureTime:
    """When a frame was exposed (ISO 8601 UTC strings with microseconds).

    Attributes
    ----------
    start_utc : str
        Exposure start: the header's start keyword plus the shutter delay.
    exposure_s : float
        Exposure length.
    mid_utc : str
        Mid-exposure, ``start_utc + exposure_s / 2``: the instant of a star's centroid.
    """

    start_utc: str
    exposure_s: float
    mid_utc: str


def exposure_time(header: Mapping[str, Any], name: str, date_key: str = "DATE-OBS", time_key: str | None = None,
                  exptime_key: str = "EXPTIME", shutter_delay_s: float = 0.0) -> ExposureTime:
    """Exposure start and mid-exposure from an instrument's header keywords (FITS: DATE-OBS is the start).

    ``mid = DATE-OBS + shutter_delay_s + EXPTIME / 2``: the shutter opens
    ``shutter_delay_s`` after the time stamp the camera writes.  ``time_key``
    (e.g. ``TIME-OBS``) is appended when ``date_key`` holds only the date.
    ``TIMESYS`` (default UTC) gives the scale.

    Raises
    ------
    FitsHeaderError
        A keyword missing, empty or unparseable, naming the file and the keyword.
    """
    from astropy.time import Time, TimeDelta

    def need(key):
        if key not in header or not str(header[key]).strip():
            raise FitsHeaderError(name, f"missing header keyword {key}")
        return header[key]

    value = _iso(str(need(date_key)))
    if time_key is not None:
        value = f"{value.split('T')[0]}T{str(need(time_key)).strip()}"
    scale = _TIME_SCALES.get(str(header.get("TIMESYS", "UTC")).strip().upper() or "UTC")
    if scale is None:
        raise FitsHeaderError(name, f"TIMESYS {header['TIMESYS']!r} is not a time scale dzc knows")
    try:
        start = Time(value, format="isot", scale=scale) + TimeDelta(shutter_delay_s, format="sec")
    except ValueError:
        raise FitsHeaderError(name, f"{date_key}{' + ' + time_key if time_key else ''} {value[:40]!r} is not "
                              "an ISO 8601 date and time") from None
    raw = need(exptime_key)
    try:
        exposure_s = float(raw)
    except (TypeError, ValueError):
        exposure_s = float("nan")
    if isinstance(raw, bool) or not (np.isfinite(exposure_s) and 0 <= exposure_s <= 86400):
        raise FitsHeaderError(name, f"{exptime_key} {raw!r} is not an exposure in seconds")
    mid = start + TimeDelta(exposure_s / 2.0, format="sec")
    return ExposureTime(_iso_utc(start), exposure_s, _iso_utc(mid))


def _iso_utc(t) -> str:
    """ISO 8601 UTC with microseconds (astropy's default ``isot`` keeps milliseconds only)."""
    t = t.utc
    t.precision = 6
    return t.isot


def _plane(raw: np.ndarray, plane: int | None, name: str) -> np.ndarray:
    # drop degenerate leading axes (e.g. NAXIS3 = 1)
    while raw.ndim > 2 and raw.shape[0] == 1 and plane is None:
        raw = raw[0]
    if raw.ndim == 2:
        if plane not in (None, 0):
            raise FitsError(f"{name}: plane={plane!r} requested but the image is 2-D")
        return raw
    if raw.ndim == 3:
        if plane is None:
            raise FitsError(f"{name}: data is a 3-D cube of {raw.shape[0]} planes; pass plane=0..{raw.shape[0] - 1}")
        if not (isinstance(plane, (int, np.integer)) and 0 <= plane < raw.shape[0]):
            raise FitsError(f"{name}: plane={plane!r} out of range 0..{raw.shape[0] - 1}")
        return raw[plane]
    raise FitsError(f"{name}: data has {raw.ndim} dimensions {raw.shape}; expected 2-D or a 3-D cube")


#: Rows converted per block in :func:`_scale` (a block of a 4096-px frame stays in the CPU cache
#: between the multiply and the add).
_SCALE_BLOCK_ROWS = 32
#: Stride of the subsample that shows a frame is neither all NaN nor all zero (every pixel is looked at
#: only when that subsample is).
_PROBE_STEP = 7


def _scale(raw: np.ndarray, header: fits.Header, data: np.ndarray | None = None) -> np.ndarray:
    """``BZERO + BSCALE * raw`` as float32, in one pass from the memory map (integer ``BLANK`` -> NaN).

    The byte swap of big-endian FITS data, the conversion and the scaling are one ufunc call per
    block of rows (numpy casts the raw values in its own small buffers), so the frame is read once
    and written once; the arithmetic is float32, as ``raw.astype(float32) * BSCALE + BZERO`` would be.
    ``data``: a float32 array of ``raw``'s shape to write into (default: a new one).
    """
    bscale = np.float32(float(header.get("BSCALE", 1.0)))
    bzero = np.float32(float(header.get("BZERO", 0.0)))
    blank = header.get("BLANK") if raw.dtype.kind in "iu" else None
    if data is None or data.shape != raw.shape or data.dtype != np.float32 or not data.flags.c_contiguous:
        data = np.empty(raw.shape, dtype=np.float32)  # the one copy out of the memory map
    if bscale == 1.0:
        if bzero == 0.0:
            np.copyto(data, raw, casting="unsafe")
        else:
            np.add(raw, bzero, out=data, dtype=np.float32, casting="unsafe")
    else:
        for r0 in range(0, raw.shape[0], _SCALE_BLOCK_ROWS):
            block = data[r0 : r0 + _SCALE_BLOCK_ROWS]
            np.multiply(raw[r0 : r0 + _SCALE_BLOCK_ROWS], bscale, out=block, dtype=np.float32, casting="unsafe")
            if bzero != 0.0:
                block += bzero
    if blank is not None:
        data[raw == int(blank)] = np.nan
    return data


def _check_not_empty(data: np.ndarray, name: str) -> None:
    """FitsError when every pixel is NaN (or infinite) or every finite pixel is zero.

    A sparse subsample with a finite non-zero pixel settles it; the whole frame is examined only
    when the subsample has none.
    """
    probe = data[::_PROBE_STEP, ::_PROBE_STEP]
    if np.any(np.isfinite(probe) & (probe != 0)):
        return
    finite = np.isfinite(data)
    if not finite.any():
        raise FitsError(f"{name}: all pixels are NaN (or infinite)")
    if not np.any(data[finite] != 0):
        raise FitsError(f"{name}: all pixels are zero")


def frame_time_utc(header: Mapping[str, Any]) -> tuple[str | None, str]:
    """Mid-exposure UTC from FITS time keywords.

    Parameters
    ----------
    header : Mapping
        FITS header (or dict) with DATE-MID / MJD-MID / DATE-OBS (+ TIME-OBS)
        / MJD-OBS, EXPTIME or EXPOSURE, TIMESYS.

    Returns
    -------
    (str or None, str)
        ISO 8601 UTC time with microseconds, and a note on the rule used.
    """
    from astropy.time import Time, TimeDelta

    timesys = str(header.get("TIMESYS", "UTC")).strip().upper() or "UTC"
    scale = _TIME_SCALES.get(timesys)
    sys_note = ""
    if scale is None:
        scale, sys_note = "utc", f"; unknown TIMESYS {timesys!r} taken as UTC"

    fmt = _iso_utc

    try:
        if "DATE-MID" in header and str(header["DATE-MID"]).strip():
            return fmt(Time(_iso(str(header["DATE-MID"])), format="isot", scale=scale)), "DATE-MID (mid-exposure)" + sys_note
        if "MJD-MID" in header:
            return fmt(Time(float(header["MJD-MID"]), format="mjd", scale=scale)), "MJD-MID (mid-exposure)" + sys_note
        start, key = None, None
        if "DATE-OBS" in header and str(header["DATE-OBS"]).strip():
            value = _iso(str(header["DATE-OBS"]))
            if "T" not in value:
                for tkey in ("TIME-OBS", "UTC-OBS", "UT", "UTSTART"):
                    if tkey in header and str(header[tkey]).strip():
                        value = f"{value}T{str(header[tkey]).strip()}"
                        key = f"DATE-OBS + {tkey}"
                        break
                else:
                    return None, f"DATE-OBS {header['DATE-OBS']!r} has no time of day" + sys_note
            start, key = Time(value, format="isot", scale=scale), key or "DATE-OBS"
        elif "MJD-OBS" in header:
            start, key = Time(float(header["MJD-OBS"]), format="mjd", scale=scale), "MJD-OBS"
        if start is None:
            return None, "no time keyword (DATE-MID, MJD-MID, DATE-OBS, MJD-OBS)"
        for ekey in ("EXPTIME", "EXPOSURE"):
            if ekey in header:
                exptime_s = float(header[ekey])
                if np.isfinite(exptime_s) and exptime_s >= 0:
                    mid = start + TimeDelta(exptime_s / 2.0, format="sec")
                    return fmt(mid), f"{key} taken as exposure start, + {ekey}/2 = {exptime_s / 2.0:g} s" + sys_note
        return fmt(start), f"{key} used as mid-exposure (no EXPTIME)" + sys_note
    except (ValueError, TypeError, VerifyError) as exc:
        return None, f"unparseable time keywords: {exc}".splitlines()[0]


def _iso(value: str) -> str:
    """Normalise FITS date strings ('YYYY-MM-DD[Thh:mm:ss]' or old 'DD/MM/YY')."""
    value = value.strip().rstrip("Z")
    if "/" in value and len(value) == 8:
        dd, mm, yy = value.split("/")
        value = f"19{yy}-{mm}-{dd}"
    return value.replace(" ", "T")


def write_fits_image(path: str | os.PathLike, data_uint16: np.ndarray, header_dict: Mapping[str, Any] | None = None) -> Path:
    """Write a uint16 image atomically (temporary file, then ``os.replace``).

    The data are stored as BITPIX 16 with BZERO = 32768 (the FITS convention
    for unsigned 16-bit), ``data_uint16[y, x]`` becoming FITS pixel (x+1, y+1).

    Parameters
    ----------
    path : str or os.PathLike
        Output file (its directory is created if missing).
    data_uint16 : numpy.ndarray
        2-D (or 3-D cube) array of uint16, or integers within 0..65535.
    header_dict : Mapping, optional
        Keyword -> value, or keyword -> (value, comment).

    Returns
    -------
    pathlib.Path
        The written path.
    """
    arr = np.asarray(data_uint16)
    if arr.ndim not in (2, 3):
        raise FitsError(f"{os.fspath(path)}: data must be 2-D or 3-D, got shape {arr.shape}")
    if arr.dtype != np.uint16:
        if arr.dtype.kind not in "iu" or (arr.size and (arr.min() < 0 or arr.max() > 65535)):
            raise FitsError(f"{os.fspath(path)}: data must be uint16 (or integers in 0..65535), got {arr.dtype}")
        arr = arr.astype(np.uint16)
    out = Path(path)
    header = fits.Header()
    for key, value in (header_dict or {}).items():
        header[key] = tuple(value) if isinstance(value, (tuple, list)) else value
    hdu = fits.PrimaryHDU(data=arr, header=header)
    return atomic_write_with(out, lambda fh: hdu.writeto(fh, checksum=False))
