"""dzc.detection.stats: the detector's medians and percentiles equal numpy's (the outside
authority) bit for bit, dtype, NaN, signed-zero, infinity, empty and warning semantics included,
and detecting stars in a fresh process imports no ``numpy.ma`` through them."""

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from dzc.detection import stats

DTYPES = (np.float32, np.float64, np.float16, np.int32)


def _same(got, want):
    """Equal type, dtype, shape and bits (NaN equal to NaN; -0 and +0 told apart)."""
    assert type(got) is type(want), (got, want)
    got, want = np.asarray(got), np.asarray(want)
    assert got.dtype == want.dtype and got.shape == want.shape, (got, want)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.signbit(got), np.signbit(want))


def _values(rng, n, dtype, kind):
    """``n`` values of one of four kinds: normal, many ties, specials (0, -0, inf, nan), huge
    (their float32 sums overflow)."""
    if kind == "normal":
        x = rng.normal(3.0, 2.0, n)
    elif kind == "ties":
        x = rng.integers(-3, 3, n).astype(float)
    elif kind == "specials":
        x = rng.choice([0.0, -0.0, np.inf, -np.inf, np.nan, 1.0, -2.5], n)
    else:
        x = rng.normal(0.0, 1.0, n) * 3e38
    if np.dtype(dtype).kind == "i":
        x = np.nan_to_num(x, posinf=7.0, neginf=-7.0).clip(-1e6, 1e6)
    with np.errstate(over="ignore", invalid="ignore"):
        return x.astype(dtype)


def _cases(seed):
    rng = np.random.default_rng(seed)
    for dtype in DTYPES:
        for kind in ("normal", "ties", "specials", "huge"):
            for n in (1, 2, 3, 4, 7, 8, 24, 25, 1000, 1001):
                yield rng, _values(rng, n, dtype, kind)


def _quiet(f, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with np.errstate(all="ignore"):
            return f(*args, **kwargs)


def test_median_equals_numpys():
    for rng, x in _cases(1):
        _same(_quiet(stats.median, x), _quiet(np.median, x))
        both = np.stack([x, x[::-1]]).T  # not contiguous: the flattened copy
        _same(_quiet(stats.median, both), _quiet(np.median, both))


def test_median_along_an_axis_equals_numpys():
    rng = np.random.default_rng(2)
    for dtype in DTYPES:
        for kind in ("normal", "ties", "specials", "huge"):
            for k in (1, 2, 9, 24, 25):
                stack = _values(rng, k * 5 * 4, dtype, kind).reshape(k, 5, 4)  # as background.py's (k, h, w) stacks
                for axis in (0, 1, 2, -1):
                    _same(_quiet(stats.median, stack, axis=axis), _quiet(np.median, stack, axis=axis))


def test_nanmedian_and_nanpercentile_equal_numpys():
    for rng, x in _cases(3):
        _same(_quiet(stats.nanmedian, x), _quiet(np.nanmedian, x))
        for q in (10.0, 0, 50, 73.3, 90.0, 100):
            _same(_quiet(stats.nanpercentile, x, q), _quiet(np.nanpercentile, x, q))


def test_nan_free_inputs_of_the_sizes_the_detector_meets():
    rng = np.random.default_rng(4)
    for shape in ((32, 32), (4, 5), (28,), (33,), (19, 19), (102399,)):
        for dtype in (np.float32, np.float64):
            x = rng.normal(500.0, 7.0, shape).astype(dtype)
            _same(stats.median(x), np.median(x))
            _same(stats.nanmedian(x), np.nanmedian(x))
            _same(stats.nanpercentile(x, 10.0), np.nanpercentile(x, 10.0))
    cov = rng.normal(2.0, 0.1, (24, 2, 2))
    _same(stats.median(cov, axis=0), np.median(cov, axis=0))


def test_the_input_is_left_alone():
    x = np.random.default_rng(5).normal(size=101)
    x[[3, 50]] = np.nan
    keep = x.copy()
    for f in (stats.median, stats.nanmedian, lambda a: stats.nanpercentile(a, 10.0)):
        f(x)
        np.testing.assert_array_equal(x, keep)


def _warnings_of(f, *args, **kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with np.errstate(all="ignore"):
            value = f(*args, **kwargs)
    return value, sorted({str(w.message) for w in caught if w.category is RuntimeWarning})


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_all_nan_and_empty_inputs_give_numpys_nan_and_warning(dtype):
    nans, empty = np.full(5, np.nan, dtype), np.array([], dtype)
    for f, g in ((stats.median, np.median), (stats.nanmedian, np.nanmedian),
                 (lambda a: stats.nanpercentile(a, 10.0), lambda a: np.nanpercentile(a, 10.0))):
        for x in (nans, empty):
            (got, got_warned), (want, want_warned) = _warnings_of(f, x), _warnings_of(g, x)
            _same(got, want)
            assert got_warned == want_warned
    for axis in (0, 1):
        shape = (0, 3) if axis == 0 else (3, 0)
        _same(_warnings_of(stats.median, np.empty(shape, dtype), axis=axis)[0], _warnings_of(np.median, np.empty(shape, dtype), axis=axis)[0])


def test_a_percentile_out_of_range_is_refused():
    for q in (-1.0, 100.5):
        with pytest.raises(ValueError):
            stats.nanpercentile(np.arange(5.0), q)


# --------------------------------------------------------------------------- no numpy.ma in a detection worker
#: A worker process: the frame from a file (rendering it would import numpy.ma itself), the lazily
#: loaded numpy submodules that detecting stars added.
_DETECT_FRESH = """
import json, sys
import numpy as np
{patch}
from dzc.detection import detect_stars
import dzc.detection.detect
img = np.load(sys.argv[1])
before = set(sys.modules)
det = detect_stars(img)
print(json.dumps([len(det.flux), "numpy.ma" in before, sorted(m for m in set(sys.modules) - before if m.startswith("numpy."))]))
"""

#: numpy 2.4's ``np.unique(ar)`` (no index, inverse or counts) probes ``np.ma.is_masked``; asking for
#: the counts skips that probe and gives the same values, so the medians alone are tested here.
_UNIQUE_WITHOUT_MA = """
_unique = np.unique
def _plain_unique(ar, *args, **kwargs):
    if args or any(kwargs.get(k) for k in ("return_index", "return_inverse", "return_counts")):
        return _unique(ar, *args, **kwargs)
    return _unique(ar, return_counts=True, **kwargs)[0]
np.unique = _plain_unique
"""


@pytest.fixture(scope="module")
def frame_file(tmp_path_factory):
    """A 640 x 480 frame reaching every median of the detector but the elongated PSF's: NaN pixels
    (detect.py's fill), saturated stars (their stamps' background), a close pair, hot pixels,
    cosmic rays (dzc.simulate.render)."""
    from dzc.simulate.render import magnitude_to_electrons, render_frame

    rng = np.random.default_rng(2024)
    xy = np.column_stack([rng.uniform(6, 634, 40), rng.uniform(6, 474, 40)])
    xy = np.vstack([xy, [[200.3, 150.2], [204.3, 153.2]]])
    mag = np.r_[rng.uniform(3.0, 10.5, 40), 7.0, 7.5]  # mag 3-4 saturate
    img = render_frame(xy, magnitude_to_electrons(mag), width_px=640, height_px=480, sky_gradient=(0.3, -0.2),
                       hot_pixels=40, cosmic_rays=20, rng=rng).data_adu.astype(np.float32)
    img[100:104, 300] = np.nan
    path = tmp_path_factory.mktemp("stats") / "frame.npy"
    np.save(path, img)
    return path


def _fresh_detection(path, patch: str) -> tuple[int, list[str]]:
    code = _DETECT_FRESH.format(patch=patch)
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True)
    n, ma_before, modules = json.loads(out.stdout.strip().splitlines()[-1])
    assert not ma_before  # else the test would prove nothing
    return n, modules


def test_the_detectors_medians_and_percentiles_import_no_numpy_submodule(frame_file):
    n, loaded = _fresh_detection(frame_file, _UNIQUE_WITHOUT_MA)
    assert n > 20
    assert loaded == []


def test_detecting_stars_imports_no_numpy_ma(frame_file):
    n, loaded = _fresh_detection(frame_file, "")
    assert n > 20
    assert "numpy.ma" not in loaded


@pytest.mark.parametrize("seed", range(6))
def test_unique_is_numpys(seed):
    from dzc.detection.stats import unique

    rng = np.random.default_rng(seed)
    for n in (0, 1, 2, 7, 100):
        a = rng.integers(-5, 6, n)
        np.testing.assert_array_equal(unique(a), np.unique(a), strict=True)
        rows = rng.integers(-3, 4, (n, 2))
        np.testing.assert_array_equal(unique(rows, axis=0), np.unique(rows, axis=0), strict=True)
    with pytest.raises(ValueError):
        unique(np.zeros((2, 2, 2), dtype=int), axis=0)
