"""Read DZC frames from FITS files and write simulated frames.

Pixel convention: the returned ``data`` is indexed ``data[y, x]`` with
0-based x = column and y = row, (0, 0) the centre of the first pixel.  FITS
pixel (1, 1) (``NAXIS1`` counts x) is our (0, 0); WCS keywords in the header
(CRPIX etc.) stay 1-based and must be converted where they are used, once
(subtract 1).

Data are read with the raw values and scaled here (``value = BZERO + BSCALE * raw``, integer
``BLANK`` -> NaN), so only the selected image (or cube plane) is read and converted, once, to
float32; with ``keep_integers`` unsigned 16-bit, signed 16-bit and 8-bit frames without scaling or
BLANK stay integers (native byte order, exact values, half the memory of float32).

Time: ``time_utc`` is ISO 8601 UTC at mid-exposure (``YYYY-MM-DDThh:mm:ss.ssssss``).
Priority: ``DATE-MID`` (ISO), then ``MJD-MID``, then ``DATE-OBS`` (or
``MJD-OBS``): when ``EXPTIME`` (or ``EXPOSURE``) is present DATE-OBS is taken
as the exposure start and EXPTIME/2 is added; without it DATE-OBS is used as
is.  ``TIMESYS`` (default UTC) gives the scale of these keywords.
``time_note`` says which rule applied.  With an instrument profile the
keywords, the shutter delay and the start convention are the profile's:
:func:`exposure_time` (mid = start + shutter delay + EXPTIME/2).  UTC times
written ``YYYY-MM-DDThh:mm:ss[.f]`` are computed without astropy.time (ERFA, with
astropy's two-part arithmetic step by step: the same strings); other scales and
forms are astropy.time's.

Plain files (the primary HDU or the first image extension, BITPIX 8/16/32/64/-32/-64, no
compression, no groups, every card a standard ``KEYWORD = value``, COMMENT or HISTORY card) are read
here without astropy (its import costs ~0.25 s, once per process): the 2880-byte header blocks are
parsed as astropy parses them; unsigned 16-bit pixels are read by blocks of 1 MiB into a small scratch
buffer, each block converted into its place in the frame while it is in the CPU cache (one pass over
memory), other layouts memory-mapped with numpy.  Anything else (compressed images, other HDUs, HIERARCH or CONTINUE cards, a repeated keyword, a card
astropy would have to repair or reject, a truncated file) goes to ``astropy.io.fits``, which gives the
values or the error.

Errors: every problem is a :class:`FitsError` naming the file, on one line.
A corrupt header card (astropy's ``VerifyError``, raised lazily when a value
is first used) is caught when the header is read, every card parsed there,
and becomes :class:`FitsHeaderError`: bad input (``dzc solve`` exit 2), where
unreadable pixel data make a failed frame.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import threading
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DzcError
from ..atomic import atomic_write_with

__all__ = ["FitsError", "FitsHeaderError", "FitsFrame", "FitsHeader", "read_fits_image", "read_fits_header", "write_fits_image",
           "frame_time_utc", "ExposureTime", "exposure_time"]

_OPEN_LOCK = threading.RLock()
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


def _verify_error() -> type[Exception]:
    """astropy's ``VerifyError`` when astropy.io.fits is loaded (only its headers raise it), else a class
    nothing raises: an ``except`` clause names it without importing astropy."""
    module = sys.modules.get("astropy.io.fits.verify")
    return module.VerifyError if module is not None else _NeverRaised


class _NeverRaised(Exception):
    """Stands for astropy's ``VerifyError`` while astropy.io.fits is not loaded."""


def _parse_all_cards(header, name: str) -> None:
    """Parse every card now: astropy parses values lazily and raises ``VerifyError`` on first use."""
    from astropy.io.fits.verify import VerifyError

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
        2-D float32 array in physical units (BZERO/BSCALE applied), ``data[y, x]``; an integer array of
        the exact values where :func:`read_fits_image` was asked to ``keep_integers``.
    header : FitsHeader or astropy.io.fits.Header
        Header of the HDU the image came from: a :class:`FitsHeader` for a plain file (read without
        astropy), astropy's header otherwise; both are mappings keyword -> value.
    time_utc : str or None
        Mid-exposure time, ISO 8601 UTC, or None when the header has no usable time.
    time_note : str
        How ``time_utc`` was obtained (or why it is None).
    """

    data: np.ndarray
    header: Mapping[str, Any]
    time_utc: str | None
    time_note: str


def _select_hdu(hdul, hdu: int | str | None, name: str):
    """The HDU of an open ``astropy.io.fits.HDUList`` to read (see :func:`read_fits_image`)."""
    from astropy.io import fits

    image_hdus = (fits.PrimaryHDU, fits.ImageHDU, fits.CompImageHDU)
    if hdu is not None:
        try:
            chosen = hdul[hdu]
        except (KeyError, IndexError) as exc:
            raise FitsError(f"{name}: no HDU {hdu!r} ({len(hdul)} HDUs in file)") from exc
        if not isinstance(chosen, image_hdus) or chosen.header.get("NAXIS", 0) < 2:
            raise FitsError(f"{name}: HDU {hdu!r} holds no image of 2 or more dimensions")
        return chosen
    for candidate in hdul:
        if isinstance(candidate, image_hdus) and _naxis(candidate) >= 2:
            return candidate
    raise FitsError(f"{name}: no image HDU with 2-D data")


def _naxis(h) -> int:
    from astropy.io import fits

    if isinstance(h, fits.CompImageHDU):
        return int(h.header.get("NAXIS", 0))
    shape = [int(h.header.get(f"NAXIS{i}", 0)) for i in range(1, int(h.header.get("NAXIS", 0)) + 1)]
    return len(shape) if shape and all(n > 0 for n in shape) else 0


def read_fits_image(path: str | os.PathLike, hdu: int | str | None = None, plane: int | None = None,
                    out: Callable[[tuple[int, ...], np.dtype], np.ndarray] | None = None,
                    keep_integers: bool = False) -> FitsFrame:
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
        Given the image's shape and the dtype of ``data``, returns a C-contiguous array of that shape
        and dtype to convert the pixels into (a buffer reused from frame to frame saves the page faults
        of a fresh one); the returned ``data`` is then that array.  Default: a new array.
    keep_integers : bool
        Unsigned 16-bit (BITPIX 16, BZERO 32768), signed 16-bit (BZERO 0) and 8-bit (BZERO 0) images
        with BSCALE 1 and no BLANK come back as native uint16, int16 and uint8, their exact values
        (the detector takes them as they are: half the bytes of float32 to write and read again);
        any other image is float32 as without it.

    Returns
    -------
    FitsFrame
        ``data`` float32 (or an integer dtype, see ``keep_integers``) ``[y, x]`` with 0-based pixel
        indices, header, time.

    Raises
    ------
    FitsError
        Missing, empty, truncated or non-FITS file; no image HDU; cube
        without ``plane`` or plane out of range; all pixels zero or NaN.
    """
    name = os.fspath(path)
    plain = _plain_image(name, hdu)
    if plain is not None:
        header, raw = plain
        try:
            data = _convert(_plane(raw, plane, name), header, out, keep_integers)
        finally:
            if isinstance(raw, _FilePixels):
                raw.file.close()
            del raw  # a memory map closes with its last reference
        _check_not_empty(data, name)
        time_utc, note = frame_time_utc(header)
        return FitsFrame(data=data, header=header, time_utc=time_utc, time_note=note)
    with _opened(name, "image") as hdul:
        chosen = _select_hdu(hdul, hdu, name)
        header = chosen.header.copy()
        _parse_all_cards(header, name)
        raw = chosen.data
        if raw is None:
            raise FitsError(f"{name}: selected HDU has no data")
        data = _convert(_plane(np.asarray(raw), plane, name), header, out, keep_integers)
    _check_not_empty(data, name)
    time_utc, note = frame_time_utc(header)
    return FitsFrame(data=data, header=header, time_utc=time_utc, time_note=note)


def read_fits_header(path: str | os.PathLike, hdu: int | str | None = None) -> Mapping[str, Any]:
    """The header of the image HDU :func:`read_fits_image` would read, every card parsed (no pixel data read).

    Raises
    ------
    FitsHeaderError
        A corrupt card.
    FitsError
        Missing, non-FITS or truncated file, no image HDU.
    """
    name = os.fspath(path)
    plain = _complete(_plain_header(name, hdu), name)
    if plain is not None:
        return plain[0]
    with _opened(name, "file") as hdul:
        header = _select_hdu(hdul, hdu, name).header.copy()
        _parse_all_cards(header, name)
    return header


# --------------------------------------------------------------------------- plain files without astropy
_CARD = 80
_BLOCK = 2880
#: Header blocks searched for the END card (more: astropy decides).
_MAX_HEADER_BLOCKS = 100
_KEYWORD = re.compile(r"[A-Z0-9_-]{0,8} *")
#: A card's value field as astropy reads it: a quoted string ('' an escaped quote), a logical, an
#: integer or a real (D or E exponent, either case), then an optional comment.
_VALUE = re.compile(r" *(?:'(?P<s>(?:[^']|'')*)'|(?P<b>[TF])|(?P<i>[+-]?[0-9]+)|"
                    r"(?P<f>[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[EeDd][+-]?[0-9]+)?)) *(?:/.*)?")
_COMMENTARY = ("COMMENT", "HISTORY", "")
_DTYPES = {8: "u1", 16: ">i2", 32: ">i4", 64: ">i8", -32: ">f4", -64: ">f8"}
_END_CARD = "END".ljust(_CARD)


class FitsHeader(Mapping):
    """The header of a plain FITS image read without astropy: keyword -> value, as astropy's gives them.

    Values are ``str`` (trailing blanks dropped, ``''`` unescaped), ``bool``, ``int`` or ``float``;
    keywords are looked up in any case.  The commentary cards (COMMENT, HISTORY, blank keyword) are
    ``commentary`` (keyword, text) pairs, not keys.
    """

    def __init__(self, values: Mapping[str, Any], commentary: tuple[tuple[str, str], ...] = ()):
        self._values = dict(values)
        self.commentary = tuple(commentary)

    def __getitem__(self, key: str) -> Any:
        return self._values[key.upper() if isinstance(key, str) else key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def copy(self) -> FitsHeader:
        return FitsHeader(self._values, self.commentary)

    def __repr__(self) -> str:
        return f"FitsHeader({self._values!r})"


def _card_value(field: str) -> Any:
    """The value of a card's value field (after ``= ``); None where astropy would have a say (undefined,
    complex, malformed)."""
    m = _VALUE.fullmatch(field)
    if m is None:
        return None
    if m.group("s") is not None:
        return m.group("s").replace("''", "'").rstrip(" ")
    if m.group("b") is not None:
        return m.group("b") == "T"
    if m.group("i") is not None:
        return int(m.group("i"))
    return float(m.group("f").replace("D", "E").replace("d", "e"))


def _parse_header(fh, offset: int) -> tuple[FitsHeader, int] | None:
    """The header starting at byte ``offset`` and the offset of its data; None unless every card is
    a plain one (see the module docstring) and END ends it with blank padding."""
    values: dict[str, Any] = {}
    commentary = []
    fh.seek(offset)
    for n_blocks in range(1, _MAX_HEADER_BLOCKS + 1):
        block = fh.read(_BLOCK)
        if len(block) < _BLOCK or not block.isascii():
            return None
        text = block.decode("ascii")
        if not text.isprintable():
            return None
        for start in range(0, _BLOCK, _CARD):
            card = text[start : start + _CARD]
            if card == _END_CARD:
                if text[start + _CARD :].strip(" "):
                    return None  # bytes after END: astropy's to judge
                return FitsHeader(values, tuple(commentary)), offset + n_blocks * _BLOCK
            keyword = card[:8].rstrip(" ")
            if not _KEYWORD.fullmatch(card[:8]) or " " in keyword or keyword == "END":
                return None
            if keyword in _COMMENTARY:
                commentary.append((keyword, card[8:].rstrip(" ")))
                continue
            value = _card_value(card[10:]) if card[8:10] == "= " else None
            if value is None or keyword in values:
                return None  # HIERARCH, CONTINUE, undefined or odd values, repeated keywords: astropy's
            values[keyword] = value
    return None


def _int_card(header: FitsHeader, key: str, default: int | None = None) -> int | None:
    value = header.get(key, default)
    return value if type(value) is int else None


def _image_layout(header: FitsHeader) -> tuple[int, tuple[int, ...]] | None:
    """BITPIX and the axes (NAXIS1 first) of a primary HDU or IMAGE extension; None for anything else."""
    bitpix, naxis = _int_card(header, "BITPIX"), _int_card(header, "NAXIS")
    if bitpix not in _DTYPES or naxis is None or not 0 <= naxis <= 999 or "GROUPS" in header:
        return None
    axes = tuple(_int_card(header, f"NAXIS{i}") for i in range(1, naxis + 1))
    if any(n is None or n < 0 for n in axes):
        return None
    if "XTENSION" in header and (header["XTENSION"] != "IMAGE" or _int_card(header, "PCOUNT", 0) != 0
                                 or _int_card(header, "GCOUNT", 1) != 1):
        return None
    return bitpix, axes


def _is_image(axes: tuple[int, ...]) -> bool:
    return len(axes) >= 2 and all(n > 0 for n in axes)


def _plain_header(name: str, hdu: int | str | None) -> tuple[FitsHeader, int, int, tuple[int, ...]] | None:
    """(header, data offset, BITPIX, axes) of the image HDU to read in a plain file: the primary HDU, or
    the first extension after a primary without data; None where astropy must read the file."""
    if not (hdu is None or (type(hdu) is int and hdu in (0, 1))) or not os.path.isfile(name):
        return None
    try:
        with open(name, "rb") as fh:
            parsed = _parse_header(fh, 0)
            if parsed is None or parsed[0].get("SIMPLE") is not True:
                return None
            header, offset = parsed
            layout = _image_layout(header)
            if layout is None or "XTENSION" in header:
                return None
            if hdu == 0 or (hdu is None and _is_image(layout[1])):
                return (header, offset, *layout) if _is_image(layout[1]) else None
            if layout[1]:  # primary data before the extension: astropy's
                return None
            parsed = _parse_header(fh, offset)
            if parsed is None or parsed[0].get("XTENSION") != "IMAGE":
                return None
            header, offset = parsed
            layout = _image_layout(header)
            return (header, offset, *layout) if layout is not None and _is_image(layout[1]) else None
    except OSError:
        return None


def _complete(found: tuple[FitsHeader, int, int, tuple[int, ...]] | None, name: str):
    """``found`` (see :func:`_plain_header`) when the file holds all of its pixels, else None (astropy
    words the truncation)."""
    if found is None:
        return None
    _, offset, bitpix, axes = found
    try:
        size = os.path.getsize(name)
    except OSError:
        return None
    return found if size >= offset + abs(bitpix) // 8 * int(np.prod(axes, dtype=np.int64)) else None


def _plain_image(name: str, hdu: int | str | None) -> tuple[FitsHeader, np.ndarray | _FilePixels] | None:
    """The header and the raw pixels (``[..., y, x]``, FITS byte order) of a plain file: unsigned 16-bit
    ones to be read by blocks (:class:`_FilePixels`, the file open, nothing read yet), the others
    memory-mapped; None where astropy must read it (a truncated file among them: astropy words the error)."""
    found = _complete(_plain_header(name, hdu), name)
    if found is None:
        return None
    header, offset, bitpix, axes = found
    dtype, shape = np.dtype(_DTYPES[bitpix]), tuple(reversed(axes))
    try:
        if _unsigned16_layout(header, bitpix):
            file = open(name, "rb", buffering=0)  # read_fits_image closes it
            return header, _FilePixels(file, name, offset, dtype, shape)
        return header, np.asarray(np.memmap(name, dtype=dtype, mode="r", offset=offset, shape=shape))
    except (OSError, ValueError):
        return None


def _unsigned16_layout(header: FitsHeader, bitpix: int) -> bool:
    """Whether the pixels are unsigned 16-bit (BITPIX 16, BZERO 32768, BSCALE 1), read by blocks.

    Only there is reading by blocks a win (its sign flip is done in place in the cached block); the
    copies and casts of other layouts take as long or longer than from a memory map, once the file's
    pages are mapped by 2 MiB folios or runs of them (a file written in large writes): measured
    20-45 % longer for int16, uint8, float32 and float64 frames of 16-64 MB.
    """
    try:
        return bitpix == 16 and float(header.get("BSCALE", 1.0)) == 1.0 and float(header.get("BZERO", 0.0)) == 32768.0
    except (TypeError, ValueError):
        return False


#: Bytes of a plain file's pixels read per block (:meth:`_FilePixels.blocks`): a block is converted into
#: its place in the frame while it is still in the CPU cache, so a frame costs one pass over memory (the
#: page cache read, the frame written) and no page faults (a memory map of a file cached in small pages
#: costs ~500 per 32 MB frame).  Measured on 4096 x 4096 uint16 frames, 128 KiB - 4 MiB: 1 MiB and more
#: the fastest (fewer system calls), 20-25 % less than the xor from a memory map, one or two processes.
_READ_BLOCK_BYTES = 1 << 20


class _FilePixels:
    """The raw pixels of a plain file (FITS byte order, ``[..., y, x]``), read block by block as they are
    converted.

    ``dtype``, ``shape``, ``ndim`` and ``[i]`` (plane ``i``, not read either) are those of the array a memory
    map of the pixels would be; ``file`` is the open file (unbuffered), ``offset`` the pixels' first byte.
    """

    def __init__(self, file, name: str, offset: int, dtype: np.dtype, shape: tuple[int, ...]):
        self.file, self.name, self.offset, self.dtype, self.shape = file, name, offset, dtype, shape

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __getitem__(self, index: int) -> _FilePixels:
        plane_bytes = self.dtype.itemsize * int(np.prod(self.shape[1:], dtype=np.int64))
        return _FilePixels(self.file, self.name, self.offset + int(index) * plane_bytes, self.dtype, self.shape[1:])

    def blocks(self, data: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(raw block, its place in ``data``) pairs, in order, covering the pixels: 1-D arrays, the raw
        block a scratch array reused from block to block (the consumer may overwrite it); ``data`` is
        C-contiguous, of ``shape``."""
        flat = data.reshape(-1)
        step = max(1, _READ_BLOCK_BYTES // self.dtype.itemsize)
        scratch = np.empty(min(step, flat.size), dtype=self.dtype)
        self.file.seek(self.offset)
        for start in range(0, flat.size, step):
            block = scratch[: min(step, flat.size - start)]
            self._fill(block)
            yield block, flat[start : start + block.size]

    def _fill(self, block: np.ndarray) -> None:
        """``block`` read from the file's current position: FitsError when the file ends first (it was
        cut short since its size was checked) or cannot be read."""
        view, done = memoryview(block).cast("B"), 0
        try:
            while done < len(view):
                n = self.file.readinto(view[done:])
                if not n:
                    raise FitsError(f"{self.name}: not a readable FITS image (truncated or corrupt?): the file "
                                    "ends within its pixel data")
                done += n
        except OSError as exc:
            raise FitsError(f"{self.name}: not a readable FITS image (truncated or corrupt?): {exc}") from exc


def _blocks(raw: np.ndarray | _FilePixels, data: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray, bool]]:
    """(raw block, its place in ``data``, whether the block is a scratch copy the consumer may overwrite):
    the blocks of a plain file as they are read, or the whole of an array (a memory map, astropy's
    array; left as it is)."""
    if isinstance(raw, _FilePixels):
        for block, place in raw.blocks(data):
            yield block, place, True
    else:
        yield raw, data, False


@contextlib.contextmanager
def _opened(name: str, what: str):
    """``fits.open`` read-only and memory-mapped, every astropy failure inside as one FitsError naming the file."""
    if not os.path.isfile(name):
        raise FitsError(f"{name}: no such file")
    from astropy.io import fits
    from astropy.io.fits.verify import VerifyError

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


@dataclass(frozen=True)
class _Utc:
    """A UTC instant as astropy holds it (two-part JD, normalised by :func:`_day_frac`): the UTC times of
    :func:`frame_time_utc` without astropy.time (its import costs ~0.2 s), computed step by step as
    astropy 8 computes them, so that the strings are astropy's to the last digit."""

    jd1: float
    jd2: float


#: ``YYYY-MM-DDThh:mm:ss[.f...]``: what astropy's fast ``isot`` parser reads (the rest is astropy's).
_ISOT = re.compile(r"([0-9]{4})-([0-9]{2})-([0-9]{2})T([0-9]{2}):([0-9]{2}):([0-9]{2})(?:\.([0-9]+))?")
#: Years read without astropy.time (beyond them ERFA may warn of a dubious year: astropy's to word).
_UTC_YEARS = (1972, 2030)


def _two_sum(a: float, b: float) -> tuple[float, float]:
    """``a + b`` and its rounding error (Shewchuk), as ``astropy.time.utils.two_sum``."""
    x = a + b
    eb = x - a
    ea = x - eb
    return x, (a - ea) + (b - eb)


def _split(a: float) -> tuple[float, float]:
    c = 134217729.0 * a  # 2**27 + 1
    high = c - (c - a)
    return high, a - high


def _two_product(a: float, b: float) -> tuple[float, float]:
    """``a * b`` and its rounding error, as ``astropy.time.utils.two_product``."""
    x = a * b
    ah, al = _split(a)
    bh, bl = _split(b)
    y = x - ah * bh
    y -= al * bh
    y -= ah * bl
    return x, al * bl - y


def _day_frac(val1: float, val2: float, divisor: float | None = None) -> tuple[float, float]:
    """``astropy.time.utils.day_frac`` (astropy 8) for scalars: the sum (divided by ``divisor``) as a
    whole number and a fraction within +-0.5, exactly."""
    sum12, err12 = _two_sum(val1, val2)
    if divisor is not None:
        q1 = sum12 / divisor
        p1, p2 = _two_product(q1, divisor)
        d1, d2 = _two_sum(sum12, -p1)
        d2 += err12
        d2 -= p2
        sum12, err12 = _two_sum(q1, (d1 + d2) / divisor)
    day = float(np.round(sum12))
    frac, check = _two_sum(sum12 - day, err12)
    day += float(np.round(frac) if frac * np.sign(check) != 0.5 else np.round(frac + 2 * check))
    return day, (sum12 - day) + err12


def _utc_from_isot(value: str) -> _Utc | None:
    """The UTC instant of ``value`` as astropy's fast ``isot`` parser and ``dtf2d`` give it; None for
    anything else (other forms, leap seconds, invalid dates, years outside ``_UTC_YEARS``)."""
    import erfa

    m = _ISOT.fullmatch(value)
    if m is None or not _UTC_YEARS[0] <= int(m.group(1)) <= _UTC_YEARS[1] or int(m.group(6)) >= 60:
        return None
    frac, mult = 0.0, 0.1
    for digit in m.group(7) or "":  # summed digit by digit, as astropy's C parser does
        frac += int(digit) * mult
        mult /= 10.0
    from ..eop import earth_orientation

    earth_orientation()  # ERFA's leap seconds brought up to date, as astropy does
    try:
        jd1, jd2 = erfa.dtf2d("UTC", *(int(g) for g in m.groups()[:5]), float(int(m.group(6))) + frac)
    except ValueError:
        return None
    return _Utc(*_day_frac(float(jd1), float(jd2)))


def _isot_time(value: str, scale: str):
    """The instant of an ISO 8601 string: a :class:`_Utc` for plain UTC strings, else an astropy
    ``Time``; ValueError if it is none."""
    utc = _utc_from_isot(value) if scale == "utc" else None
    if utc is not None:
        return utc
    from astropy.time import Time

    return Time(value, format="isot", scale=scale)


def _mjd_time(mjd: float, scale: str):
    from astropy.time import Time

    return Time(mjd, format="mjd", scale=scale)


def _plus_s(t, seconds: float):
    """``t`` plus ``seconds`` of elapsed time: through TAI, as ``Time + TimeDelta(seconds, format="sec")``."""
    if not isinstance(t, _Utc):
        from astropy.time import TimeDelta

        return t + TimeDelta(seconds, format="sec")
    import erfa

    dt1, dt2 = _day_frac(float(seconds), 0.0, divisor=86400.0)
    tai1, tai2 = _day_frac(*(float(v) for v in erfa.utctai(t.jd1, t.jd2)))
    tai1, tai2 = _day_frac(tai1 + dt1, tai2 + dt2)
    return _Utc(*_day_frac(*(float(v) for v in erfa.taiutc(tai1, tai2))))


def _iso_utc(t) -> str:
    """ISO 8601 UTC with microseconds (astropy's default ``isot`` keeps milliseconds only)."""
    if isinstance(t, _Utc):
        from ..eop import utc_isot  # erfa.d2dtf, formatted as astropy's isot

        return utc_isot(t.jd1, t.jd2)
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


#: Pixels converted per step in :func:`_scaled` (whole rows: 32 of a 4096-px frame; a step stays in the
#: CPU cache between the multiply and the add).
_SCALE_BLOCK_PIXELS = 1 << 17
#: Pixels per step of :func:`_unsigned16` (its uint16 buffer stays in the CPU cache).
_U16_BLOCK_PIXELS = 1 << 18
#: The sign bit of a big-endian 16-bit pixel as the native uint16 with the same bytes.
_RAW_SIGN_BIT = np.array(0x8000, dtype=">u2").view(np.uint16)[()]
#: Stride of the rows that show a frame is neither all NaN nor all zero (every pixel is looked at only
#: when those rows are): whole rows are contiguous, a strided subsample of columns touches a cache line
#: per value.
_PROBE_ROW_STEP = 97


def _integer_dtype(raw: np.ndarray, header: Mapping[str, Any]) -> np.dtype | None:
    """The native integer dtype that holds ``raw``'s physical values exactly (unsigned 16-bit: BZERO
    32768; signed 16-bit and 8-bit: BZERO 0; BSCALE 1 and no BLANK for all), else None."""
    if header.get("BLANK") is not None or float(header.get("BSCALE", 1.0)) != 1.0:
        return None
    bzero = float(header.get("BZERO", 0.0))
    if raw.dtype == np.dtype(">i2"):
        return np.dtype(np.uint16) if bzero == 32768.0 else np.dtype(np.int16) if bzero == 0.0 else None
    if raw.dtype == np.dtype(np.uint8) and bzero == 0.0:
        return np.dtype(np.uint8)
    return None


def _convert(raw: np.ndarray, header: Mapping[str, Any], out, keep_integers: bool) -> np.ndarray:
    """The physical pixel values of ``raw`` (FITS byte order: a plain file's pixels or astropy's array) in
    ``out(shape, dtype)`` (or a new array): float32 (:func:`_scale`), or the exact native integers of
    :func:`_integer_dtype` with ``keep_integers``."""
    dtype = _integer_dtype(raw, header) if keep_integers and raw.ndim == 2 else None
    if dtype is None:
        return _scale(raw, header, None if out is None else out(raw.shape, np.dtype(np.float32)))
    data = _target(None if out is None else out(raw.shape, dtype), raw.shape, dtype)
    for block, place, scratch in _blocks(raw, data):
        if dtype == np.uint16:
            _unsigned16(block, place, scratch)
        else:
            np.copyto(place, block)
    return data


def _target(data: np.ndarray | None, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """``data`` when it is a C-contiguous array of ``shape`` and ``dtype`` (a caller's buffer), else a new one."""
    if data is None or data.shape != shape or data.dtype != dtype or not data.flags.c_contiguous:
        return np.empty(shape, dtype=dtype)
    return data


def _scale(raw: np.ndarray, header: Mapping[str, Any], data: np.ndarray | None = None) -> np.ndarray:
    """``BZERO + BSCALE * raw`` as float32, in one pass over the pixels (integer ``BLANK`` -> NaN).

    The byte swap of big-endian FITS data, the conversion and the scaling are one ufunc call per
    block (numpy casts the raw values in its own small buffers), so the frame is written once; the
    arithmetic is float32, as ``raw.astype(float32) * BSCALE + BZERO`` would be.
    ``data``: a float32 array of ``raw``'s shape to write into (default: a new one).
    """
    bscale = np.float32(float(header.get("BSCALE", 1.0)))
    bzero = np.float32(float(header.get("BZERO", 0.0)))
    blank = header.get("BLANK") if raw.dtype.kind in "iu" else None
    data = _target(data, raw.shape, np.dtype(np.float32))
    unsigned = bscale == 1.0 and bzero == 32768.0 and raw.dtype == np.dtype(">i2") and raw.ndim == 2
    for block, place, scratch in _blocks(raw, data):
        blanks = None if blank is None else block == int(blank)  # before a scratch block is overwritten
        if unsigned:
            _unsigned16(block, place, scratch)
        elif bscale == 1.0:
            if bzero == 0.0:
                np.copyto(place, block, casting="unsafe")
            else:
                np.add(block, bzero, out=place, dtype=np.float32, casting="unsafe")
        else:
            _scaled(block, place, bscale, bzero)
        if blanks is not None:
            place[blanks] = np.nan
    return data


def _scaled(raw: np.ndarray, data: np.ndarray, bscale: np.float32, bzero: np.float32) -> None:
    """``bzero + bscale * raw`` into float32 ``data`` (same shape) by steps of whole rows along the first axis."""
    step = max(1, _SCALE_BLOCK_PIXELS // max(int(np.prod(raw.shape[1:], dtype=np.int64)), 1))
    for r0 in range(0, raw.shape[0], step):
        block = data[r0 : r0 + step]
        np.multiply(raw[r0 : r0 + step], bscale, out=block, dtype=np.float32, casting="unsafe")
        if bzero != 0.0:
            block += bzero


def _unsigned16(raw: np.ndarray, data: np.ndarray, scratch: bool) -> None:
    """``32768 + raw`` of big-endian int16 pixels (the FITS form of unsigned 16-bit), exact, into ``data``
    (native uint16 or float32, same shape): the sign bit flipped, the bytes swapped.

    A ``scratch`` block (ours to overwrite) has its sign bits flipped in place, then numpy's byte-swapping
    copy (vectorised) writes ``data``: ~25 % less than an xor reading the big-endian values through numpy's
    cast buffers.  Another array (astropy's) is left as it is: by steps of rows, the sign bit flipped into a
    small native uint16 buffer, then copied (~15 % less than numpy's cast and add of the swapped int16).
    """
    if scratch:
        native = raw.view(np.uint16)
        np.bitwise_xor(native, _RAW_SIGN_BIT, out=native)
        np.copyto(data, raw.view(">u2"))
        return
    unsigned = raw.view(">u2")
    if data.dtype == np.uint16:
        np.bitwise_xor(unsigned, np.uint16(0x8000), out=data)
        return
    rows = max(1, _U16_BLOCK_PIXELS // max(int(np.prod(raw.shape[1:], dtype=np.int64)), 1))
    buf = np.empty((min(rows, raw.shape[0]), *raw.shape[1:]), dtype=np.uint16)
    for r0 in range(0, raw.shape[0], rows):
        block = unsigned[r0 : r0 + rows]
        np.bitwise_xor(block, np.uint16(0x8000), out=buf[: block.shape[0]])
        np.copyto(data[r0 : r0 + rows], buf[: block.shape[0]])


def _check_not_empty(data: np.ndarray, name: str) -> None:
    """FitsError when every pixel is NaN (or infinite) or every finite pixel is zero.

    A finite non-zero pixel in a sparse subsample of rows settles it; the whole frame is examined
    only when the subsample has none.
    """
    probe = data[::_PROBE_ROW_STEP]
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
    timesys = str(header.get("TIMESYS", "UTC")).strip().upper() or "UTC"
    scale = _TIME_SCALES.get(timesys)
    sys_note = ""
    if scale is None:
        scale, sys_note = "utc", f"; unknown TIMESYS {timesys!r} taken as UTC"

    fmt = _iso_utc

    try:
        if "DATE-MID" in header and str(header["DATE-MID"]).strip():
            return fmt(_isot_time(_iso(str(header["DATE-MID"])), scale)), "DATE-MID (mid-exposure)" + sys_note
        if "MJD-MID" in header:
            return fmt(_mjd_time(float(header["MJD-MID"]), scale)), "MJD-MID (mid-exposure)" + sys_note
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
            start, key = _isot_time(value, scale), key or "DATE-OBS"
        elif "MJD-OBS" in header:
            start, key = _mjd_time(float(header["MJD-OBS"]), scale), "MJD-OBS"
        if start is None:
            return None, "no time keyword (DATE-MID, MJD-MID, DATE-OBS, MJD-OBS)"
        for ekey in ("EXPTIME", "EXPOSURE"):
            if ekey in header:
                exptime_s = float(header[ekey])
                if np.isfinite(exptime_s) and exptime_s >= 0:
                    mid = _plus_s(start, exptime_s / 2.0)
                    return fmt(mid), f"{key} taken as exposure start, + {ekey}/2 = {exptime_s / 2.0:g} s" + sys_note
        return fmt(start), f"{key} used as mid-exposure (no EXPTIME)" + sys_note
    except (ValueError, TypeError, _verify_error()) as exc:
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
    from astropy.io import fits

    out = Path(path)
    header = fits.Header()
    for key, value in (header_dict or {}).items():
        header[key] = tuple(value) if isinstance(value, (tuple, list)) else value
    hdu = fits.PrimaryHDU(data=arr, header=header)
    return atomic_write_with(out, lambda fh: hdu.writeto(fh, checksum=False))
