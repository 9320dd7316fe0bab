"""Tests of FITS frame input/output (dzc.io.fits).

Pixel convention: 0-based ``data[y, x]``; FITS pixel (i, j) (1-based,
NAXIS1 = width) is our (i - 1, j - 1).
"""

import os

import numpy as np
import pytest
from astropy.io import fits

from dzc.io.fits import FitsError, FitsFrame, frame_time_utc, read_fits_image, write_fits_image


def _marker_image(height=48, width=64):
    data = np.full((height, width), 1000, dtype=np.uint16)
    data[5, 40] = 60000  # row y=5, column x=40: above 32767, needs BZERO
    data[30, 7] = 123
    return data


def test_uint16_round_trip_keeps_values_and_orientation(tmp_path):
    path = tmp_path / "frame.fits"
    data = _marker_image()
    write_fits_image(path, data, {"DATE-OBS": "2024-03-01T12:00:00", "EXPTIME": (2.0, "exposure [s]")})
    with fits.open(path) as hdul:
        hdr = hdul[0].header
        assert hdr["BITPIX"] == 16 and hdr["BZERO"] == 32768
        assert (hdr["NAXIS1"], hdr["NAXIS2"]) == (64, 48)  # NAXIS1 is x (width)
    frame = read_fits_image(path)
    assert isinstance(frame, FitsFrame)
    assert frame.data.dtype == np.float32 and frame.data.shape == (48, 64)
    np.testing.assert_array_equal(frame.data, data.astype(np.float32))
    assert frame.data[5, 40] == 60000.0 and frame.data[30, 7] == 123.0
    assert frame.header["EXPTIME"] == 2.0


def test_write_is_atomic_and_overwrites(tmp_path):
    path = tmp_path / "f.fits"
    write_fits_image(path, _marker_image(), {})
    write_fits_image(path, np.zeros((4, 5), dtype=np.uint16) + 7, {})
    assert read_fits_image(path).data.shape == (4, 5)
    assert sorted(os.listdir(tmp_path)) == ["f.fits"]  # no temporary file left behind
    with pytest.raises(FitsError, match="uint16"):
        write_fits_image(tmp_path / "g.fits", np.full((4, 4), -1, dtype=np.int32), {})
    with pytest.raises(FitsError, match="2-D or 3-D"):
        write_fits_image(tmp_path / "g.fits", np.zeros(4, dtype=np.uint16), {})


def test_bscale_bzero_applied(tmp_path):
    path = tmp_path / "scaled.fits"
    raw = np.arange(12, dtype=np.int16).reshape(3, 4)
    hdu = fits.PrimaryHDU(raw)
    hdu.header["BSCALE"] = 2.0
    hdu.header["BZERO"] = 10.0
    hdu.writeto(path)
    # astropy rescales on write when BSCALE/BZERO are set after construction; read back raw to know
    with fits.open(path, do_not_scale_image_data=True) as hdul:
        stored = hdul[0].data.astype(float)
        bscale, bzero = hdul[0].header.get("BSCALE", 1.0), hdul[0].header.get("BZERO", 0.0)
    frame = read_fits_image(path)
    np.testing.assert_allclose(frame.data, stored * bscale + bzero)
    assert frame.data.dtype == np.float32


def test_float_image_and_named_extension(tmp_path):
    path = tmp_path / "mef.fits"
    sci = np.random.default_rng(0).normal(100, 5, (20, 30)).astype(np.float32)
    fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(np.ones((5, 5), np.float32), name="DQ"), fits.ImageHDU(sci, name="SCI")]).writeto(path)
    assert read_fits_image(path).data.shape == (5, 5)  # first image HDU with 2-D data
    np.testing.assert_array_equal(read_fits_image(path, hdu="SCI").data, sci)
    np.testing.assert_array_equal(read_fits_image(path, hdu=2).data, sci)
    with pytest.raises(FitsError, match="mef.fits: no HDU 'NOPE'"):
        read_fits_image(path, hdu="NOPE")


def test_cube_needs_plane(tmp_path):
    path = tmp_path / "cube.fits"
    cube = (np.arange(3 * 10 * 12).reshape(3, 10, 12) + 1).astype(np.float32)
    fits.PrimaryHDU(cube).writeto(path)
    with pytest.raises(FitsError, match=r"cube\.fits: .*3-D cube of 3 planes"):
        read_fits_image(path)
    np.testing.assert_array_equal(read_fits_image(path, plane=2).data, cube[2])
    with pytest.raises(FitsError, match="out of range"):
        read_fits_image(path, plane=3)


def test_not_fits_truncated_missing(tmp_path):
    junk = tmp_path / "notes.fits"
    junk.write_text("this is not a FITS file\n" * 200)
    with pytest.raises(FitsError, match="notes.fits"):
        read_fits_image(junk)
    good = tmp_path / "good.fits"
    write_fits_image(good, np.full((200, 300), 500, dtype=np.uint16), {})
    truncated = tmp_path / "truncated.fits"
    truncated.write_bytes(good.read_bytes()[: 2880 + 40000])
    with pytest.raises(FitsError, match="truncated.fits") as info:
        read_fits_image(truncated)
    assert "\n" not in str(info.value)
    empty = tmp_path / "empty.fits"
    empty.write_bytes(b"")
    with pytest.raises(FitsError, match="empty.fits"):
        read_fits_image(empty)
    with pytest.raises(FitsError, match="missing.fits: no such file"):
        read_fits_image(tmp_path / "missing.fits")
    assert issubclass(FitsError, ValueError)


def test_all_zero_and_all_nan_rejected(tmp_path):
    zero = tmp_path / "zero.fits"
    write_fits_image(zero, np.zeros((10, 10), dtype=np.uint16), {})
    with pytest.raises(FitsError, match="zero.fits: all pixels are zero"):
        read_fits_image(zero)
    nan = tmp_path / "nan.fits"
    fits.PrimaryHDU(np.full((10, 10), np.nan, dtype=np.float32)).writeto(nan)
    with pytest.raises(FitsError, match="nan.fits: all pixels are NaN"):
        read_fits_image(nan)


def test_mid_exposure_time_rules():
    t, note = frame_time_utc({"DATE-OBS": "2024-03-01T12:00:00", "EXPTIME": 3.0})
    assert t == "2024-03-01T12:00:01.500000" and "start" in note and "EXPTIME/2" in note
    t, note = frame_time_utc({"DATE-OBS": "2024-03-01T12:00:00"})
    assert t == "2024-03-01T12:00:00.000000" and "no EXPTIME" in note
    t, note = frame_time_utc({"DATE-OBS": "2024-03-01T12:00:00", "EXPTIME": 3.0, "DATE-MID": "2024-03-01T12:00:05.25"})
    assert t == "2024-03-01T12:00:05.250000" and note.startswith("DATE-MID")
    t, note = frame_time_utc({"MJD-MID": 60000.5})
    assert t == "2023-02-25T12:00:00.000000" and note.startswith("MJD-MID")
    t, note = frame_time_utc({"DATE-OBS": "2024-03-01", "TIME-OBS": "01:02:03", "EXPTIME": 2.0})
    assert t == "2024-03-01T01:02:04.000000"
    t, note = frame_time_utc({"DATE-OBS": "2024-03-01T00:01:09.184", "TIMESYS": "TT"})
    assert t == "2024-03-01T00:00:00.000000"  # TT - UTC = 69.184 s in 2024
    assert frame_time_utc({}) == (None, "no time keyword (DATE-MID, MJD-MID, DATE-OBS, MJD-OBS)")
    t, note = frame_time_utc({"DATE-OBS": "not a date"})
    assert t is None and "unparseable" in note


def test_time_read_from_file(tmp_path):
    path = tmp_path / "t.fits"
    write_fits_image(path, _marker_image(), {"DATE-OBS": "2024-03-01T12:00:00.000", "EXPTIME": 1.0})
    frame = read_fits_image(path)
    assert frame.time_utc == "2024-03-01T12:00:00.500000"
    assert "EXPTIME/2" in frame.time_note


@pytest.mark.parametrize("bitpix_dtype", [">i2", ">i4", ">f4", ">f8", "u1"])
def test_scaled_read_matches_astropy_and_reuses_a_buffer(tmp_path, bitpix_dtype):
    """The fused float32 conversion (BZERO + BSCALE * raw, BLANK -> NaN) against astropy's own scaled
    read, for every BITPIX, 2-D and a cube plane; a caller's buffer is filled and returned as is."""
    rng = np.random.default_rng(3)
    span = 100 if bitpix_dtype == "u1" else 20000
    raw = rng.integers(0, span, size=(3, 37, 70)).astype(bitpix_dtype)
    path = tmp_path / "raw.fits"
    hdu = fits.PrimaryHDU(raw)
    hdu.header["BSCALE"], hdu.header["BZERO"] = 0.37, -12.5
    if bitpix_dtype[-2] == "i":
        hdu.header["BLANK"] = int(raw[1, 2, 3])
    hdu.writeto(path, output_verify="silentfix")
    with fits.open(path) as hdul:  # astropy scales on read (float64 or float32 physical values)
        physical = np.asarray(hdul[0].data, dtype=float)
    buffers = []

    def buffer(shape, dtype):
        assert dtype == np.float32
        buffers.append(np.full(shape, -1.0, dtype=np.float32))
        return buffers[-1]

    for plane in range(3):
        data = read_fits_image(path, plane=plane, out=buffer).data
        assert data is buffers[-1] and data.dtype == np.float32
        expected = physical[plane]
        np.testing.assert_array_equal(np.isnan(data), np.isnan(expected))
        ok = ~np.isnan(expected)
        np.testing.assert_allclose(data[ok], expected[ok], rtol=2e-7, atol=2e-3)  # float32 rounding
        np.testing.assert_array_equal(read_fits_image(path, plane=plane).data, data, strict=True)


def test_one_nonzero_pixel_off_the_probe_grid_is_not_empty(tmp_path):
    """The empty-frame test looks at every pixel when its sparse subsample is all zero or NaN."""
    data = np.zeros((30, 30), dtype=np.uint16)
    data[8, 13] = 5  # not on the stride-7 subsample
    write_fits_image(tmp_path / "one.fits", data, {})
    assert read_fits_image(tmp_path / "one.fits").data[8, 13] == 5.0
    nan_but_one = np.full((30, 30), np.nan, dtype=np.float32)
    nan_but_one[9, 20] = 0.0
    fits.PrimaryHDU(nan_but_one).writeto(tmp_path / "zero1.fits")
    with pytest.raises(FitsError, match="all pixels are zero"):
        read_fits_image(tmp_path / "zero1.fits")


@pytest.mark.parametrize("case", ["uint16", "int16", "uint8", "uint16 cube plane", "int16 bzero 100", "uint16 bscale 2",
                                  "int16 blank", "int32", "float32"])
def test_keep_integers_gives_the_exact_values_or_float32(tmp_path, case):
    """``keep_integers``: unsigned 16-bit, signed 16-bit and 8-bit images without scaling or BLANK come
    back as native integers equal to the float32 read (and astropy's scaled values); every other layout
    is the float32 read itself; a caller's buffer is asked for with the dtype and used."""
    rng = np.random.default_rng(5)
    shape = (3, 23, 41) if "cube" in case else (23, 41)
    path = tmp_path / "frame.fits"
    if case.startswith("uint16"):
        data = rng.integers(0, 65536, size=shape).astype(np.uint16)
        data.flat[:2] = (0, 65535)
        hdu = fits.PrimaryHDU(data)  # astropy writes BITPIX 16 and BZERO 32768
        if "bscale" in case:  # raw int16 values with the unsigned offset and a scale
            hdu = fits.PrimaryHDU((data.astype(np.int32) - 32768).astype(np.int16))
            hdu.header["BSCALE"], hdu.header["BZERO"] = 2.0, 32768.0
    elif case.startswith("int16"):
        hdu = fits.PrimaryHDU(rng.integers(-32768, 32768, size=shape).astype(np.int16))
        if "bzero" in case:
            hdu.header["BZERO"] = 100.0
        if "blank" in case:
            hdu.header["BLANK"] = int(hdu.data[3, 4])
    elif case == "uint8":
        hdu = fits.PrimaryHDU(rng.integers(0, 256, size=shape).astype(np.uint8))
    elif case == "int32":
        hdu = fits.PrimaryHDU(rng.integers(-(2**31), 2**31, size=shape).astype(np.int32))
    else:
        hdu = fits.PrimaryHDU(rng.normal(100, 5, size=shape).astype(np.float32))
    hdu.writeto(path, output_verify="silentfix")
    expected_dtype = {"uint16": np.uint16, "uint16 cube plane": np.uint16, "int16": np.int16, "uint8": np.uint8}.get(case)
    asked = []

    def buffer(shape, dtype):
        asked.append(dtype)
        return np.full(shape, 7, dtype=dtype)

    plane = 1 if "cube" in case else None
    as_float = read_fits_image(path, plane=plane).data
    kept = read_fits_image(path, plane=plane, out=buffer, keep_integers=True).data
    assert asked == [np.dtype(expected_dtype or np.float32)] and kept.dtype == asked[0]
    assert kept.shape == as_float.shape == shape[-2:]
    np.testing.assert_array_equal(np.isnan(as_float), False if expected_dtype else np.isnan(as_float))
    if expected_dtype is None:
        np.testing.assert_array_equal(kept, as_float, strict=True)  # float32, the usual conversion
    else:
        np.testing.assert_array_equal(kept.astype(np.float32), as_float, strict=True)
        with fits.open(path) as hdul:
            physical = np.asarray(hdul[0].data if plane is None else hdul[0].data[plane], dtype=float)
        np.testing.assert_array_equal(kept.astype(float), physical)
        assert read_fits_image(path, plane=plane, keep_integers=True).data.dtype == expected_dtype
