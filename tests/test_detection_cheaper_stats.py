"""The detector's cheaper statistics and closed forms (issue 14, item 2).

The background level from 2x2 sums of the binned image and the noise from the median absolute
pixel difference estimate what the former subsample and IQR did, as precisely; the 2x2 closed
forms of the adaptive moments, the crop of their windows, the vectorised PSF consensus and the
slab-wise threshold map give the values of the general calls they replace.
"""

from __future__ import annotations

import numpy as np
import pytest

from dzc.detection import background, psf
from psf_reference import eig_clip as _eig_clip, inv2 as _inv2, windowed as _windowed


def _agree(major, minor, theta, i):
    """Which moments agree with candidate ``i``'s, one at a time (the reference of :func:`psf._agree_matrix`)."""
    dtheta = np.abs(np.angle(np.exp(2j * (theta - theta[i])))) / 2.0
    round_i = major[i] / max(minor[i], 1e-6) < psf.ELONGATED_RATIO
    return (np.abs(major / major[i] - 1.0) < psf.CONSENSUS_TOL) & (np.abs(minor / minor[i] - 1.0) < psf.CONSENSUS_TOL) & (
        round_i | (dtheta < psf.MAX_ANGLE_OFF_RAD))


def _eig_clip_eigh(c, lo, hi):
    """The former implementation: ``np.linalg.eigh``, eigenvalues clipped, matrix rebuilt."""
    w, v = np.linalg.eigh(c)
    w = np.clip(np.nan_to_num(w, nan=lo), lo, hi)
    return np.einsum("...ij,...j,...kj->...ik", v, w, v)


def test_closed_form_eig_clip_and_inverse_match_linalg():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(500, 2, 2))
    c = a @ np.swapaxes(a, 1, 2) * rng.uniform(0.01, 30.0, (500, 1, 1))
    c[:50] = np.eye(2) * rng.uniform(0.1, 10.0, (50, 1, 1))  # isotropic: equal eigenvalues
    c[50:100, 0, 1] = c[50:100, 1, 0] = 1e-12  # nearly isotropic
    c[50:100, 1, 1] = c[50:100, 0, 0]
    for lo, hi in ((0.05, 100.0), (1.0, 4.0), (0.5, 0.6)):
        got, want = _eig_clip(c, lo, hi), _eig_clip_eigh(c, lo, hi)
        assert np.allclose(got, want, rtol=1e-10, atol=1e-12 * hi)
        assert np.array_equal(got, np.swapaxes(got, 1, 2))
    m = _eig_clip(c, 0.1, 50.0)
    assert np.allclose(_inv2(m), np.linalg.inv(m), rtol=1e-10)
    nan = np.full((1, 2, 2), np.nan)  # a NaN matrix stays NaN (its eigenvalues count as lo)
    assert np.isnan(_eig_clip(nan, 0.1, 1.0)).all()


def _moments_full(d, good, origin, xy0, cov0, n_iter=psf.ADAPTIVE_ITERATIONS):
    """:func:`psf.adaptive_moments` with every window on the whole stamp (the former loop)."""
    b, h, w = d.shape
    xs = origin[:, 0:1] + np.arange(w)[None, :]
    ys = origin[:, 1:2] + np.arange(h)[None, :]
    xy = np.asarray(xy0, float).copy()
    lim = (0.25 * min(h, w)) ** 2
    m = _eig_clip(np.broadcast_to(np.asarray(cov0, float), (b, 2, 2)).copy(), psf.MIN_WINDOW_PX2, lim)
    c = m
    dg = np.where(good, d, 0.0)
    for _ in range(n_iter):
        _, wc, s0, xy = _windowed(dg, xs, ys, xy, m)
        with np.errstate(invalid="ignore", divide="ignore"):
            prec = _inv2(_eig_clip(wc, psf._MIN_EIG_PX2 * 0.5, lim)) - _inv2(m)
            c = _inv2(_eig_clip(prec, 1.0 / lim, 1.0 / (psf._MIN_EIG_PX2 * 0.5)))
        c = _eig_clip(c, psf._MIN_EIG_PX2, lim)
        m = _eig_clip(c, psf.MIN_WINDOW_PX2, lim)
    return xy, c, s0


def test_cropped_windows_give_the_whole_stamp_moments():
    rng = np.random.default_rng(5)
    half, n = 20, 24
    size = 2 * half + 1
    yy, xx = np.mgrid[0:size, 0:size]
    sig = rng.uniform(1.0, 2.5, n)
    sig[-3:] = (5.0, 6.0, 7.0)  # broad ones: their group keeps the whole stamp
    dx, dy = rng.uniform(-0.5, 0.5, (2, n))
    d = np.stack([1e4 * np.exp(-0.5 * ((xx - half - dx[i]) ** 2 + (yy - half - dy[i]) ** 2) / sig[i] ** 2)
                  for i in range(n)]) + rng.normal(0, 20.0, (n, size, size))
    good = rng.uniform(size=d.shape) > 0.01
    origin = rng.integers(0, 3000, (n, 2))
    xy0 = origin + half + rng.uniform(-0.5, 0.5, (n, 2))
    got = psf.adaptive_moments(d, good, origin, xy0, np.eye(2) * 3.0)
    want = _moments_full(d, good, origin, xy0, np.eye(2) * 3.0)
    for g, w in zip(got, want):
        assert np.allclose(g, w, rtol=1e-9, atol=1e-9)


def test_agreement_matrix_is_the_rows_of_agree():
    rng = np.random.default_rng(1)
    for n in (1, 3, 12, 40):
        major = rng.uniform(1.0, 3.0, n)
        minor = major * rng.uniform(0.4, 1.0, n)
        theta = rng.uniform(-np.pi, np.pi, n)
        a = psf._agree_matrix(major, minor, theta)
        assert all(np.array_equal(a[i], _agree(major, minor, theta, i)) for i in range(n))


@pytest.mark.parametrize("shape", [(7, 9), (64, 64), (512, 333)])
def test_slabs_of_the_bilinear_map_are_its_rows(shape):
    rng = np.random.default_rng(2)
    mesh = rng.normal(size=(5, 4))
    cv, cu = np.linspace(0.5, shape[0] - 1.5, 5), np.linspace(1.0, shape[1] - 2.0, 4)
    coord_v, coord_u = np.arange(shape[0]), np.arange(shape[1])
    full = background.bilinear_map(mesh, coord_v, cv, coord_u, cu)
    rows = background.BilinearRows.of(mesh, coord_v, cv, coord_u, cu)
    for v0, v1 in ((0, shape[0]), (0, 1), (2, min(5, shape[0])), (shape[0] - 1, shape[0])):
        assert np.array_equal(rows.slab(v0, v1), full[v0:v1])
    w = background.interpolation_matrix(coord_v, cv) @ mesh @ background.interpolation_matrix(coord_u, cu).T
    assert np.allclose(full, w)
    r = rng.normal(size=(3, 10))
    for idx in ([0, 0, 1, 3, 3, 9], [2, 2, 2], [3], [], [4, 2, 7]):
        idx = np.asarray(idx, dtype=np.int64)
        assert np.array_equal(background._Columns.of(idx).gather(r), r[:, idx])


def test_level_and_noise_of_sky_with_gradient_and_stars():
    """Level from the 2x2 sums, noise from the median |difference|: unbiased and as precise as the
    former estimators (the scatter over the boxes is compared)."""
    rng = np.random.default_rng(7)
    hb = wb = 1024
    yy, xx = np.mgrid[0:hb, 0:wb]
    sky = 4000.0 + 0.3 * xx - 0.2 * yy
    sigma = 40.0
    img = (sky + rng.normal(0.0, sigma, (hb, wb))).astype(np.float32)
    sx, sy = rng.integers(5, wb - 5, 300), rng.integers(5, hb - 5, 300)
    img[sy, sx] += 5000.0  # stars / hot pixels: the upper tail
    mesh = background.estimate_background(img, box_px=128)
    level_true = 4000.0 + 0.3 * mesh.centres_u[None, :] - 0.2 * mesh.centres_v[:, None]
    err = mesh.level_binned - level_true
    assert abs(np.median(err)) < 0.05 * sigma and np.std(err) < 0.05 * sigma
    assert abs(np.median(mesh.sigma_binned) / sigma - 1.0) < 0.02
    assert np.std(mesh.sigma_binned / sigma) < 0.03
    # the median |d| is half the IQR of symmetric differences
    d = rng.normal(0.0, 1.0, (64, 1024)).astype(np.float32)
    q1, q3 = np.percentile(d, [25, 75], axis=1)
    sig = background._diff_sigma(d.copy())
    assert np.allclose(sig, (q3 - q1) * background._IQR_TO_SIGMA / np.sqrt(2.0), rtol=0.12)
    owned = d.copy()
    assert np.array_equal(background._diff_sigma(owned, lambda: d.copy()), sig)
