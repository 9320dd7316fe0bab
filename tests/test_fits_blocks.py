"""The pixels of plain FITS files read block by block (dzc.io.fits ``_FilePixels``: unsigned 16-bit
layouts; the others memory-mapped): the same values for every layout whatever the block size (frames
not a multiple of the block, odd widths, cube planes), astropy's values, and truncated files failing
as before (one-line FitsError naming the file)."""

from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits

import dzc.io.fits as dzc_fits
from dzc.io.fits import FitsError, FitsHeader, read_fits_image

#: Block sizes in bytes: smaller than a pixel, not a multiple of a pixel nor of a row, a few rows, default.
_BLOCKS = (1, 6, 998, 4096, 1 << 20)

#: name -> (dtype of the raw values, BSCALE, BZERO, BLANK or None, keep_integers gives an integer dtype)
_LAYOUTS = {
    "uint16": (np.uint16, None, None, None, True),
    "uint16 blank": (np.int16, 1.0, 32768.0, -32768 + 7, False),
    "uint16 bscale 2": (np.int16, 2.0, 32768.0, None, False),
    "int16": (np.int16, None, None, None, True),
    "int16 bzero 100": (np.int16, 1.0, 100.0, None, False),
    "int16 blank": (np.int16, None, None, -5, False),
    "uint8": (np.uint8, None, None, None, True),
    "uint8 scaled": (np.uint8, 0.25, -3.0, None, False),
    "int32 scaled blank": (np.int32, 0.37, -12.5, 1234, False),
    "int64": (np.int64, None, None, None, False),
    "float32": (np.float32, None, None, None, False),
    "float32 scaled": (np.float32, 1.5, 2.0, None, False),
    "float64": (np.float64, None, None, None, False),
}


def _raw_values(dtype, shape, rng):
    if np.dtype(dtype).kind == "f":
        values = rng.normal(100, 30, size=shape).astype(dtype)
        values.flat[3] = np.nan
        return values
    info = np.iinfo(dtype)
    low, high = max(int(info.min), -(2**40)), min(int(info.max), 2**40)
    values = rng.integers(low, high, size=shape, endpoint=True).astype(dtype)
    values.flat[:2] = (low, high)  # the extremes, where a sign flip or a swap would show
    return values


def _write(path, name, shape, seed=0):
    """A FITS file of layout ``name`` (see ``_LAYOUTS``) and its raw values (native, as stored)."""
    dtype, bscale, bzero, blank, _ = _LAYOUTS[name]
    raw = _raw_values(dtype, shape, np.random.default_rng(seed))
    if blank is not None:
        raw.flat[5] = blank
        raw.flat[raw.size - 1] = blank  # in the last (partial) block
    hdu = fits.PrimaryHDU(raw)  # uint16: astropy writes BITPIX 16 and BZERO 32768
    if bscale is not None:
        hdu.header["BSCALE"], hdu.header["BZERO"] = bscale, bzero
    if blank is not None:
        hdu.header["BLANK"] = blank
    hdu.writeto(path, output_verify="silentfix")
    return raw


def _float32_of(raw, name):
    """Today's float32 values: ``raw.astype(float32) * BSCALE + BZERO`` in float32, BLANK -> NaN."""
    _, bscale, bzero, blank, _ = _LAYOUTS[name]
    if raw.dtype == np.uint16:
        return raw.astype(np.float32)
    values = raw.astype(np.float32)
    if bscale is not None and bscale != 1.0:
        values = values * np.float32(bscale)
    if bzero:
        values = values + np.float32(bzero)
    if blank is not None:
        values[raw == blank] = np.nan
    return values


def _astropy(path, plane=None):
    with fits.open(path) as hdul:  # astropy scales on read
        data = hdul[0].data
        return np.asarray(data if plane is None else data[plane], dtype=np.float64)


@pytest.mark.parametrize("name", list(_LAYOUTS))
@pytest.mark.parametrize("shape", [(23, 41), (1, 7), (64, 4096 // 64 + 1)])
def test_every_layout_and_block_size_gives_today_s_values(tmp_path, monkeypatch, name, shape):
    """Any block size (a pixel split between blocks included: 1 byte, 6 bytes, 998 bytes) gives the same
    bits; the float32 values are today's float32 arithmetic and match astropy's; ``keep_integers``
    gives astropy's exact values."""
    path = tmp_path / "frame.fits"
    raw = _write(path, name, shape)
    expected = _float32_of(raw, name)
    physical = _astropy(path)
    keeps = _LAYOUTS[name][4]
    for block in _BLOCKS:
        monkeypatch.setattr(dzc_fits, "_READ_BLOCK_BYTES", block)
        frame = read_fits_image(path)
        assert isinstance(frame.header, FitsHeader)  # read without astropy
        np.testing.assert_array_equal(frame.data, expected, strict=True)
        kept = read_fits_image(path, keep_integers=True).data
        if keeps:
            assert kept.dtype == raw.dtype.newbyteorder("=")
            np.testing.assert_array_equal(kept.astype(np.float64), physical)
        else:
            np.testing.assert_array_equal(kept, expected, strict=True)
    ok = ~np.isnan(physical)
    np.testing.assert_array_equal(np.isnan(expected), ~ok)
    np.testing.assert_allclose(expected[ok], physical[ok], rtol=2e-7, atol=2e-3)  # float32 rounding


@pytest.mark.parametrize("name", ["uint16", "int16 blank", "float64", "uint8"])
def test_cube_planes_and_a_caller_s_buffer(tmp_path, monkeypatch, name):
    """Each plane of a cube is read from its own bytes (blocks start mid-row, planes mid-block) into the
    caller's buffer."""
    path = tmp_path / "cube.fits"
    raw = _write(path, name, (3, 9, 13), seed=4)
    buffers = []

    def buffer(shape, dtype):
        buffers.append(np.full(shape, 99, dtype=dtype))
        return buffers[-1]

    for block in (6, 100, 1 << 20):
        monkeypatch.setattr(dzc_fits, "_READ_BLOCK_BYTES", block)
        for plane in range(3):
            for keep in (False, True):
                data = read_fits_image(path, plane=plane, out=buffer, keep_integers=keep).data
                assert data is buffers[-1]
                if keep and _LAYOUTS[name][4]:
                    np.testing.assert_array_equal(data.astype(np.float64), _astropy(path, plane))
                else:
                    np.testing.assert_array_equal(data, _float32_of(raw[plane], name), strict=True)


@pytest.mark.parametrize("name", list(_LAYOUTS))
def test_unsigned_16_bit_pixels_are_read_by_blocks_the_others_memory_mapped(tmp_path, name):
    path = tmp_path / "frame.fits"
    _write(path, name, (4, 5))
    header, raw = dzc_fits._plain_image(str(path), None)
    by_blocks = name.startswith("uint16") and "bscale" not in name
    assert isinstance(raw, dzc_fits._FilePixels) is by_blocks
    if by_blocks:
        raw.file.close()


def test_the_file_is_closed_after_the_read_and_after_a_failure(tmp_path, monkeypatch):
    path = tmp_path / "cube.fits"
    _write(path, "uint16", (2, 5, 6))
    opened = []
    plain_image = dzc_fits._plain_image

    def recording(name, hdu):
        found = plain_image(name, hdu)
        opened.append(found[1].file)
        return found

    monkeypatch.setattr(dzc_fits, "_plain_image", recording)
    read_fits_image(path, plane=1)
    with pytest.raises(FitsError, match="out of range"):
        read_fits_image(path, plane=2)
    with pytest.raises(FitsError, match="3-D cube"):
        read_fits_image(path)
    assert len(opened) == 3 and all(f.closed for f in opened)


@pytest.mark.parametrize("cut", [1, 2 * 23 * 41 - 1, 2 * 23 * 41 // 2, 998])
def test_truncated_files_fail_as_before(tmp_path, monkeypatch, cut):
    """A file shorter than its header says goes to astropy, whose error is worded as before: one line
    naming the file; truncated at any byte of the pixels, a block border included."""
    good = tmp_path / "good.fits"
    _write(good, "uint16", (23, 41))
    truncated = tmp_path / "truncated.fits"
    truncated.write_bytes(good.read_bytes()[: 2880 + cut])
    monkeypatch.setattr(dzc_fits, "_READ_BLOCK_BYTES", 998)
    for keep in (False, True):
        with pytest.raises(FitsError, match="truncated.fits") as info:
            read_fits_image(truncated, keep_integers=keep)
        assert "\n" not in str(info.value) and str(info.value).startswith(f"{truncated}: ")


def test_a_file_cut_short_while_it_is_read_is_a_fits_error(tmp_path, monkeypatch):
    """The size is checked before the read; a file cut short after that (by another process) is a
    FitsError naming the file, not a crash nor a frame with stale pixels."""
    path = tmp_path / "shrinking.fits"
    _write(path, "uint16", (23, 41))
    plain_image = dzc_fits._plain_image

    def cut_after_the_check(name, hdu):
        found = plain_image(name, hdu)
        with open(name, "r+b") as fh:
            fh.truncate(2880 + 1000)
        return found

    monkeypatch.setattr(dzc_fits, "_plain_image", cut_after_the_check)
    monkeypatch.setattr(dzc_fits, "_READ_BLOCK_BYTES", 512)
    with pytest.raises(FitsError, match="shrinking.fits: .*ends within its pixel data") as info:
        read_fits_image(path, keep_integers=True)
    assert "\n" not in str(info.value)
