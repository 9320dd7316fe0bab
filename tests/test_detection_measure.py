"""The stamp fits of :mod:`dzc.detection.measure`: the cosmic-ray refit and the pair splitting.

Stars are Moffat profiles (beta 5, FWHM 2.5 px) rendered by :mod:`tests.psf_families`
(analytic profile on an oversampled sub-pixel grid), not the fitter's pixel-integrated
Gaussian; cosmic-ray hits are single pixels added to the frame.  Pixel convention: 0-based,
(0, 0) is the centre of the first pixel, x = column, y = row.
"""

from dataclasses import replace

import numpy as np
import pytest

import dzc.detection.measure as measure
from dzc.detection.background import bin2x2, estimate_background
from dzc.detection.measure import FitContext, measure_candidates, split_blends
from dzc.detection.segment import Candidates
from dzc.units import PX

from psf_families import family, render_stamp

FAMILY = replace(family("moffat-b5"), halo_star=False, hot_pixels=0, cosmic_rays=0)
SHAPE = (96, 96)
SKY_ADU = 200.0
NOISE_ADU = 6.0
STAR_FLUX_ADU = 1e5  # peak ~1e4 ADU, SNR ~ 2000
SIGMA0_PX = 1.1  # starting sigma of the fits (the Moffat's FWHM / 2.35)
#: A hit of 4000 ADU 1.8-2.5 px from the centre pulls an unclipped fit by 0.04-0.1 px.
HIT_ADU = 4000.0
HIT_RADIUS_PX = (1.8, 2.5)
#: Clipped and refitted, the centroid is back within the noise (~0.005 px at this SNR).
CLIPPED_TOL_PX = 0.02 * PX
UNCLIPPED_MIN_ERR_PX = 0.03 * PX
#: Unequal pairs the segmentation cannot resolve (no dip between them): companion 0.3-0.6 of the
#: primary, 2-3 px apart (1.8-2.7 PSF sigma).
PAIR_RATIO = (0.3, 0.6)
PAIR_SEPARATION_PX = (2.0, 3.0)
#: Each star of a split pair lies within this of its true position (observed <= 0.025 px).
PAIR_TOL_PX = 0.06 * PX


def _frame(xy, flux, seed, hits=()):
    rng = np.random.default_rng(seed)
    img = SKY_ADU + rng.normal(0.0, NOISE_ADU, SHAPE)
    for (x, y), f in zip(xy, flux):
        p, x0, y0 = render_stamp(FAMILY, x, y, np.zeros(2))
        img[y0 : y0 + p.shape[0], x0 : x0 + p.shape[1]] += f * p
    for hx, hy in hits:
        img[hy, hx] += HIT_ADU
    return img.astype(np.float32)


def _fit_brightest(img, **kw):
    """FitContext of ``img`` and the fit of one candidate at its brightest pixel."""
    mesh = estimate_background(bin2x2(img), box_px=32)
    grid = mesh.full_resolution(*img.shape)
    ctx = FitContext(img, grid, np.zeros(img.shape, bool), 65535.0, None, mesh.level_adu / mesh.noise_adu**2)
    iy, ix = np.unravel_index(int(np.argmax(img)), img.shape)
    cand = Candidates(np.array([ix]), np.array([iy]), np.array([float(img[iy, ix]) - SKY_ADU]), np.array([0]), 1, 0)
    return ctx, measure_candidates(ctx, cand, np.array([False]), SIGMA0_PX, **kw)


@pytest.fixture
def fit_calls(monkeypatch):
    """Number of stamps of each fit_gaussians call made by measure.py."""
    calls = []
    real = measure.fit_gaussians

    def spy(data, *args, **kw):
        calls.append(len(data))
        return real(data, *args, **kw)

    monkeypatch.setattr(measure, "fit_gaussians", spy)
    return calls


@pytest.mark.parametrize("seed", range(6))
def test_cosmic_ray_on_a_star_is_clipped_and_the_star_refitted(seed, fit_calls):
    rng = np.random.default_rng(seed)
    x, y = 48.0 + rng.uniform(-0.5, 0.5), 47.0 + rng.uniform(-0.5, 0.5)
    ang, r = rng.uniform(0.0, 2.0 * np.pi), rng.uniform(*HIT_RADIUS_PX)
    hit = (int(round(x + r * np.cos(ang))), int(round(y + r * np.sin(ang))))
    img = _frame([(x, y)], [STAR_FLUX_ADU], seed, hits=[hit])
    assert img[hit[1], hit[0]] < img.max()  # the star's peak is the candidate, not the hit

    _, clipped = _fit_brightest(img)
    assert fit_calls == [1, 1]  # the fit, then the refit of the stamp without the hit
    assert clipped.ok[0]
    assert np.hypot(clipped.x[0] - x, clipped.y[0] - y) < CLIPPED_TOL_PX

    fit_calls.clear()
    _, raw = _fit_brightest(img, clip=False)
    assert fit_calls == [1]
    assert np.hypot(raw.x[0] - x, raw.y[0] - y) > UNCLIPPED_MIN_ERR_PX  # the hit matters


@pytest.mark.parametrize("seed", range(8))
def test_unresolved_pair_is_split_into_two_stars(seed, fit_calls):
    rng = np.random.default_rng(seed)
    c = np.array([48.0, 47.0]) + rng.uniform(-0.5, 0.5, 2)
    ang, ratio, sep = rng.uniform(0.0, np.pi), rng.uniform(*PAIR_RATIO), rng.uniform(*PAIR_SEPARATION_PX)
    half = 0.5 * sep * np.array([np.cos(ang), np.sin(ang)])
    pair = np.array([c - half, c + half])
    img = _frame(pair, [STAR_FLUX_ADU, ratio * STAR_FLUX_ADU], seed)
    # the PSF sigma the detector would measure from isolated stars of the frame
    _, iso = _fit_brightest(_frame([(48.3, 47.6)], [STAR_FLUX_ADU], 1000 + seed))
    ctx, single = _fit_brightest(img)
    assert np.hypot(*(pair - [single.x[0], single.y[0]]).T).max() > 0.5 * sep - 0.3  # one fit between them

    fit_calls.clear()
    split = split_blends(ctx, single, np.array([0]), float(iso.sigma[0]), min_snr=5.0)
    assert fit_calls == [1, 1]  # the one-star and the two-star fit of the stamp
    assert split.index.tolist() == [0]
    xy = np.column_stack([split.x, split.y])
    bright = int(np.argmax(split.flux))
    assert np.hypot(*(xy[bright] - pair[0])) < PAIR_TOL_PX
    assert np.hypot(*(xy[1 - bright] - pair[1])) < PAIR_TOL_PX
    # both fluxes carry the same Gaussian-vs-Moffat loss: their ratio is the true one
    assert split.flux[1 - bright] / split.flux[bright] == pytest.approx(ratio, abs=0.05)
    assert np.all(split.snr > 5.0) and np.all(np.isfinite(split.ex)) and np.all(split.ex > 0)


def test_split_blends_without_candidates_returns_no_pairs():
    img = _frame([(48.0, 47.0)], [STAR_FLUX_ADU], 0)
    ctx, single = _fit_brightest(img)
    split = split_blends(ctx, single, np.zeros(0, dtype=np.int64), None, min_snr=5.0)
    assert split.index.size == 0 and split.x.size == 0
