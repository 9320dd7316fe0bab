"""Centroids of elongated PSFs (Earth-rotation trails, strong ellipticity): matched-window moments.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).

When the frame's PSF (:mod:`.psf`) is elongated, every candidate is centred
by iterating the windowed centroid ``x <- sum(w d x) / sum(w d)`` with ``w``
an elliptical Gaussian window of the PSF's own second-moment matrix (the
matched window, fixed for all stars) on the background-subtracted stamp.
For a PSF symmetric about its centre (any Gaussian or Moffat, elliptical or
not, convolved with a straight trail segment) the centre is a fixed point, so
the centroid is unbiased; for a trail it is the midpoint of the segment, i.e.
the star at mid-exposure.  Saturated, NaN, dead and artefact pixels get weight
zero (a saturated core is itself symmetric about the star).  Several peaks of
one trail converge to the same centroid and are merged later.

Per candidate the adaptive moments (:func:`.psf.adaptive_moments`) give its
own shape; a candidate much thinner than the PSF (hot pixel, cosmic-ray
track) or much longer or broader (satellite trail, blend, noise) is rejected.
"""

from __future__ import annotations

import numpy as np

from .fitted import CandidateFits
from .psf import MIN_WINDOW_PX2, PsfModel, adaptive_moments
from .segment import Candidates
from .shapes import saturated_core, stamps_at
from .trail import LENGTH_STARS, fit_trails, trail_model_for

__all__ = ["in_saturated_wings", "measure_windowed", "shape_tests_windowed"]

#: The windowed centroid starts the trail fit (and stands in where the fit fails): 1e-3 px will do.
MAX_ITERATIONS = 15
TOL_PX = 1e-3
#: ... on the pixels within this Mahalanobis radius (PSF moments) of the start.
ITERATE_RADIUS = 5.0
#: Stamp half-size in PSF major-axis sigmas (plus 2 px).
STAMP_MAJOR_SIGMAS = 3.5
MAX_STAMP_HALF_PX = 40
#: Flux aperture: Mahalanobis radius in units of the PSF moments.
APERTURE_RADIUS = 3.0
_DEAD_SIGMA = 6.0
#: Trail fit on the pixels within this Mahalanobis radius of the PSF moments; a fit moving the
#: windowed centroid by more than MAX_REFINE_PX is not used.
FIT_RADIUS = 4.0
MAX_REFINE_PX = 2.0
#: Local sky: median of the stamp beyond this Mahalanobis radius of the PSF moments.
LOCAL_SKY_RADIUS = 4.0
MIN_SKY_PIXELS = 20
#: Shape limits relative to the PSF (adaptive-moment axes of the candidate / of the PSF).
THIN_FRACTION = 0.45
LONG_FACTOR = 1.6
BROAD_FACTOR = 2.0
#: Around a saturated star: the same star (Mahalanobis radius of the PSF moments), its wings (major sigmas).
SAME_STAR_RADIUS = 3.0
WING_RADIUS = 8.0
WING_FLUX_FRACTION = 0.02
#: Adaptive-moment iterations for each candidate's shape (started from the PSF's: a rough shape will do).
SHAPE_ITERATIONS = 2
#: Shape tests are applied from this SNR up.
SHAPE_MIN_SNR = 10.0


def _stamps(ctx, cands: Candidates, half: int):
    """(B, S, S) background-subtracted stamps, 0/1 weights, saturated masks, origins, noise.

    All stamps in one gather (:func:`.shapes.stamps_at`), their background in one stacked product
    of the grid's row and column weights and their noise at once (the products
    :meth:`FullResolutionGrid.level` and ``sigma_point`` make per stamp); pixels outside the frame
    are 0, unusable and unsaturated."""
    img, grid = ctx.image, ctx.grid
    h_img, w_img = img.shape
    size = 2 * half + 1
    origin = np.column_stack([cands.x_px - half, cands.y_px - half]).astype(np.int64)
    rows = origin[:, 1:2] + np.arange(size)
    cols = origin[:, 0:1] + np.arange(size)
    inside = ((rows >= 0) & (rows < h_img))[:, :, None] & ((cols >= 0) & (cols < w_img))[:, None, :]
    rows, cols = np.clip(rows, 0, h_img - 1), np.clip(cols, 0, w_img - 1)
    raw = stamps_at(img, origin[:, 0], origin[:, 1], (size, size)).astype(float)
    dd = raw - grid.levels(rows, cols)
    noise = grid.sigma_at(cands.x_px, cands.y_px)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(raw) & (raw < ctx.saturation_adu) & (dd > (-_DEAD_SIGMA * noise)[:, None, None])
        sat = (raw >= ctx.saturation_adu) & inside
    good &= ~stamps_at(ctx.artefact_mask, origin[:, 0], origin[:, 1], (size, size))
    good &= inside
    return np.where(good, dd, 0.0), good, sat, origin, noise


def _iterate(d, good, origin, xy0, inv_w, inv_psf, max_shift):
    """Matched-window centroid iteration on each stamp's pixels within ``ITERATE_RADIUS`` of the
    start (only the stars still moving are recomputed); returns the centroids."""
    pv, px, py, pw = _ellipse_pixels(d, good, origin, xy0, inv_psf, ITERATE_RADIUS)
    xy = xy0.astype(float).copy()
    act = np.arange(len(xy))
    for _ in range(MAX_ITERATIONS):
        dx, dy = px[act] - xy[act, 0:1], py[act] - xy[act, 1:2]
        q = inv_w[0, 0] * dx * dx + 2.0 * inv_w[0, 1] * dx * dy + inv_w[1, 1] * dy * dy
        wd = np.exp(-0.5 * np.minimum(q, 60.0)) * pw[act] * pv[act]
        s0 = wd.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            step = np.column_stack([(wd * dx).sum(axis=1), (wd * dy).sum(axis=1)]) / s0[:, None]
        ok = np.isfinite(step).all(axis=1) & (s0 > 0)
        xy[act[ok]] += step[ok]
        far = np.hypot(*(xy[act] - xy0[act]).T) > max_shift
        act = act[ok & ~far & (np.abs(step).max(axis=1) > TOL_PX)]
        if act.size == 0:
            break
    return xy


def _window(xs, ys, xy, inv_w, good):
    dx = xs - xy[:, 0:1]
    dy = ys - xy[:, 1:2]
    q = inv_w[0, 0] * dx[:, None, :] ** 2 + 2.0 * inv_w[0, 1] * dx[:, None, :] * dy[:, :, None] + inv_w[1, 1] * dy[:, :, None] ** 2
    return np.exp(-0.5 * np.minimum(q, 60.0)) * good, dx, dy


def measure_windowed(ctx, cands: Candidates, sat_peak: np.ndarray, psf: PsfModel) -> CandidateFits:
    """Windowed centroids, aperture fluxes and shapes of all candidates (the round-PSF fields
    ``major``/``minor``/``theta``, ``rp_*`` and ``sat_*`` stay unmeasured)."""
    half = int(min(np.ceil(STAMP_MAJOR_SIGMAS * psf.major_px) + 2, MAX_STAMP_HALF_PX))
    d, good, sat, origin, noise = _stamps(ctx, cands, half)
    sky = _subtract_local_sky(d, good, origin, cands, psf)
    win = np.linalg.eigh(psf.cov_px2)
    cov_w = (win[1] * np.maximum(win[0], MIN_WINDOW_PX2)) @ win[1].T
    inv_w = np.linalg.inv(cov_w)
    xy0, dup = _start_positions(ctx, cands, sat_peak)
    max_shift = 0.5 * psf.trail_px + 3.0 + 2.0 * psf.major_px
    xy = _iterate(d, good, origin, xy0, inv_w, psf.inv_cov, max_shift)
    # a saturated star: the centre of its saturated core (symmetric about the star; the wings
    # of a trail alone do not pin the centre along the trail)
    xy[sat_peak] = xy0[sat_peak]
    wgt, dx, dy = _window(origin[:, 0:1] + np.arange(d.shape[2])[None, :], origin[:, 1:2] + np.arange(d.shape[1])[None, :],
                          xy, inv_w, good)
    s0 = (wgt * d).sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        # linearised fixed-point errors: var = noise^2 sum(w^2 dx^2) / (dF/dx)^2
        px = inv_w[0, 0] * dx[:, None, :] + inv_w[0, 1] * dy[:, :, None]
        py = inv_w[1, 0] * dx[:, None, :] + inv_w[1, 1] * dy[:, :, None]
        jx = (wgt * d * (1.0 - dx[:, None, :] * px)).sum(axis=(1, 2))
        jy = (wgt * d * (1.0 - dy[:, :, None] * py)).sum(axis=(1, 2))
        ex = noise * np.sqrt((wgt**2 * dx[:, None, :] ** 2).sum(axis=(1, 2))) / np.abs(jx)
        ey = noise * np.sqrt((wgt**2 * dy[:, :, None] ** 2).sum(axis=(1, 2))) / np.abs(jy)
    light = np.maximum(d + sky[:, None, None], 0.0) * good  # star + pedestal above the mesh sky: its shot noise
    flux, snr = _aperture(ctx, psf, d, good, dx, dy, noise, light)
    mom_xy, mom_cov, _ = adaptive_moments(d, good, origin, xy, np.broadcast_to(psf.cov_px2, (len(xy), 2, 2)),
                                          n_iter=SHAPE_ITERATIONS)
    ev = np.sqrt(np.clip(np.linalg.eigvalsh(mom_cov), 0.0, None))
    core = (dx[:, None, :] * px + dy[:, :, None] * py) <= 1.0
    n = cands.x_px.size
    out = CandidateFits.blank(n)
    out.x, out.y, out.flux, out.snr, out.ex, out.ey = xy[:, 0], xy[:, 1], flux, snr, ex, ey
    out.sigma = np.sqrt(np.maximum(ev[:, 0] * ev[:, 1] - 1.0 / 12.0, 0.09))
    out.shift, out.max_shift = np.hypot(*(xy - xy0).T), np.full(n, max_shift)
    out.ok = np.isfinite(xy).all(axis=1) & (s0 > 0) & np.isfinite(ex) & np.isfinite(ey) & ~dup
    out.saturated = np.asarray(sat_peak, bool) | (sat & core).any(axis=(1, 2))
    out.masked_core = (core & ~good & ~sat).any(axis=(1, 2))
    out.cand_major, out.cand_minor = ev[:, 1], ev[:, 0]
    _refine_by_trail_fit(out, d, good, origin, noise, psf, xy0)
    return out


def _refine_by_trail_fit(out: CandidateFits, d, good, origin, noise, psf: PsfModel, xy0) -> None:
    """Replace the windowed centroids of unsaturated stars by fits of the frame's trail model
    (:mod:`.trail`, near the Cramer-Rao bound where the window is not) on the pixels within
    ``FIT_RADIUS`` of the PSF moments; a fit that fails or runs off keeps the windowed centroid."""
    xy = np.column_stack([out.x, out.y])
    use = np.flatnonzero(out.ok & ~out.saturated & (out.flux > 0))
    if use.size == 0:
        return
    pix = _ellipse_pixels(d[use], good[use], origin[use], xy[use], psf.inv_cov, FIT_RADIUS)
    ref = np.argsort(-out.snr[use], kind="stable")[:LENGTH_STARS]
    model = trail_model_for(psf, *(a[ref] for a in pix), xy[use][ref])
    fxy, _, var_xy, _ = fit_trails(*pix, xy[use], model)
    with np.errstate(invalid="ignore"):
        fine = np.isfinite(fxy).all(axis=1) & np.all(var_xy > 0, axis=1) & (np.hypot(*(fxy - xy[use]).T) < MAX_REFINE_PX)
    sel = use[fine]
    out.x[sel], out.y[sel] = fxy[fine, 0], fxy[fine, 1]
    out.ex[sel] = noise[sel] * np.sqrt(var_xy[fine, 0])
    out.ey[sel] = noise[sel] * np.sqrt(var_xy[fine, 1])
    out.shift[sel] = np.hypot(out.x[sel] - xy0[sel, 0], out.y[sel] - xy0[sel, 1])


def _ellipse_pixels(d, good, origin, xy, inv, radius):
    """Each stamp's usable pixels within Mahalanobis ``radius`` of xy, as padded flat lists:
    (values, x, y, weights), each (B, N)."""
    b, h, w = d.shape
    xs = (origin[:, 0:1] + np.arange(w)[None, :]).astype(float)
    ys = (origin[:, 1:2] + np.arange(h)[None, :]).astype(float)
    dx, dy = xs - xy[:, 0:1], ys - xy[:, 1:2]
    q = inv[0, 0] * dx[:, None, :] ** 2 + 2.0 * inv[0, 1] * dx[:, None, :] * dy[:, :, None] + inv[1, 1] * dy[:, :, None] ** 2
    inside = good & (q <= radius**2)
    n = max(int(inside.sum(axis=(1, 2)).max()), 1)
    # stable sort puts each stamp's inside pixels first
    order = np.argsort(~inside.reshape(b, -1), axis=1, kind="stable")[:, :n]
    take = lambda a: np.take_along_axis(a.reshape(b, -1), order, axis=1)  # noqa: E731
    gx = np.broadcast_to(xs[:, None, :], (b, h, w))
    gy = np.broadcast_to(ys[:, :, None], (b, h, w))
    return take(d), take(gx), take(gy), take(inside).astype(float)


def _subtract_local_sky(d, good, origin, cands, psf: PsfModel) -> None:
    """Subtract (in place) the median of each stamp outside the PSF's ``LOCAL_SKY_RADIUS``:
    light the mesh background does not follow (a bright star's halo)."""
    b, h, w = d.shape
    dx = np.arange(w)[None, :] - (cands.x_px - origin[:, 0])[:, None]
    dy = np.arange(h)[None, :] - (cands.y_px - origin[:, 1])[:, None]
    inv = psf.inv_cov
    q = inv[0, 0] * dx[:, None, :] ** 2 + 2.0 * inv[0, 1] * dx[:, None, :] * dy[:, :, None] + inv[1, 1] * dy[:, :, None] ** 2
    ring = good & (q > LOCAL_SKY_RADIUS**2)
    vals = np.sort(np.where(ring, d, np.inf).reshape(b, -1), axis=1)  # ring pixels first
    n = ring.reshape(b, -1).sum(axis=1)
    sky = vals[np.arange(b), np.maximum(n // 2, 0)]
    sky = np.where((n >= MIN_SKY_PIXELS) & np.isfinite(sky), sky, 0.0)
    d -= sky[:, None, None] * good
    return sky


def _start_positions(ctx, cands: Candidates, sat_peak: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start centres (the saturated core's centre for saturated peaks) and a mask of
    candidates on the same saturated core as an earlier one (duplicates)."""
    xy0 = np.column_stack([cands.x_px, cands.y_px]).astype(float)
    dup = np.zeros(len(xy0), dtype=bool)
    seen: set[tuple[int, int]] = set()
    for i in np.flatnonzero(sat_peak):
        xs, ys = saturated_core(ctx.image, int(cands.x_px[i]), int(cands.y_px[i]), ctx.saturation_adu)
        if xs.size == 0:
            continue
        key = (int(ys.min()), int(xs[ys == ys.min()].min()))
        dup[i] = key in seen
        seen.add(key)
        xy0[i] = (xs.mean(), ys.mean())
    return xy0, dup


def _aperture(ctx, psf: PsfModel, d, good, dx, dy, noise, light):
    """Sum in the elliptical aperture of the PSF moments (Mahalanobis radius APERTURE_RADIUS) and its SNR.

    The SNR counts the sky noise and the shot noise of ``light`` (at the given
    gain, else at the effective gain of the sky, an upper bound: so the noise
    of a bright star's wings is not mistaken for faint stars).
    """
    psf_inv = psf.inv_cov
    q = psf_inv[0, 0] * dx[:, None, :] ** 2 + 2.0 * psf_inv[0, 1] * dx[:, None, :] * dy[:, :, None] + psf_inv[1, 1] * dy[:, :, None] ** 2
    ap = q <= APERTURE_RADIUS**2
    flux = (d * ap * good).sum(axis=(1, 2))
    npix = (ap * good).sum(axis=(1, 2))
    gain = ctx.gain_e_per_adu if ctx.gain_e_per_adu is not None else ctx.gain_eff
    var = noise**2 * npix + (light * ap).sum(axis=(1, 2)) / gain
    with np.errstate(invalid="ignore", divide="ignore"):
        return flux, flux / np.sqrt(var)


def in_saturated_wings(out: CandidateFits, psf: PsfModel) -> np.ndarray:
    """Candidates that are part of a saturated star: within ``SAME_STAR_RADIUS`` (Mahalanobis, PSF
    moments) of a saturated one, or within ``WING_RADIUS`` PSF major-axis sigmas and fainter than
    ``WING_FLUX_FRACTION`` of it (noise and structure of its wings and halo)."""
    bright = np.flatnonzero(out.saturated & out.ok)
    drop = np.zeros(out.x.size, dtype=bool)
    inv = psf.inv_cov
    for i in bright[np.argsort(-out.flux[bright])]:
        if drop[i]:
            continue
        dx, dy = out.x - out.x[i], out.y - out.y[i]
        q = inv[0, 0] * dx * dx + 2.0 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy
        with np.errstate(invalid="ignore"):
            wing = np.hypot(dx, dy) < WING_RADIUS * psf.major_px
            hit = (q < SAME_STAR_RADIUS**2) | (wing & (out.flux < WING_FLUX_FRACTION * out.flux[i]))
        hit[i] = False
        drop |= hit
    return drop


def shape_tests_windowed(out: CandidateFits, psf: PsfModel) -> tuple[np.ndarray, np.ndarray]:
    """(sharp, streak) masks: thinner than the PSF (a hot pixel, a track: at any SNR, its minor axis
    is ~0); longer or broader than it (from SNR >= SHAPE_MIN_SNR, where moments are reliable)."""
    sig = (out.snr >= SHAPE_MIN_SNR) & ~out.saturated
    with np.errstate(invalid="ignore"):
        sharp = ~out.saturated & (out.cand_minor < THIN_FRACTION * psf.minor_px)
        streak = sig & ~sharp & ((out.cand_major > LONG_FACTOR * psf.major_px) | (out.cand_minor > BROAD_FACTOR * psf.minor_px))
    return sharp, streak
