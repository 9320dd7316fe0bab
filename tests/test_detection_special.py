"""dzc.detection.special.erf gives scipy.special.erf's values (the outside authority: scipy stays a
dependency of the package, only the detector's import of it goes), to the bit on this host.

Why to the bit: both run Cephes' erf (scipy through its xsf library), the same IEEE double
operations in the same order, so any difference is a transcription error.  Grids cover each branch
(|x| <= 1: T/U; 1 < |x| < 8: P/Q; beyond: 1.0) and each border to the last double (1, the point
from which erf is 1.0, 6 where the arguments are clipped, 8, the underflow of exp(-x^2)), both of
the module's array paths (all branches on small arrays, per-branch selections on large ones), the
scalar path, float32, odd shapes and the special values.  Then the detector on simulated frames
finds the same stars with either erf.
"""

from __future__ import annotations

import collections
from dataclasses import replace

import numpy as np
import pytest
import scipy.special

from dzc.detection import centroid, detect_stars, special, trail
from dzc.simulate.render import magnitude_to_electrons, render_frame

from psf_families import family, render_family_frame

#: floating-point errors that would be the implementation's own (an underflow of x^2 for tiny x is
#: harmless and happens in Cephes too)
_FP_RAISE = {"over": "raise", "invalid": "raise", "divide": "raise"}


def _bits(a):
    return np.asarray(a, dtype=np.float64).view(np.int64)


def _assert_same_bits(x):
    """erf(x) has scipy's values bit for bit (NaN for NaN), through the small-array path (chunks)
    and the large-array path (whole) when ``x`` is long enough for both."""
    x = np.asarray(x, dtype=np.float64)
    expected = scipy.special.erf(x)
    n_small = special._ALL_BRANCHES_MAX
    with np.errstate(**_FP_RAISE):
        results = [np.concatenate([special.numpy_erf(x[i : i + n_small]) for i in range(0, x.size, n_small)] or [np.zeros(0)])]
        if x.size > n_small:
            results.append(special.numpy_erf(x))
    for got in results:
        assert got.dtype == np.float64 and got.shape == x.shape
        nan = np.isnan(expected)
        np.testing.assert_array_equal(np.isnan(got), nan)
        differ = np.flatnonzero(_bits(got)[~nan] != _bits(expected)[~nan])
        assert differ.size == 0, f"{differ.size} values differ, first at x = {x[~nan][differ[:5]]!r}"


def _around(centre, n=3000, step_ulps=1):
    """Doubles around ``centre`` > 0: it and the ``n`` below and above it, ``step_ulps`` apart
    (consecutive doubles are consecutive integers of their bits), and their negatives."""
    bits = np.float64(centre).view(np.int64) + np.arange(-n, n + 1, dtype=np.int64) * step_ulps
    x = bits.view(np.float64)
    return np.r_[x, -x]


def test_dense_grid_across_all_branches():
    _assert_same_bits(np.linspace(-10.0, 10.0, 1_000_001))
    _assert_same_bits(np.linspace(-1.0, 1.0, 200_001))
    _assert_same_bits(np.linspace(1.0, 8.0, 300_001))


def test_log_grid_from_the_smallest_subnormal_to_the_largest_double():
    x = np.logspace(-323.5, 308.2, 200_001)
    _assert_same_bits(np.r_[x, -x, 5e-324, np.finfo(float).tiny, np.finfo(float).max])


@pytest.mark.parametrize("border", [1.0, 5.86, 5.9, 6.0, 8.0, np.sqrt(709.782712893384), 0.5, 2.0, 4.0])
def test_every_double_around_the_borders(border):
    """1: T/U to P/Q; ~5.86-5.9: erf first rounds to 1.0; 6: the clip; 8: P/Q to R/S in Cephes;
    sqrt(MAXLOG) ~ 26.64: exp(-x^2) deemed to underflow; powers of 2: x^2 and |x| exactly."""
    _assert_same_bits(_around(border))
    _assert_same_bits(_around(border, n=2000, step_ulps=2**20))


def test_random_values_at_every_scale():
    rng = np.random.default_rng(20261225)
    for scale in (1e-8, 1e-3, 0.3, 1.0, 2.2, 5.0, 12.0, 1e3):
        _assert_same_bits(rng.normal(0.0, scale, 50_000))
    _assert_same_bits(rng.uniform(-7.0, 7.0, 100_000))


def test_float32_input_is_computed_in_float64():
    x32 = np.random.default_rng(3).normal(0.0, 3.0, 20_000).astype(np.float32)
    got = special.numpy_erf(x32)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(_bits(got), _bits(scipy.special.erf(x32.astype(np.float64))))
    # scipy's float32 loop rounds the double result: the same float32 values
    np.testing.assert_array_equal(got.astype(np.float32), scipy.special.erf(x32))


def test_special_values():
    x = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, -np.nan, 5e-324, -5e-324, 1.0, -1.0, 1e300, -1e300])
    got = special.numpy_erf(x)
    np.testing.assert_array_equal(np.signbit(got[:2]), [False, True])  # the sign of zero kept
    np.testing.assert_array_equal(got[2:4], [1.0, -1.0])
    assert np.isnan(got[4:6]).all()
    _assert_same_bits(x)
    for v in x:  # the scalar path: the same
        assert _bits(special.numpy_erf(v)) == _bits(scipy.special.erf(v)) or np.isnan(v)
        assert np.isnan(special.numpy_erf(v)) == np.isnan(v)


def test_scalars_and_zero_d_arrays_give_numpy_scalars():
    for v in (0.3, -0.7, 1.0, 1.2345, -2.5, 5.95, 7.9, 9.0, 30.0, 1e-310, 3, np.float64(0.1), np.float32(1.5), np.array(2.0)):
        got = special.numpy_erf(v)
        assert type(got) is np.float64
        assert _bits(got) == _bits(scipy.special.erf(np.float64(v)))
    xs = np.random.default_rng(8).normal(0.0, 2.5, 2000)
    np.testing.assert_array_equal(_bits([special.numpy_erf(float(v)) for v in xs]), _bits(scipy.special.erf(xs)))


@pytest.mark.parametrize("shape", [(0,), (3, 0), (1,), (2, 3), (2, 5, 1, 32), (4, 3, 2, 700)])
def test_shapes_and_strides(shape):
    rng = np.random.default_rng(len(shape))
    x = rng.normal(0.0, 2.0, shape)
    got = special.numpy_erf(x)
    assert got.shape == shape and got.dtype == np.float64
    np.testing.assert_array_equal(_bits(got), _bits(scipy.special.erf(x)))
    if x.ndim >= 2:  # non-contiguous views
        for view in (x.T, x[..., ::2], x[::-1]):
            np.testing.assert_array_equal(_bits(special.numpy_erf(view)), _bits(scipy.special.erf(view)))


def test_the_input_is_left_alone():
    x = np.random.default_rng(1).normal(0.0, 3.0, 5000)
    for part in (x, x[:100]):
        keep = part.copy()
        special.numpy_erf(part)
        np.testing.assert_array_equal(part, keep)


def test_importing_the_detectors_fits_imports_no_scipy():
    import subprocess
    import sys

    code = ("import sys; import dzc.detection.special, dzc.detection.centroid, dzc.detection.trail, dzc.detection.psf;"
            "print(any(m == 'scipy' or m.startswith('scipy.') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# --------------------------------------------------------------------------- the detector with either erf
def _frames():
    """Simulated frames reaching each erf caller: isolated, blended and saturated stars (Gaussian
    fits, dzc.simulate.render), a trailed frame (trail fits, tests/psf_families' own renderer) and a
    sparse one (too few stars to measure the PSF: the circular model of psf.py), each with the
    module whose erf it must call."""
    rng = np.random.default_rng(2024)
    xy = np.column_stack([rng.uniform(6, 634, 40), rng.uniform(6, 474, 40)])
    xy = np.vstack([xy, [[200.3, 150.2], [204.3, 153.2]]])  # a close pair: two-star fits
    mag = np.r_[rng.uniform(3.0, 10.5, 40), 7.0, 7.5]  # mag 3-4: saturated
    busy = render_frame(xy, magnitude_to_electrons(mag), width_px=640, height_px=480, sky_gradient=(0.3, -0.2),
                        hot_pixels=40, cosmic_rays=20, rng=rng).data_adu
    fam = replace(family("trail-20"), halo_star=False)
    txy = np.column_stack([rng.uniform(30, 770, 25), rng.uniform(30, 570, 25)])
    trailed = render_family_frame(fam, txy, rng.uniform(5.0, 9.0, 25), np.tile([14.0, 4.0], (25, 1)), (600, 800), 5)
    sparse = render_frame([[60.3, 80.6], [140.2, 120.9]], magnitude_to_electrons(np.array([6.0, 7.0])), width_px=200,
                          height_px=200, rng=9).data_adu
    return {"busy": (busy, "centroid"), "trailed": (trailed.data_adu, "trail"), "sparse": (sparse, "psf")}


def _detect(monkeypatch, image, erf):
    """Detections with ``erf`` in the three modules that use it (psf imports it from
    dzc.detection.special when called), and how often each module called it."""
    calls = collections.Counter()

    def counted(name):
        def f(x):
            calls[name] += 1
            return erf(x)
        return f

    monkeypatch.setattr(centroid, "erf", counted("centroid"))
    monkeypatch.setattr(trail, "erf", counted("trail"))
    monkeypatch.setattr(special, "erf", counted("psf"))
    return detect_stars(image), calls


@pytest.fixture(scope="module")
def frames():
    return _frames()


@pytest.mark.parametrize("name", ["busy", "trailed", "sparse"])
def test_detector_finds_the_same_stars_with_either_erf(monkeypatch, frames, name):
    """Same count and flags, xy within 1e-9 px, flux within 1e-9 relative.

    With erf bit-identical the detections are too (and are here); the tolerance leaves room only for
    a host whose numpy ``exp`` is not the C library's (a unit in the last place of exp, seldom of
    erf, carried through the iterative fits), and is still 1e-7 of the 0.01 px centroid accuracy."""
    image, caller = frames[name]
    ours, calls_ours = _detect(monkeypatch, image, special.numpy_erf)
    monkeypatch.undo()
    theirs, calls_theirs = _detect(monkeypatch, image, scipy.special.erf)
    assert calls_ours == calls_theirs
    assert calls_ours[caller] > 0
    assert len(ours) == len(theirs) >= 2
    np.testing.assert_array_equal(ours.flags, theirs.flags)
    np.testing.assert_allclose(ours.xy_px, theirs.xy_px, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.flux, theirs.flux, rtol=1e-9, atol=0)


def test_erf_takes_scipys_ufunc_only_where_scipy_special_is_loaded(monkeypatch):
    """``erf`` never imports scipy; with ``scipy.special`` loaded it is scipy's (the same values)."""
    import sys

    x = np.linspace(-7.0, 7.0, 301)
    calls = []
    monkeypatch.setattr(special, "numpy_erf", lambda v: calls.append(1) or scipy.special.erf(v))
    np.testing.assert_array_equal(special.erf(x), scipy.special.erf(x))
    assert calls == []  # scipy.special is loaded in this process: its ufunc
    monkeypatch.delitem(sys.modules, "scipy.special")
    special.erf(x)
    assert calls == [1]
    assert "scipy.special" not in sys.modules  # not imported by erf
