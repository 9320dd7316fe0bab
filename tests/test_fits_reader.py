"""dzc's own reader of plain FITS images (dzc.io.fits without astropy) against astropy.io.fits.

The same header values (and types), the same pixels, the same times; anything that is not plain
(compressed, HIERARCH, CONTINUE, repeated keywords, odd values, truncated) read by astropy.
"""

from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits
from astropy.time import Time, TimeDelta

from dzc.io.fits import FitsError, FitsHeader, frame_time_utc, read_fits_header, read_fits_image

_COMMENTARY = ("COMMENT", "HISTORY", "")


def _astropy_values(path, index):
    with fits.open(path, do_not_scale_image_data=True) as hdul:
        header = hdul[index].header
        return {k: header[k] for k in header if k not in _COMMENTARY}


def _astropy_physical(path, index):
    with fits.open(path) as hdul:
        return np.asarray(hdul[index].data, dtype=np.float64)


def _same_values(ours, theirs):
    assert list(ours) == list(theirs)
    for key, value in theirs.items():
        assert ours[key] == value and type(ours[key]) is type(value), key
        assert ours[key.lower()] == value


def _cards(path, extra_cards: list[str]):
    """Rewrite the primary header of ``path`` with ``extra_cards`` (raw 80-column text) before END."""
    raw = bytearray(path.read_bytes())
    text = raw[:2880].decode("ascii")
    cards = [text[i : i + 80] for i in range(0, 2880, 80)]
    end = next(i for i, c in enumerate(cards) if c.startswith("END "))
    cards = cards[:end] + [c.ljust(80)[:80] for c in extra_cards] + [cards[end]]
    assert len(cards) <= 36
    block = "".join(cards).ljust(2880).encode("ascii")
    path.write_bytes(bytes(block) + bytes(raw[2880:]))


def _frames(tmp_path):
    rng = np.random.default_rng(1)
    u16 = rng.integers(0, 65535, (40, 50)).astype(np.uint16)
    out = {}
    hdu = fits.PrimaryHDU(u16)  # BZERO = 32768
    hdu.header["DATE-OBS"] = "2025-11-15T12:59:59.500000"
    hdu.header["EXPTIME"] = 1.0
    hdu.header["OBSERVER"] = "O'Brien  "
    hdu.header["FLAG"] = True
    hdu.header["COMMENT"] = "a comment"
    hdu.header["HISTORY"] = "made here"
    out["uint16 bzero"] = (hdu, 0)
    f32 = rng.normal(100, 5, (30, 20)).astype(np.float32)
    f32[3, 4] = np.nan
    out["float32 nan"] = (fits.PrimaryHDU(f32), 0)
    i32 = rng.integers(-100000, 100000, (25, 35)).astype(np.int32)
    hdu = fits.PrimaryHDU(i32)
    hdu.header["BSCALE"], hdu.header["BZERO"], hdu.header["BLANK"] = 0.5, -3.25, int(i32[2, 2])
    out["int32 scaled blank"] = (hdu, 0)
    out["uint8"] = (fits.PrimaryHDU(rng.integers(1, 255, (12, 9)).astype(np.uint8)), 0)
    out["float64"] = (fits.PrimaryHDU(rng.normal(0, 1, (8, 16))), 0)
    out["int64"] = (fits.PrimaryHDU(rng.integers(-5, 5, (8, 16)).astype(np.int64)), 0)
    ext = fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(f32, name="SCI")])
    ext[1].header["DATE-OBS"] = "2024-03-01T12:00:00"
    out["extension"] = (ext, 1)
    out["cube of 1"] = (fits.PrimaryHDU(f32[None]), 0)
    paths = {}
    for name, (obj, index) in out.items():
        path = tmp_path / (name.replace(" ", "_") + ".fits")
        obj.writeto(path)
        paths[name] = (path, index)
    return paths


def test_plain_files_read_without_astropy_as_astropy_reads_them(tmp_path):
    for name, (path, index) in _frames(tmp_path).items():
        frame = read_fits_image(path)
        assert isinstance(frame.header, FitsHeader), name
        _same_values(frame.header, _astropy_values(path, index))
        _same_values(read_fits_header(path), _astropy_values(path, index))
        expected = _astropy_physical(path, index).reshape(frame.data.shape)
        assert frame.data.dtype == np.float32
        np.testing.assert_array_equal(np.isnan(frame.data), np.isnan(expected))
        ok = ~np.isnan(expected)
        np.testing.assert_allclose(frame.data[ok], expected[ok], rtol=2e-7, atol=1e-3)
        assert read_fits_image(path, hdu=index).data.tobytes() == frame.data.tobytes()
    assert read_fits_image(tmp_path / "uint16_bzero.fits").header.commentary == (("COMMENT", "a comment"), ("HISTORY", "made here"))


_VALUE_FIELDS = ["  1.5d3", "1.5D-3", "  1E5", "  .5", "5.", "  +3", "-007", "  'O''Brien  '", "'  lead'", "  ''",
                 "T", "                   F / logical", "'a/b' / c", "12/no space", "-0.0", "1e+05"]
_ASTROPY_FIELDS = ["1.0 E5", "(1.0, 2.0)", "", "   / undefined", "'unclosed", "abc", "1.2.3", "NaN"]


@pytest.mark.parametrize("field", _VALUE_FIELDS + _ASTROPY_FIELDS)
def test_card_values_as_astropy_parses_them(tmp_path, field):
    path = tmp_path / "card.fits"
    write = fits.PrimaryHDU(np.arange(12, dtype=np.int16).reshape(3, 4) + 1)
    write.writeto(path)
    _cards(path, [f"TESTKEY = {field}"])
    try:
        header = read_fits_header(path)
    except FitsError:
        assert field in _ASTROPY_FIELDS  # astropy's verdict, worded as dzc's
        return
    assert isinstance(header, FitsHeader) == (field in _VALUE_FIELDS)
    with fits.open(path) as hdul:
        theirs = hdul[0].header
        if field in _VALUE_FIELDS:
            _same_values(header, {k: theirs[k] for k in theirs})


@pytest.mark.parametrize("cards", [["HIERARCH ESO DET DIT = 1.0"], ["LONGSTR = 'abc&'", "CONTINUE  'def'"],
                                   ["EXPTIME = 1.0", "EXPTIME = 2.0"], ["lower   = 1"]])
def test_cards_not_plain_are_astropy_s(tmp_path, cards):
    path = tmp_path / "odd.fits"
    fits.PrimaryHDU(np.arange(12, dtype=np.int16).reshape(3, 4) + 1).writeto(path)
    _cards(path, cards)
    try:
        frame = read_fits_image(path)
    except FitsError:
        return
    assert not isinstance(frame.header, FitsHeader)
    assert frame.data.shape == (3, 4)


def test_compressed_and_truncated_files_go_to_astropy(tmp_path):
    data = np.random.default_rng(2).integers(100, 900, (64, 64)).astype(np.int16)
    path = tmp_path / "c.fits.fz"
    fits.HDUList([fits.PrimaryHDU(), fits.CompImageHDU(data)]).writeto(path)
    frame = read_fits_image(path)
    assert not isinstance(frame.header, FitsHeader)
    np.testing.assert_array_equal(frame.data, data.astype(np.float32))
    plain = tmp_path / "p.fits"
    fits.PrimaryHDU(data).writeto(plain)
    (tmp_path / "t.fits").write_bytes(plain.read_bytes()[:2880 + 4000])
    with pytest.raises(FitsError, match="t.fits"):
        read_fits_image(tmp_path / "t.fits")


def test_utc_times_match_astropy():
    """The UTC path without astropy.time gives astropy's strings, to the microsecond."""
    rng = np.random.default_rng(5)
    for _ in range(300):
        t0 = Time("2016-12-31T00:00:00", scale="utc") + TimeDelta(rng.uniform(0, 3 * 86400 * 365), format="sec")
        t0.precision = int(rng.integers(0, 7))
        start = t0.isot
        exptime = float(np.round(rng.uniform(0, 120), int(rng.integers(0, 7))))
        mid = Time(start, format="isot", scale="utc") + TimeDelta(exptime / 2, format="sec")
        mid.precision = 6
        assert frame_time_utc({"DATE-OBS": start, "EXPTIME": exptime})[0] == mid.isot
        start_t = Time(start, format="isot", scale="utc")
        start_t.precision = 6
        assert frame_time_utc({"DATE-MID": start})[0] == start_t.isot
    # across the leap second of 2016-12-31: elapsed seconds, as astropy counts them
    assert frame_time_utc({"DATE-OBS": "2016-12-31T23:59:59.5", "EXPTIME": 2.0})[0] == "2016-12-31T23:59:60.500000"


_READ_AND_DETECT = """
import json, sys
from dzc.detection import detect_stars
from dzc.io.fits import read_fits_image
frame = read_fits_image(sys.argv[1])
det = detect_stars(frame.data)
print(json.dumps({"n": len(det), "time": frame.time_utc, "modules": sorted(sys.modules)}))
"""


def test_reading_and_detecting_a_plain_frame_imports_no_astropy_nor_ndimage(tmp_path):
    """The image path of ``dzc solve``: astropy.io.fits, astropy.time, scipy.ndimage and
    scipy.sparse.csgraph cost ~0.5 s of imports together and are not needed for a plain frame."""
    import json
    import subprocess
    import sys

    rng = np.random.default_rng(6)
    yy, xx = np.mgrid[0:256, 0:256]
    img = rng.normal(1000.0, 10.0, (256, 256))
    for x0, y0 in rng.uniform(20, 236, (12, 2)):
        img += 3000.0 * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 1.7**2))
    path = tmp_path / "stars.fits"
    from dzc.io.fits import write_fits_image

    write_fits_image(path, np.clip(img, 0, 65535).astype(np.uint16), {"DATE-OBS": "2025-11-15T12:59:59.5", "EXPTIME": 1.0})
    from dzc import eop

    eop.load_earth_orientation()  # the cache the subprocess reads (built here on a first run)
    out = subprocess.run([sys.executable, "-c", _READ_AND_DETECT, str(path)], capture_output=True, text=True, check=True)
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    assert doc["n"] >= 10 and doc["time"] == "2025-11-15T13:00:00.000000"
    heavy = ("astropy.io.fits", "astropy.time", "scipy.ndimage", "scipy.sparse.csgraph")
    assert [m for m in doc["modules"] if m.startswith(heavy)] == []
