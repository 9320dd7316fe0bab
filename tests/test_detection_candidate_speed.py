"""The detector's per-candidate fast paths give the very values of the loops they replace.

Each fast piece of the PSF measurement (:mod:`dzc.detection.psf`), the hot-pixel screen
(:mod:`dzc.detection.shapes`) and the stamp fits (:mod:`dzc.detection.measure`,
:mod:`dzc.detection.centroid`) against a copy of the former code: one gather of all neighbours or
stamps instead of a Python loop, one stacked background product, the Levenberg-Marquardt state's
Jacobian reused for the covariance.  Values are compared bit for bit.  Pixel convention: 0-based,
x = column, y = row.
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest
from scipy.special import erf

from dzc.detection import centroid, measure, psf, shapes, windowed
from dzc.detection.background import bin2x2, estimate_background
from dzc.detection.measure import FitContext
from dzc.detection.segment import Candidates
from psf_reference import eig_clip as _eig_clip, inv2 as _inv2, windowed as _windowed


def _same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype
    assert np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")


def _blas_same(a, b):
    """:func:`_same` for what comes from the sky mesh's matrix products: all stamps' products at once
    against one product per stamp are equal bit for bit with this machine's BLAS (the detector relies
    on no more than that); another BLAS may sum in another order, hence 1e-13 relative for floats."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind != "f":
        return _same(a, b)
    assert a.shape == b.shape and a.dtype == b.dtype
    np.testing.assert_allclose(a, b, rtol=1e-13, atol=0, equal_nan=True)


def _image(rng, shape=(64, 80), dtype=np.float32, nan_fraction=0.02):
    img = (rng.normal(300.0, 20.0, shape) + rng.exponential(200.0, shape)).astype(dtype)
    if np.issubdtype(dtype, np.floating):
        img[rng.random(shape) < nan_fraction] = np.nan
    return img


# ----------------------------------------------------------------------------- the former loops
def _ring_sum_loop(image, x_px, y_px, level_adu):
    h, w = image.shape
    xc, yc = np.clip(x_px, 1, w - 2), np.clip(y_px, 1, h - 2)
    tot = sum(image[yc + dy, xc + dx].astype(float) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx)
    return tot - 8.0 * np.asarray(level_adu, float)


def _pair_neighbour_level_loop(image, x_px, y_px, level_adu):
    h, w = image.shape
    lvl = np.asarray(level_adu, dtype=float)
    out = []
    for pairs in ((((0, -1), (0, 1)), ((-1, 0), (1, 0))), (((-1, -1), (1, 1)), ((-1, 1), (1, -1)))):
        means = []
        for pair in pairs:
            tot = np.zeros(np.shape(x_px))
            cnt = np.zeros(np.shape(x_px))
            for dy, dx in pair:
                y2, x2 = y_px + dy, x_px + dx
                ok = (y2 >= 0) & (y2 < h) & (x2 >= 0) & (x2 < w)
                v = image[np.clip(y2, 0, h - 1), np.clip(x2, 0, w - 1)] - lvl
                ok &= np.isfinite(v)
                tot += np.where(ok, v, 0.0)
                cnt += ok
            with np.errstate(invalid="ignore", divide="ignore"):
                means.append(np.where(cnt > 0, tot / cnt, np.nan))
        out.append(np.fmin(means[0], means[1]))
    return out[0], out[1]


def _local_max_loop(image, artefact, found, xb, yb):
    h, w = image.shape
    found = found.copy()
    vb = image[yb, xb]
    for oy in (-1, 0, 1):
        for ox in (-1, 0, 1):
            if oy == 0 and ox == 0:
                continue
            y2, x2 = np.clip(yb + oy, 0, h - 1), np.clip(xb + ox, 0, w - 1)
            u = np.where(artefact[y2, x2] | ~np.isfinite(image[y2, x2]), -np.inf, image[y2, x2])
            found &= vb >= u
    return found


@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_neighbour_levels_and_ring_sums_are_the_former_loops(dtype):
    rng = np.random.default_rng(0)
    img = _image(rng, dtype=dtype)
    h, w = img.shape
    # points anywhere, the border and the corners included, as (N,) and (N, M) arrays
    x = np.r_[rng.integers(0, w, 300), 0, w - 1, 0, w - 1]
    y = np.r_[rng.integers(0, h, 300), 0, 0, h - 1, h - 1]
    lvl = rng.normal(300.0, 5.0, x.size)
    for xs, ys, level in ((x, y, lvl), (x.reshape(-1, 4), y.reshape(-1, 4), lvl.reshape(-1, 4)), (x, y, 310.0)):
        for got, want in zip(shapes.pair_neighbour_level(img, xs, ys, level),
                             _pair_neighbour_level_loop(img, xs, ys, level)):
            _same(got, want)
        _same(shapes.ring_sum(img, xs, ys, level), _ring_sum_loop(img, xs, ys, level))


def test_light_beside_artefacts_is_the_former_loop():
    rng = np.random.default_rng(1)
    img = _image(rng, nan_fraction=0.05)
    h, w = img.shape
    art = rng.random(img.shape) < 0.2
    x, y = rng.integers(0, w, 400), rng.integers(0, h, 400)
    lvl, sig = np.full(x.size, 300.0), np.full(x.size, 20.0)
    found, xb, yb = shapes.light_beside_artefacts(img, art, lvl, sig, x, y)
    # the search itself is unchanged; the local-maximum test is the former loop's
    r = np.arange(-2, 3)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    yy = np.clip(y[:, None] + dy.ravel()[None, :], 0, h - 1)
    xx = np.clip(x[:, None] + dx.ravel()[None, :], 0, w - 1)
    v = img[yy, xx] - lvl[:, None]
    v = np.where(art[yy, xx] | ~np.isfinite(v), -np.inf, v)
    best = np.argmax(v, axis=1)
    rows = np.arange(best.size)
    _same(xb, xx[rows, best])
    _same(yb, yy[rows, best])
    _same(found, _local_max_loop(img, art, v[rows, best] > 6.0 * sig, xb, yb))
    assert 0 < found.sum() < found.size
    empty = shapes.light_beside_artefacts(img, art, lvl[:0], sig[:0], x[:0], y[:0])
    assert all(a.size == 0 for a in empty)


def test_stamps_at_copies_the_slices_and_repeats_the_last_row_and_column():
    rng = np.random.default_rng(2)
    for img in (_image(rng, (50, 70)), rng.random((50, 70)) < 0.3):
        h, w = img.shape
        for hh, ww in ((7, 9), (16, 16)):
            x0 = np.r_[rng.integers(0, w - ww, 20), w - ww, w - 3, 0]
            y0 = np.r_[rng.integers(0, h - hh, 20), h - 2, h - hh, 0]
            got = shapes.stamps_at(img, x0, y0, (hh, ww))
            rows = np.minimum(y0[:, None] + np.arange(hh), h - 1)
            cols = np.minimum(x0[:, None] + np.arange(ww), w - 1)
            _same(got, img[rows[:, :, None], cols[:, None, :]])
            # origins before the frame's start repeat its first row and column
            xn, yn = np.r_[x0, -3, 5], np.r_[y0, 4, -2]
            rows = np.clip(yn[:, None] + np.arange(hh), 0, h - 1)
            cols = np.clip(xn[:, None] + np.arange(ww), 0, w - 1)
            _same(shapes.stamps_at(img, xn, yn, (hh, ww)), img[rows[:, :, None], cols[:, None, :]])
            inner = slice(0, 20)
            _same(shapes.stamps_at(img, x0[inner], y0[inner], (hh, ww)),
                  np.stack([img[b : b + hh, a : a + ww] for a, b in zip(x0[inner], y0[inner])]))


# ----------------------------------------------------------------------------- the stamp fits
def _context(rng, shape=(120, 140)):
    """A frame with stars (some at the border, some saturated), NaNs and an artefact mask."""
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    img = rng.normal(400.0, 15.0, shape)
    xs = np.r_[rng.uniform(8, shape[1] - 8, 14), 0.2, shape[1] - 0.8, 30.0, 33.0]
    ys = np.r_[rng.uniform(8, shape[0] - 8, 14), 40.0, 2.0, shape[0] - 1.3, 60.0]
    for x, y, f in zip(xs, ys, np.r_[rng.uniform(2e3, 8e4, xs.size - 4), 3e5, 2e5, 5e4, 3e5]):
        img += f / (2 * np.pi * 1.6**2) * np.exp(-0.5 * ((xx - x) ** 2 + (yy - y) ** 2) / 1.6**2)
    img = img.astype(np.float32)
    img[rng.random(shape) < 0.003] = np.nan
    sat = 6000.0
    img = np.where(img > sat, np.float32(sat), img)
    mesh = estimate_background(bin2x2(np.nan_to_num(img, nan=400.0)), box_px=32)
    art = rng.random(shape) < 0.01
    ctx = FitContext(img, mesh.full_resolution(*shape), art, sat, None, mesh.level_adu / mesh.noise_adu**2)
    ix = np.clip(np.rint(xs).astype(np.int64), 0, shape[1] - 1)
    iy = np.clip(np.rint(ys).astype(np.int64), 0, shape[0] - 1)
    region = np.arange(ix.size)
    region[-1] = region[-2]  # two peaks of one region: a joint fit of two stars
    cands = Candidates(ix, iy, np.nan_to_num(img[iy, ix] - 400.0).astype(float), region, ix.size, 0)
    return ctx, cands


def _windowed_stamps_loop(ctx, cands, half):
    """The former :func:`windowed._stamps`: each candidate's stamp cut on its own."""
    img = ctx.image
    h_img, w_img = img.shape
    n, size = cands.x_px.size, 2 * half + 1
    d = np.zeros((n, size, size))
    good = np.zeros((n, size, size), dtype=bool)
    sat = np.zeros((n, size, size), dtype=bool)
    origin = np.column_stack([cands.x_px - half, cands.y_px - half]).astype(np.int64)
    noise = np.zeros(n)
    for i in range(n):
        x0, y0 = int(origin[i, 0]), int(origin[i, 1])
        xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + size, w_img), min(y0 + size, h_img)
        raw = img[ya:yb, xa:xb].astype(float)
        dd = raw - ctx.grid.level(ya, yb, xa, xb)
        noise[i] = ctx.grid.sigma_point(float(cands.x_px[i]), float(cands.y_px[i]))
        with np.errstate(invalid="ignore"):
            g = np.isfinite(raw) & (raw < ctx.saturation_adu) & (dd > -windowed._DEAD_SIGMA * noise[i])
            s = raw >= ctx.saturation_adu
        g &= ~ctx.artefact_mask[ya:yb, xa:xb]
        sl = (i, slice(ya - y0, yb - y0), slice(xa - x0, xb - x0))
        d[sl], good[sl], sat[sl] = np.where(g, dd, 0.0), g, s
    return d, good, sat, origin, noise


def test_windowed_stamps_are_those_cut_one_by_one():
    rng = np.random.default_rng(7)
    for half in (9, 20):
        ctx, cands = _context(rng)
        for got, want in zip(windowed._stamps(ctx, cands, half), _windowed_stamps_loop(ctx, cands, half)):
            _blas_same(got, want)


def _cut_stamps_loop(ctx, seeds, shape, stamps):
    """The former :func:`measure._cut_stamps`: each stamp cut, weighted and started on its own."""
    k, hh, ww = shape
    img, sat_level = ctx.image, ctx.saturation_adu
    nb = len(stamps)
    bt = measure._Batch(
        data=np.zeros((nb, hh, ww)), weight=np.zeros((nb, hh, ww)), raw=np.full((nb, hh, ww), np.nan),
        badpix=np.zeros((nb, hh, ww), dtype=bool), origin=np.zeros((nb, 2), dtype=np.int64),
        init_f=np.zeros((nb, k)), init_xy=np.zeros((nb, k, 2)), noise=np.zeros(nb), bkg_med=np.zeros(nb),
        mem=np.zeros((nb, k), dtype=np.int64),
    )
    for b, (members, x0, x1, y0, y1) in enumerate(stamps):
        raw = img[y0:y1, x0:x1].astype(float)
        bk = ctx.grid.level(y0, y1, x0, x1)
        sig_pix = ctx.grid.sigma_point(0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1))
        d = raw - bk
        with np.errstate(invalid="ignore"):
            good = np.isfinite(raw) & (raw < sat_level) & (d > -measure._DEAD_SIGMA * sig_pix)
        good &= ~ctx.artefact_mask[y0:y1, x0:x1]
        sh = (y1 - y0, x1 - x0)
        bt.data[b, : sh[0], : sh[1]] = np.where(good, d, 0.0)
        bt.weight[b, : sh[0], : sh[1]] = good
        bt.raw[b, : sh[0], : sh[1]] = raw
        bt.badpix[b, : sh[0], : sh[1]] = ~good & ~(raw >= sat_level)
        bt.origin[b] = (x0, y0)
        bt.noise[b] = sig_pix
        if seeds.sat_peak[members].any():
            bt.bkg_med[b] = float(np.median(bk))
        bt.mem[b] = members
        for j, i in enumerate(members):
            bt.init_xy[b, j], bt.init_f[b, j] = measure._initial_guess(ctx, seeds, i, (x0, y0), bk, d, good, sig_pix)
    return bt


def _batches_loop(cands, group, half_i, shape):
    h_img, w_img = shape
    order = np.argsort(group, kind="stable")
    batches = {}
    for members in np.split(order, np.flatnonzero(np.diff(group[order])) + 1):
        hm = half_i[members]
        x0 = max(int(np.min(cands.x_px[members] - hm)), 0)
        x1 = min(int(np.max(cands.x_px[members] + hm)) + 1, w_img)
        y0 = max(int(np.min(cands.y_px[members] - hm)), 0)
        y1 = min(int(np.max(cands.y_px[members] + hm)) + 1, h_img)
        key = (len(members), -(-(y1 - y0) // 8) * 8, -(-(x1 - x0) // 8) * 8)
        batches.setdefault(key, []).append((members, x0, x1, y0, y1))
    return batches


def test_stamps_of_a_batch_are_those_cut_one_by_one():
    rng = np.random.default_rng(3)
    for _ in range(4):
        ctx, cands = _context(rng)
        sat_peak = np.asarray(ctx.image[cands.y_px, cands.x_px] >= ctx.saturation_adu)
        assert sat_peak.any()
        sigma0 = 1.6
        half_i = np.full(cands.x_px.size, 7) + rng.integers(0, 3, cands.x_px.size)
        group = measure._groups(cands, radius_px=14.0)
        batches = measure._batches(cands, group, half_i, ctx.image.shape)
        want_batches = _batches_loop(cands, group, half_i, ctx.image.shape)
        assert list(batches) == list(want_batches)
        seeds = measure._Seeds(cands, sat_peak, np.where(sat_peak, 1.5, 0.0), np.column_stack([cands.x_px, cands.y_px])
                               + 0.25, sigma0, measure._peak_fraction(sigma0))
        for key, stamps in batches.items():
            for (m, *box), (wm, *wbox) in zip(stamps, want_batches[key]):
                _blas_same(m, wm)
                assert box == wbox
            got, want = measure._cut_stamps(ctx, seeds, key, stamps), _cut_stamps_loop(ctx, seeds, key, stamps)
            for f in fields(measure._Batch):
                _blas_same(getattr(got, f.name), getattr(want, f.name))


# the former Levenberg-Marquardt iteration of centroid.fit_gaussians
def _profiles_loop(coord, centre, sigma):
    s = sigma[:, :, None]
    u = coord[:, None, :] - centre[:, :, None]
    a_hi, a_lo = u + 0.5, u - 0.5
    inv = 1.0 / (centroid._SQRT2 * s)
    p = 0.5 * (erf(a_hi * inv) - erf(a_lo * inv))
    g_hi = np.exp(-0.5 * (a_hi / s) ** 2) * (centroid._INV_SQRT2PI / s)
    g_lo = np.exp(-0.5 * (a_lo / s) ** 2) * (centroid._INV_SQRT2PI / s)
    return p, g_lo - g_hi, -(a_hi * g_hi - a_lo * g_lo) / s


def _jacobian_loop(params, bkg, xs, ys):
    n4 = centroid.NPAR_STAR
    b, k, _ = params.shape
    amp, sig = params[:, :, 0], params[:, :, 3]
    px, dpx, dpxs = _profiles_loop(xs, params[:, :, 1], sig)
    py, dpy, dpys = _profiles_loop(ys, params[:, :, 2], sig)
    pxy = py[:, :, :, None] * px[:, :, None, :]
    a4 = amp[:, :, None, None]
    jac = np.empty((b, n4 * k + 1, ys.shape[1], xs.shape[1]))
    jac[:, 0 : n4 * k : n4] = pxy
    jac[:, 1 : n4 * k : n4] = a4 * py[:, :, :, None] * dpx[:, :, None, :]
    jac[:, 2 : n4 * k : n4] = a4 * dpy[:, :, :, None] * px[:, :, None, :]
    jac[:, 3 : n4 * k : n4] = a4 * (dpys[:, :, :, None] * px[:, :, None, :] + py[:, :, :, None] * dpxs[:, :, None, :])
    jac[:, n4 * k] = 1.0
    return jac, (a4 * pxy).sum(axis=1) + bkg[:, None, None], pxy


def _lm_step_loop(st, data, weight, xs, ys, frozen, options):
    n4 = centroid.NPAR_STAR
    nb, h, w = data.shape
    k = st.params.shape[1]
    npar = n4 * k + 1
    eye = np.eye(npar)
    lo_xy = np.stack([xs[:, 0] - 1.0, ys[:, 0] - 1.0], axis=1)[:, None, :]
    hi_xy = np.stack([xs[:, -1] + 1.0, ys[:, -1] + 1.0], axis=1)[:, None, :]
    act = np.flatnonzero(~st.done)
    na = act.size
    jf = st.jac[act].reshape(na, npar, h * w)
    jw = jf * weight.reshape(nb, 1, h * w)[act]
    hess = jw @ jf.transpose(0, 2, 1)
    grad = jw @ st.resid[act].reshape(na, h * w, 1)
    hess[:, frozen, :] = 0.0
    hess[:, :, frozen] = 0.0
    grad[:, frozen] = 0.0
    dg = np.diagonal(hess, axis1=1, axis2=2).copy()
    dg = np.where(dg > 0, dg, 1.0)
    step = centroid._solve_steps(hess + (st.lam[act, None] * dg)[:, :, None] * eye + frozen * eye, grad)
    p_new = st.params[act] + step[:, : n4 * k].reshape(na, k, n4)
    p_new[:, :, 1:3] = np.clip(p_new[:, :, 1:3], lo_xy[act], hi_xy[act])
    p_new[:, :, 3] = np.clip(p_new[:, :, 3], *options.sigma_bounds_px)
    b_new = st.bkg[act] + step[:, n4 * k]
    jac_n, m_new, _ = _jacobian_loop(p_new, b_new, xs[act], ys[act])
    r_new = data[act] - m_new
    chi2_new = np.einsum("bhw,bhw->b", weight[act] * r_new, r_new)
    better = (chi2_new <= st.chi2[act]) & np.isfinite(chi2_new)
    move = np.maximum(np.abs(step[:, 1 : n4 * k : n4]).max(axis=1), np.abs(step[:, 2 : n4 * k : n4]).max(axis=1))
    acc = act[better]
    st.params[acc], st.bkg[acc], st.jac[acc] = p_new[better], b_new[better], jac_n[better]
    st.resid[acc], st.chi2[acc] = r_new[better], chi2_new[better]
    st.lam[act] = np.where(better, st.lam[act] * centroid._LM_DOWN, st.lam[act] * centroid._LM_UP)
    st.done[act] = (better & (move < options.tol_px)) | (st.lam[act] > centroid._LM_GIVE_UP)


def _fit_loop(data, weight, origin, init_flux, init_xy, init_sigma, options=centroid.GaussFitOptions()):
    """The former fit: every step on gathered rows, the final Jacobian computed again."""
    n4 = centroid.NPAR_STAR
    nb, h, w = data.shape
    k = init_flux.shape[1]
    npar = n4 * k + 1
    xs = origin[:, 0:1].astype(float) + np.arange(w)[None, :]
    ys = origin[:, 1:2].astype(float) + np.arange(h)[None, :]
    params = np.empty((nb, k, n4))
    params[:, :, 0], params[:, :, 1:3] = init_flux, init_xy
    sig0 = np.asarray(init_sigma, dtype=float)
    params[:, :, 3] = np.clip(sig0[:, None] if sig0.ndim == 1 else sig0, *options.sigma_bounds_px)
    frozen = np.zeros(npar, dtype=bool)
    if not options.fit_sigma:
        frozen[3 : n4 * k : n4] = True
    jac, model, _ = _jacobian_loop(params, np.zeros(nb), xs, ys)
    resid = data - model
    st = centroid._LmState(params, np.zeros(nb), np.full(nb, centroid._LM_LAMBDA0), jac, resid,
                           np.einsum("bhw,bhw->b", weight * resid, resid), np.zeros(nb, dtype=bool))
    for _ in range(options.max_iter):
        if st.done.all():
            break
        _lm_step_loop(st, data, weight, xs, ys, frozen, options)
    jac, model, pxy = _jacobian_loop(st.params, st.bkg, xs, ys)
    return st.params, st.bkg, jac, pxy, weight * (data - model)


def _stamps_with_stars(rng, nb, k, size=16):
    yy, xx = np.mgrid[0:size, 0:size]
    origin = rng.integers(0, 3000, (nb, 2))
    xy = origin[:, None, :] + rng.uniform(4, size - 4, (nb, k, 2))
    flux = rng.uniform(500, 5e4, (nb, k))
    sig = rng.uniform(0.8, 2.5, (nb, k))
    data = rng.normal(0.0, 10.0, (nb, size, size))
    for j in range(k):
        dx = xx[None] + origin[:, 0, None, None] - xy[:, j, 0, None, None]
        dy = yy[None] + origin[:, 1, None, None] - xy[:, j, 1, None, None]
        data += (flux[:, j] / (2 * np.pi * sig[:, j] ** 2))[:, None, None] * np.exp(
            -0.5 * (dx**2 + dy**2) / sig[:, j, None, None] ** 2)
    weight = (rng.random(data.shape) > 0.03).astype(float)
    weight[0] = 0.0  # an empty stamp: singular systems, the least-squares fallback
    data *= weight
    start = xy + rng.normal(0.0, 0.4, xy.shape)
    return data, weight, origin, flux * rng.uniform(0.7, 1.3, flux.shape), start, np.full(nb, 1.5)


@pytest.mark.parametrize("k, fit_sigma", [(1, True), (2, True), (1, False)])
def test_fit_gaussians_is_the_former_iteration(k, fit_sigma):
    rng = np.random.default_rng(10 + k)
    options = centroid.GaussFitOptions(fit_sigma=fit_sigma)
    for nb in (1, 7, 30):
        args = _stamps_with_stars(rng, nb, k)
        fit = centroid.fit_gaussians(*args, options=options)
        params, bkg, _, pxy, resid = _fit_loop(*args, options=options)
        _same(fit.flux, params[:, :, 0])
        _same(fit.x_px, params[:, :, 1])
        _same(fit.y_px, params[:, :, 2])
        _same(fit.sigma_px, params[:, :, 3])
        _same(fit.background, bkg)
        _same(fit.model, params[:, :, 0][:, :, None, None] * pxy)
        _same(fit.residual, resid)
        _same(fit.sum_p2, np.einsum("bkhw,bhw->bk", pxy * pxy, args[1]))


def test_jacobian_is_the_former_one():
    rng = np.random.default_rng(4)
    for k in (1, 3):
        params = np.stack([rng.uniform(1e2, 1e5, (9, k)), rng.uniform(10, 20, (9, k)), rng.uniform(30, 45, (9, k)),
                           rng.uniform(0.3, 12.0, (9, k))], axis=-1)
        bkg = rng.normal(0, 5, 9)
        xs = 8.0 + np.arange(16)[None, :] + np.zeros((9, 1))
        ys = 30.0 + np.arange(12)[None, :] + np.zeros((9, 1))
        for got, want in zip(centroid._jacobian(params, bkg, xs, ys), _jacobian_loop(params, bkg, xs, ys)):
            _same(got, want)


# ----------------------------------------------------------------------------- the PSF's moments
def test_psf_stamps_are_those_cut_one_by_one():
    rng = np.random.default_rng(5)
    ctx, _ = _context(rng, (160, 160))
    half = 20
    xs, ys = rng.integers(half, 160 - half, 12), rng.integers(half, 160 - half, 12)
    d, good, origin = psf._stamps(ctx.image, ctx.grid, xs, ys, half, ctx.saturation_adu)
    size = 2 * half + 1
    for i, (x, y) in enumerate(zip(xs, ys)):
        raw = ctx.image[y - half : y + half + 1, x - half : x + half + 1].astype(float)
        _blas_same(d[i], raw - ctx.grid.level(y - half, y - half + size, x - half, x - half + size))
        with np.errstate(invalid="ignore"):
            _blas_same(good[i], np.isfinite(raw) & (raw < ctx.saturation_adu))
        _blas_same(origin[i], np.array([x - half, y - half]))


def _eig_clip_former(c, lo, hi):
    a, b, d = c[..., 0, 0], c[..., 1, 0], c[..., 1, 1]
    half_tr = 0.5 * (a + d)
    disc = np.hypot(0.5 * (a - d), b)
    w1, w2 = half_tr + disc, half_tr - disc
    v1, v2 = np.fmin(np.fmax(w1, lo), hi), np.fmin(np.fmax(w2, lo), hi)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(disc > 0, (v1 - v2) / (2.0 * disc), 1.0)
    shift = v2 - k * w2
    out = np.empty(c.shape)
    out[..., 0, 0], out[..., 1, 1] = k * a + shift, k * d + shift
    out[..., 0, 1] = out[..., 1, 0] = k * b
    return out


def _windowed_former(dg, xs, ys, xy, m):
    """The former windowed step on (B, 2, 2) matrices."""
    inv = _inv2(m)
    dx, dy = xs - xy[:, 0:1], ys - xy[:, 1:2]
    e = (-inv[:, 0, 1, None] * dx)[:, None, :] * dy[:, :, None]
    e += (-0.5 * inv[:, 0, 0, None] * dx**2)[:, None, :]
    e += (-0.5 * inv[:, 1, 1, None] * dy**2)[:, :, None]
    wgt = np.exp(np.maximum(e, -0.5 * psf._MAX_WINDOW_Q)) * dg
    col, row = wgt.sum(axis=1), wgt.sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = col.sum(axis=1)
        mx, my = (col * dx).sum(axis=1) / s0, (row * dy).sum(axis=1) / s0
        ex, ey = dx - mx[:, None], dy - my[:, None]
        cxx, cyy = (col * ex * ex).sum(axis=1) / s0, (row * ey * ey).sum(axis=1) / s0
        cxy = ((wgt @ ex[:, :, None])[:, :, 0] * ey).sum(axis=1) / s0
    wc = np.stack([np.stack([cxx, cxy], -1), np.stack([cxy, cyy], -1)], -2)
    new = xy + np.column_stack([mx, my])
    ok = np.isfinite(new).all(axis=1) & (s0 > 0)
    new[~ok], wc[~ok] = xy[~ok], m[~ok]
    return wgt, wc, s0, new


def test_eig_clip_inverse_and_windowed_step_on_element_rows_are_the_former_ones():
    rng = np.random.default_rng(6)
    a = rng.normal(size=(300, 2, 2))
    c = a @ np.swapaxes(a, 1, 2) * rng.uniform(0.01, 30.0, (300, 1, 1))
    c[:30] = np.eye(2) * 2.0  # equal eigenvalues: disc == 0
    c[30:40] = np.nan
    for lo, hi in ((0.05, 100.0), (1.0, 4.0)):
        _same(_eig_clip(c, lo, hi), _eig_clip_former(c, lo, hi))
        _same(psf._mat(psf._eig_clip_sym(psf._sym(c), lo, hi)), _eig_clip_former(c, lo, hi))
    m = _eig_clip(c[40:70], 1.0, 25.0)
    _same(psf._mat(psf._inv_sym(psf._sym(m))), _inv2(m))
    # one step of the windowed moments
    dg = rng.normal(0.0, 5.0, (30, 21, 23)) + 300.0 * np.exp(-0.5 * ((np.arange(23) - 11.0) ** 2)[None, None, :] / 4.0)
    dg[3] = 0.0  # no light: the window stays
    origin = rng.integers(0, 1000, (30, 2))
    xs, ys = origin[:, 0:1] + np.arange(23), origin[:, 1:2] + np.arange(21)
    xy = origin + rng.uniform(9, 12, (30, 2))
    for got, want in zip(_windowed(dg, xs, ys, xy, m), _windowed_former(dg, xs, ys, xy, m)):
        _same(got, want)
    # the cropped step, with one group or two (gathered, or slices when consecutive), is each group's
    # step on its crop
    first = np.argsort(np.arange(30) % 3 != 0, kind="stable")  # the broad windows (below) last
    for mm in (np.broadcast_to(np.eye(2) * 2.0, m.shape).copy(), m, m[first]):
        mm = mm.copy()
        mm[-5:] *= 3.0
        sym = psf._sym(mm)
        wc, s0, new, small = psf._windowed_cropped(dg, xs, ys, xy, sym, psf._inv_sym(sym))
        box = psf._window_boxes(xs, ys, xy, sym)
        area = (box[:, 1] - box[:, 0]) * (box[:, 3] - box[:, 2])
        _same(small, area <= np.sort(area)[(3 * 29) // 4])
        for group in (np.flatnonzero(small), np.flatnonzero(~small)):
            if group.size:
                b = box[group]
                sy, sx = slice(b[:, 0].min(), b[:, 1].max()), slice(b[:, 2].min(), b[:, 3].max())
                _, wc_g, s0_g, new_g = _windowed_former(dg[group, sy, sx], xs[group, sx], ys[group, sy], xy[group],
                                                        mm[group])
                _same(psf._mat(wc[:, group]), wc_g)
                _same(s0[group], s0_g)
                _same(new[group], new_g)
    empty = psf._windowed_cropped(dg[:0], xs[:0], ys[:0], xy[:0], psf._sym(m[:0]), psf._sym(m[:0]))
    assert [a.shape for a in empty] == [(3, 0), (0,), (0, 2), (0,)]


def test_adaptive_moments_do_not_depend_on_the_stars_order():
    """The loop puts the stars of the smaller windows first after its first step: each star's
    moments are its own, in any order."""
    rng = np.random.default_rng(8)
    half, n = 20, 24
    size = 2 * half + 1
    yy, xx = np.mgrid[0:size, 0:size]
    sig = np.r_[rng.uniform(1.0, 2.0, n - 5), 4.0, 5.0, 6.0, 6.5, 7.0]
    d = np.stack([1e4 * np.exp(-0.5 * ((xx - half) ** 2 + (yy - half) ** 2) / s**2) for s in sig])
    d += rng.normal(0, 20.0, d.shape)
    good = rng.uniform(size=d.shape) > 0.01
    origin = rng.integers(0, 3000, (n, 2))
    xy0 = origin + half + rng.uniform(-0.5, 0.5, (n, 2))
    perm = rng.permutation(n)
    got = psf.adaptive_moments(d, good, origin, xy0, np.eye(2) * 3.0)
    shuffled = psf.adaptive_moments(d[perm], good[perm], origin[perm], xy0[perm], np.eye(2) * 3.0)
    for g, s in zip(got, shuffled):
        _same(g[perm], s)


def test_first_of_each_row_is_what_unique_rows_give():
    rng = np.random.default_rng(9)
    for t in range(500):
        n = int(rng.integers(0, 60))
        keys = rng.integers(-3, 4, (n, 2)) if t % 2 else rng.integers(0, 2000, (n, 2))
        if t % 7 == 0 and n:
            keys[0] = np.iinfo(np.int64).min  # (a NaN centroid, cast)
        _, first = np.unique(keys, axis=0, return_index=True)
        _same(psf._first_of_each(keys), np.sort(first))


def test_grid_levels_and_sigmas_of_many_are_those_one_by_one():
    """FullResolutionGrid.levels / sigma_at (every stamp's background and every pixel's noise at once, as
    the stamp cutters use them) against level / sigma_point one by one, on a non-square frame, stamps at
    the borders and non-integer pixel positions."""
    rng = np.random.default_rng(8)
    ctx, _ = _context(rng, (96, 150))
    grid, (h, w) = ctx.grid, ctx.image.shape
    y0, x0 = rng.integers(0, h - 9, 20), rng.integers(0, w - 13, 20)
    rows, cols = y0[:, None] + np.arange(9), x0[:, None] + np.arange(13)
    many = grid.levels(rows, cols)
    for k in range(20):
        _blas_same(many[k], grid.level(y0[k], y0[k] + 9, x0[k], x0[k] + 13))
    xs, ys = rng.uniform(0, w - 1, 50), rng.uniform(0, h - 1, 50)
    xs[:3], ys[:3] = (0.0, w - 1.0, 71.5), (h - 1.0, 0.0, 31.5)
    np.testing.assert_allclose(grid.sigma_at(xs, ys), [grid.sigma_point(x, y) for x, y in zip(xs, ys)], rtol=1e-13)
