"""Measure candidates: group neighbours, cut stamps, fit PSFs, clip outliers.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).

Candidates of one region, or closer than twice the stamp half-size, form a
group fitted jointly on one stamp (so that a neighbour's light does not pull
the centroid).  Stamps of groups with the same number of stars and similar
size are fitted in one numpy batch (:func:`dzc.detection.centroid.fit_gaussians`).
Pixels get weight 0 when NaN, saturated, far below the background (dead
pixels/columns) or marked as artefacts (hot pixels, cosmic rays).  After the
fit, sharp pixels far above the model (a cosmic ray on a star's wing:
residual > 6 expected noise, > half the model there and more than half of it
above the residual of its left/right or up/down neighbour pair, so a
companion star is not clipped) are
masked and the stamp is refitted once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .background import FullResolutionGrid
from .centroid import NPAR_STAR, fit_gaussians
from .fitted import CandidateFits, SplitPairs
from .neighbours import pairs_within
from .segment import Candidates, connected_labels
from .shapes import saturated_core, saturated_core_shape, stamps_at, windowed_moments
from .special import erf
from .stats import median, nanmedian

__all__ = ["DEFAULT_SIGMA_PX", "FitContext", "measure_candidates", "psf_sigma_from_fits", "split_blends"]

DEFAULT_SIGMA_PX = 1.7
_CLIP_SIGMA = 6.0
_CLIP_MODEL_FRACTION = 0.5
_CLIP_SHARPNESS = 0.5
_DEAD_SIGMA = 6.0
#: A fitted star with a centroid error above this (px) is not usable (degenerate fit).
_MAX_ERR_PX = 2.0
#: A fit may move this far from its start (the peak pixel), px or PSF sigmas, whichever is more
#: (the peak pixel of a faint wide star wanders by a few px).
_MAX_SHIFT_PX = 3.0
_MAX_SHIFT_SIGMAS = 1.5
#: Bad pixels within this many fitted sigmas of a centre mark its core as masked (EDGE flag).
_CORE_RADIUS_SIGMAS = 2.0
#: The shape moments use a window of the fitted sigma, at least this (px).
_MIN_WINDOW_SIGMA_PX = 1.0
#: Cap of the exponent of a saturated core's Gaussian height correction (exp(30) ~ 1e13).
_MAX_CORE_EXPONENT = 30.0
#: Stamp half-size: this many sigmas, at least _MIN_HALF_PX; the pair fits add _SPLIT_HALF_EXTRA_PX.
_HALF_SIGMAS = 4.0
_MIN_HALF_PX = 6
_SPLIT_HALF_EXTRA_PX = 2
#: A residual peak this significant starts the pair fit's companion there; its starting flux is
#: the peak's relative height, clipped to this range.
_COMPANION_START_Z = 5.0
_COMPANION_FRAC_RANGE = (0.05, 1.0)
#: The frame's PSF sigma from the fits: good unsaturated stars above this SNR with a sigma in this range.
_PSF_FIT_MIN_SNR = 20.0
_PSF_FIT_SIGMA_RANGE_PX = (0.8, 11.0)
#: Noise of a [1,2,1] x [1,2,1] / 16 smoothed pixel, in units of the pixel noise (sqrt(36) / 16).
_SMOOTH_NOISE_GAIN = 0.375
#: Residual peaks are searched this far from the star at least (px), where the smoothing kernel
#: covers this fraction of usable pixels at least.
_RESIDUAL_PEAK_MIN_R_PX = 2.0
_RESIDUAL_PEAK_MIN_COVER = 0.99


@dataclass(frozen=True)
class FitContext:
    """What the stamp fits need from the frame.

    Attributes
    ----------
    image : float32 (H, W) frame (NaN = bad pixel).
    grid : per-pixel background / noise.
    artefact_mask : bool (H, W), True for pixels of rejected hot pixels / cosmic rays.
    saturation_adu : saturation level.
    gain_e_per_adu : user gain (for the flux errors) or None.
    gain_eff : gain used for the expected-noise model of the outlier clipping.
    """

    image: np.ndarray
    grid: FullResolutionGrid
    artefact_mask: np.ndarray
    saturation_adu: float
    gain_e_per_adu: float | None
    gain_eff: float


def _peak_fraction(sigma_px: float) -> float:
    """Fraction of a centred pixel-integrated Gaussian in its central pixel."""
    return float(erf(0.5 / (np.sqrt(2.0) * sigma_px)) ** 2)


def _groups(cands: Candidates, radius_px: float) -> np.ndarray:
    """Group label per candidate: same region, or within ``radius_px`` of each other."""
    n = cands.x_px.size
    if n < 2:
        return np.zeros(n, dtype=np.int64)
    order = np.argsort(cands.region, kind="stable")
    same = cands.region[order][1:] == cands.region[order][:-1]
    rows = [np.arange(n), order[1:][same]]
    cols = [np.arange(n), order[:-1][same]]
    pairs = pairs_within(np.column_stack([cands.x_px, cands.y_px]), radius_px)
    if pairs.size:
        rows.append(pairs[:, 0])
        cols.append(pairs[:, 1])
    return connected_labels(n, np.concatenate(rows), np.concatenate(cols))[1]


def psf_sigma_from_fits(res: CandidateFits, min_count: int = 1) -> float | None:
    """Median fitted sigma of good unsaturated stars (SNR > 20, sigma in 0.8..11 px: ``_PSF_FIT_*``).

    None when fewer than ``min_count`` such stars.
    """
    lo, hi = _PSF_FIT_SIGMA_RANGE_PX
    good = res.ok & ~res.saturated & (res.snr > _PSF_FIT_MIN_SNR) & (res.sigma > lo) & (res.sigma < hi)
    if good.sum() < max(min_count, 1):
        return None
    return float(median(res.sigma[good]))


def measure_candidates(
    ctx: FitContext,
    cands: Candidates,
    sat_peak: np.ndarray,
    sigma0_px: float,
    *,
    half_px: int | None = None,
    clip: bool = True,
    shapes: bool = True,
    grouping: bool = True,
) -> CandidateFits:
    """Fit every candidate; returns its :class:`CandidateFits` (``cand_major``/``cand_minor`` unset)."""
    img = ctx.image
    h_img, w_img = img.shape
    n = cands.x_px.size
    half = int(half_px if half_px is not None else max(_MIN_HALF_PX, int(np.ceil(_HALF_SIGMAS * sigma0_px))))
    core_r = np.zeros(n)
    core_xy = np.zeros((n, 2))
    for i in np.flatnonzero(sat_peak):
        xs_c, ys_c = saturated_core(img, int(cands.x_px[i]), int(cands.y_px[i]), ctx.saturation_adu)
        core_r[i] = np.sqrt(xs_c.size / np.pi)
        core_xy[i] = (xs_c.mean(), ys_c.mean()) if xs_c.size else (cands.x_px[i], cands.y_px[i])
    half_i = half + np.ceil(core_r).astype(int)
    group = _groups(cands, radius_px=2.0 * half) if grouping else np.arange(n)

    res = CandidateFits.blank(n)
    res.saturated[:] = np.asarray(sat_peak, dtype=bool)
    res.max_shift = max(_MAX_SHIFT_PX, _MAX_SHIFT_SIGMAS * sigma0_px) + core_r

    batches = _batches(cands, group, half_i, (h_img, w_img))

    seeds = _Seeds(cands, np.asarray(sat_peak), core_r, core_xy, sigma0_px, _peak_fraction(sigma0_px))
    for shape, stamps in batches.items():
        _measure_batch(ctx, seeds, shape, stamps, res, clip, shapes)
    if grouping:
        # a joint fit that failed (e.g. two peaks of one star): fit its members one by one
        multi = np.bincount(group)[group] > 1
        failed = np.flatnonzero(multi & ~res.ok)
        if failed.size:
            sub = Candidates(cands.x_px[failed], cands.y_px[failed], cands.height_adu[failed], np.arange(failed.size), failed.size, 0)
            again = measure_candidates(
                ctx, sub, np.asarray(sat_peak)[failed], sigma0_px, half_px=half_px, clip=clip, shapes=shapes, grouping=False
            )
            res.set_rows(failed, again)
    return res


def _batches(cands: Candidates, group: np.ndarray, half_i: np.ndarray, shape: tuple[int, int]) -> dict:
    """The groups' stamps, by batch shape: ``{(K stars, H, W): [(members, x0, x1, y0, y1), ...]}``
    with H and W rounded up to multiples of 8; a group's stamp holds each member's ``half_i``
    box, cut at the frame's border.  Groups in the order of their labels, members in candidate
    order."""
    h_img, w_img = shape
    if group.size == 0:
        return {}
    order = np.argsort(group, kind="stable")
    starts = np.r_[0, np.flatnonzero(np.diff(group[order])) + 1]
    hm = half_i[order]
    xo, yo = cands.x_px[order], cands.y_px[order]
    # each group's extent at once (the former per-group min / max)
    x0 = np.maximum(np.minimum.reduceat(xo - hm, starts), 0)
    x1 = np.minimum(np.maximum.reduceat(xo + hm, starts) + 1, w_img)
    y0 = np.maximum(np.minimum.reduceat(yo - hm, starts), 0)
    y1 = np.minimum(np.maximum.reduceat(yo + hm, starts) + 1, h_img)
    sizes = np.diff(np.r_[starts, order.size])
    batches: dict[tuple[int, int, int], list] = {}
    for members, n, bx0, bx1, by0, by1 in zip(np.split(order, starts[1:]), sizes.tolist(), x0.tolist(), x1.tolist(),
                                              y0.tolist(), y1.tolist()):
        key = (n, -(-(by1 - by0) // 8) * 8, -(-(bx1 - bx0) // 8) * 8)
        batches.setdefault(key, []).append((members, bx0, bx1, by0, by1))
    return batches


@dataclass(frozen=True)
class _Seeds:
    """What every batch of one :func:`measure_candidates` call starts from.

    Attributes
    ----------
    cands : the candidates.
    sat_peak : bool (N,), the candidate's peak pixel is saturated.
    core_r : (N,) radius (px) of a saturated core (0 if none).
    core_xy : (N, 2) centre of the saturated core.
    sigma0_px : starting PSF sigma.
    peak_fraction : fraction of a star's flux in its central pixel at ``sigma0_px``.
    """

    cands: Candidates
    sat_peak: np.ndarray
    core_r: np.ndarray
    core_xy: np.ndarray
    sigma0_px: float
    peak_fraction: float


@dataclass
class _Batch:
    """Stamps of one batch (B stamps of H x W with K stars each); ``data``/``weight`` are
    changed in place by the outlier clipping."""

    data: np.ndarray  # (B, H, W) background-subtracted, 0 at weight-0 pixels
    weight: np.ndarray  # (B, H, W) 0/1
    raw: np.ndarray  # (B, H, W) frame values (NaN outside the frame)
    badpix: np.ndarray  # (B, H, W) masked and not saturated
    origin: np.ndarray  # (B, 2) absolute (x, y) of stamp pixel [0, 0]
    init_f: np.ndarray  # (B, K)
    init_xy: np.ndarray  # (B, K, 2)
    noise: np.ndarray  # (B,) pixel noise
    bkg_med: np.ndarray  # (B,) median background (of the stamps holding a saturated peak; 0 elsewhere)
    mem: np.ndarray  # (B, K) candidate index of each star


def _measure_batch(ctx, seeds: _Seeds, shape: tuple[int, int, int], stamps, res, clip, shapes):
    """Fit one batch of same-shape stamps (``shape`` = (K stars, H, W)); write into ``res``."""
    k, hh, ww = shape
    batch = _cut_stamps(ctx, seeds, shape, stamps)
    fit = fit_gaussians(batch.data, batch.weight, batch.origin, batch.init_f, batch.init_xy,
                        np.full(len(stamps), seeds.sigma0_px))
    if clip:
        fit = _clip_and_refit(ctx, batch, fit)
    xs = batch.origin[:, 0:1].astype(float) + np.arange(ww)[None, :]
    ys = batch.origin[:, 1:2].astype(float) + np.arange(hh)[None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        for j in range(k):
            _store_star(ctx, batch, fit, j, xs, ys, res, shapes)
        if shapes and k == 1:
            _residual_peaks(fit, batch.weight, batch.noise, xs, ys, ctx.gain_eff, batch.mem[:, 0], res)
    if shapes:
        _store_saturated_cores(ctx, seeds, batch, res)


def _cut_stamps(ctx: FitContext, seeds: _Seeds, shape: tuple[int, int, int], stamps) -> _Batch:
    """Stamps, weights and starting values of one batch (zero-padded to the batch shape).

    The pixels of all stamps are gathered at once (rows and columns beyond a stamp's own size are
    padding: NaN raw values, weight 0), so the values are those of a stamp cut by itself.
    """
    k, hh, ww = shape
    img, sat_level = ctx.image, ctx.saturation_adu
    nb = len(stamps)
    box = np.array([s[1:] for s in stamps], dtype=np.int64).reshape(nb, 4)  # x0, x1, y0, y1
    x0, x1, y0, y1 = box.T
    rows, cols = y0[:, None] + np.arange(hh), x0[:, None] + np.arange(ww)
    inside = (rows < y1[:, None])[:, :, None] & (cols < x1[:, None])[:, None, :]
    rows, cols = np.minimum(rows, img.shape[0] - 1), np.minimum(cols, img.shape[1] - 1)
    raw = stamps_at(img, x0, y0, (hh, ww)).astype(float)
    raw[~inside] = np.nan
    # each stamp's background from the grid's row and column weights, in one stacked product (the
    # products FullResolutionGrid.level makes per stamp; the padding rows and columns are ignored)
    bk = ctx.grid.levels(rows, cols)
    sig_pix = ctx.grid.sigma_at(0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1))
    d = raw - bk
    with np.errstate(invalid="ignore"):
        good = np.isfinite(raw) & (raw < sat_level) & (d > (-_DEAD_SIGMA * sig_pix)[:, None, None])
    good &= ~stamps_at(ctx.artefact_mask, x0, y0, (hh, ww))  # (outside a stamp raw is NaN: good is False)
    mem = np.array([s[0] for s in stamps], dtype=np.int64).reshape(nb, k)
    bt = _Batch(
        data=np.where(good, d, 0.0), weight=good.astype(float), raw=raw, badpix=~good & ~(raw >= sat_level) & inside,
        origin=box[:, [0, 2]].copy(), init_f=np.zeros((nb, k)), init_xy=np.zeros((nb, k, 2)), noise=sig_pix,
        bkg_med=np.zeros(nb), mem=mem,
    )
    for b in np.flatnonzero(seeds.sat_peak[mem].any(axis=1)):  # read only for saturated cores (_store_saturated_cores)
        bt.bkg_med[b] = float(median(bk[b, : y1[b] - y0[b], : x1[b] - x0[b]]))
    _initial_guesses(ctx, seeds, bt, (box, bk, d, good))
    return bt


def _initial_guesses(ctx, seeds: _Seeds, bt: _Batch, cut) -> None:
    """:func:`_initial_guess` of every star of the batch into ``bt.init_xy`` / ``bt.init_f``; ``cut``
    is (the (B, 4) stamp boxes x0, x1, y0, y1, and the padded backgrounds, background-subtracted
    stamps and usable-pixel masks: stamp ``b``'s own pixels are ``[b, : y1 - y0, : x1 - x0]``).

    An unsaturated star whose 3x3 box lies inside its stamp (nearly all) is done for all at once: the
    (n, 3, 3) sums over the last two axes add the 9 values in the order one box's ``sum()`` does."""
    stamp_box, bk, d, good = cut
    cands = seeds.cands
    nb, k = bt.mem.shape
    cx = cands.x_px[bt.mem] - bt.origin[:, 0:1]  # (B, K) in stamp pixels
    cy = cands.y_px[bt.mem] - bt.origin[:, 1:2]
    hs, ws = (stamp_box[:, 3] - stamp_box[:, 2])[:, None], (stamp_box[:, 1] - stamp_box[:, 0])[:, None]  # own sizes
    fast = ~seeds.sat_peak[bt.mem] & (cx >= 1) & (cy >= 1) & (cx + 2 <= ws) & (cy + 2 <= hs)
    bb, jj = np.nonzero(fast)
    if bb.size:
        off = np.arange(-1, 2)
        yy = (cy[bb, jj][:, None] + off)[:, :, None]
        xx = (cx[bb, jj][:, None] + off)[:, None, :]
        sel = bb[:, None, None]
        box = np.where(good[sel, yy, xx], np.clip(d[sel, yy, xx], 0.0, None), 0.0)
        tot = box.sum(axis=(1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            gx = (box * xx).sum(axis=(1, 2)) / tot + bt.origin[bb, 0]
            gy = (box * yy).sum(axis=(1, 2)) / tot + bt.origin[bb, 1]
        lit = tot > 0
        i = bt.mem[bb, jj]
        bt.init_xy[bb, jj, 0] = np.where(lit, gx, cands.x_px[i])
        bt.init_xy[bb, jj, 1] = np.where(lit, gy, cands.y_px[i])
        bt.init_f[bb, jj] = np.maximum(cands.height_adu[i].astype(float), bt.noise[bb]) / seeds.peak_fraction
    for b, j in zip(*np.nonzero(~fast)):
        h, w = int(hs[b, 0]), int(ws[b, 0])
        bt.init_xy[b, j], bt.init_f[b, j] = _initial_guess(ctx, seeds, bt.mem[b, j], bt.origin[b], bk[b, :h, :w],
                                                           d[b, :h, :w], good[b, :h, :w], bt.noise[b])


def _initial_guess(ctx, seeds: _Seeds, i, origin, bk, d, good, sig_pix):
    """Starting (x, y) and flux of candidate ``i`` on a stamp at ``origin``: a saturated core's
    centre and the flux that saturates it, else the 3x3 light barycentre and the peak's flux."""
    cands, x0, y0 = seeds.cands, origin[0], origin[1]
    cx, cy = int(cands.x_px[i] - x0), int(cands.y_px[i] - y0)
    if seeds.sat_peak[i]:
        peak = (ctx.saturation_adu - bk[cy, cx]) * np.exp(
            min(seeds.core_r[i] ** 2 / (2.0 * seeds.sigma0_px**2), _MAX_CORE_EXPONENT))
        return seeds.core_xy[i], peak / seeds.peak_fraction
    ys0, xs0 = max(cy - 1, 0), max(cx - 1, 0)
    box = np.where(good[ys0 : cy + 2, xs0 : cx + 2], np.clip(d[ys0 : cy + 2, xs0 : cx + 2], 0.0, None), 0.0)
    tot = box.sum()
    if tot > 0:
        xx = np.arange(xs0, xs0 + box.shape[1])[None, :]  # the columns of np.mgrid, broadcast
        yy = np.arange(ys0, ys0 + box.shape[0])[:, None]
        xy = ((box * xx).sum() / tot + x0, (box * yy).sum() / tot + y0)
    else:
        xy = (cands.x_px[i], cands.y_px[i])
    return xy, max(float(cands.height_adu[i]), sig_pix) / seeds.peak_fraction


def _clip_and_refit(ctx: FitContext, bt: _Batch, fit):
    """Mask pixels far above the model (cosmic ray / hot pixel on a star) and refit those stamps once."""
    comps = fit.model.sum(axis=1)
    var = bt.noise[:, None, None] ** 2 + np.maximum(comps, 0.0) / ctx.gain_eff
    r = fit.residual
    rp = _pad1(r)
    orth = np.minimum(0.5 * (rp[:, :-2, 1:-1] + rp[:, 2:, 1:-1]), 0.5 * (rp[:, 1:-1, :-2] + rp[:, 1:-1, 2:]))
    diag = np.minimum(0.5 * (rp[:, :-2, :-2] + rp[:, 2:, 2:]), 0.5 * (rp[:, :-2, 2:] + rp[:, 2:, :-2]))
    outlier = (r > _CLIP_SIGMA * np.sqrt(var)) & (r > _CLIP_MODEL_FRACTION * comps) & (bt.weight > 0)
    # sharp (hit, hot pixel, track), not a companion star
    outlier &= (orth < (1.0 - _CLIP_SHARPNESS) * r) | (diag < (1.0 - _CLIP_SHARPNESS) ** 2 * r)
    redo = np.flatnonzero(outlier.any(axis=(1, 2)))
    if redo.size == 0:
        return fit
    bt.weight[outlier] = 0.0
    bt.data[outlier] = 0.0
    refit = fit_gaussians(
        bt.data[redo],
        bt.weight[redo],
        bt.origin[redo],
        fit.flux[redo],
        np.stack([fit.x_px[redo], fit.y_px[redo]], axis=-1),
        fit.sigma_px[redo],
    )
    return _merge_fit(fit, refit, redo)


def _store_star(ctx: FitContext, bt: _Batch, fit, j: int, xs, ys, res, shapes: bool) -> None:
    """Write star ``j`` of every stamp of the batch into ``res``."""
    ids = bt.mem[:, j]
    noise = bt.noise
    f = fit.flux[:, j]
    var_f = noise**2 / fit.sum_p2[:, j]
    if ctx.gain_e_per_adu is not None:
        var_f = var_f + np.maximum(f, 0.0) / ctx.gain_e_per_adu
    res.flux[ids] = f
    res.snr[ids] = f / np.sqrt(var_f)
    res.x[ids] = fit.x_px[:, j]
    res.y[ids] = fit.y_px[:, j]
    res.sigma[ids] = fit.sigma_px[:, j]
    res.ex[ids] = noise * np.sqrt(fit.var_unit[:, NPAR_STAR * j + 1])
    res.ey[ids] = noise * np.sqrt(fit.var_unit[:, NPAR_STAR * j + 2])
    with np.errstate(invalid="ignore"):
        res.ok[ids] = fit.ok[:, j] & (res.ex[ids] < _MAX_ERR_PX) & (res.ey[ids] < _MAX_ERR_PX)
    res.shift[ids] = np.hypot(fit.x_px[:, j] - bt.init_xy[:, j, 0], fit.y_px[:, j] - bt.init_xy[:, j, 1])
    r2 = (xs[:, None, :] - fit.x_px[:, j, None, None]) ** 2 + (ys[:, :, None] - fit.y_px[:, j, None, None]) ** 2
    core = r2 <= (_CORE_RADIUS_SIGMAS * fit.sigma_px[:, j, None, None]) ** 2
    res.masked_core[ids] = (core & bt.badpix).any(axis=(1, 2))
    if shapes:
        own = fit.model[:, j] + fit.residual
        major, minor, _, theta = windowed_moments(
            own, bt.weight, xs, ys, fit.x_px[:, j], fit.y_px[:, j], np.maximum(fit.sigma_px[:, j], _MIN_WINDOW_SIGMA_PX)
        )
        res.major[ids] = major
        res.minor[ids] = minor
        res.theta[ids] = theta


def _store_saturated_cores(ctx: FitContext, seeds: _Seeds, bt: _Batch, res) -> None:
    """Shape of each saturated candidate's saturated core (sat_npix, sat_ring, sat_elong)."""
    cands = seeds.cands
    for b, j in zip(*np.nonzero(seeds.sat_peak[bt.mem])):
        i = bt.mem[b, j]
        cy, cx = int(cands.y_px[i] - bt.origin[b, 1]), int(cands.x_px[i] - bt.origin[b, 0])
        n_sat, ring, elong = saturated_core_shape(bt.raw[b], (cy, cx), ctx.saturation_adu, bt.bkg_med[b])
        res.sat_npix[i], res.sat_ring[i], res.sat_elong[i] = n_sat, ring, elong


def _pad1(a: np.ndarray) -> np.ndarray:
    """(B, H, W) stamps with a border of one zero pixel (``np.pad``'s result, without its overhead)."""
    p = np.zeros((a.shape[0], a.shape[1] + 2, a.shape[2] + 2), dtype=a.dtype)
    p[:, 1:-1, 1:-1] = a
    return p


def _smooth_batch(a: np.ndarray) -> np.ndarray:
    """[1,2,1] x [1,2,1] / 16 smoothing of (B, H, W) stamps (zero outside)."""
    p = _pad1(a)
    v = p[:, :-2] + 2.0 * p[:, 1:-1] + p[:, 2:]
    return (v[:, :, :-2] + 2.0 * v[:, :, 1:-1] + v[:, :, 2:]) / 16.0


def _residual_peaks(fit, weight, noise, xs, ys, gain_eff, ids, res) -> None:
    """Strongest positive peak of the smoothed fit residual >= 2 px from the star.

    Stores its position (rp_x, rp_y), significance (rp_z, in expected-noise
    units of the smoothed residual) and height relative to the star's smoothed
    peak (rp_frac): a companion the segmentation did not resolve.
    """
    model = fit.model[:, 0]
    rs = _smooth_batch(fit.residual)
    ws = _smooth_batch(weight)
    var = noise[:, None, None] ** 2 + np.maximum(model, 0.0) / gain_eff
    sig_s = _SMOOTH_NOISE_GAIN * np.sqrt(var)
    r2 = (xs[:, None, :] - fit.x_px[:, 0, None, None]) ** 2 + (ys[:, :, None] - fit.y_px[:, 0, None, None]) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where((r2 >= _RESIDUAL_PEAK_MIN_R_PX**2) & (ws > _RESIDUAL_PEAK_MIN_COVER) & (weight > 0), rs / sig_s, -np.inf)
    flat = z.reshape(z.shape[0], -1)
    best = np.argmax(flat, axis=1)
    b = np.arange(z.shape[0])
    iy, ix = np.unravel_index(best, z.shape[1:])
    peak_model = _smooth_batch(model).reshape(z.shape[0], -1).max(axis=1)
    res.rp_z[ids] = flat[b, best]
    res.rp_frac[ids] = rs[b, iy, ix] / np.maximum(peak_model, 1e-12)
    res.rp_x[ids] = xs[b, ix]
    res.rp_y[ids] = ys[b, iy]


def _merge_fit(fit, refit, redo):
    """Copy the refitted stamps ``redo`` into ``fit`` (returns a new PsfFit)."""
    from dataclasses import replace

    fields = {}
    for name in ("flux", "x_px", "y_px", "sigma_px", "background", "var_unit", "sum_p2", "model", "residual", "ok"):
        arr = getattr(fit, name).copy()
        arr[redo] = getattr(refit, name)
        fields[name] = arr
    return replace(fit, **fields)


def _stamp(ctx: FitContext, x0: int, x1: int, y0: int, y1: int):
    """Background-subtracted stamp, 0/1 weights and pixel noise of ``image[y0:y1, x0:x1]``."""
    raw = ctx.image[y0:y1, x0:x1].astype(float)
    d = raw - ctx.grid.level(y0, y1, x0, x1)
    sig_pix = ctx.grid.sigma_point(0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1))
    with np.errstate(invalid="ignore"):
        good = np.isfinite(raw) & (raw < ctx.saturation_adu) & (d > -_DEAD_SIGMA * sig_pix)
    good &= ~ctx.artefact_mask[y0:y1, x0:x1]
    return np.where(good, d, 0.0), good.astype(float), sig_pix


def split_blends(
    ctx: FitContext,
    res: CandidateFits,
    candidates: np.ndarray,
    sigma_psf_px: float | None,
    min_snr: float,
    *,
    min_delta_chi2: float = 25.0,
    min_separation_px: float = 1.5,
) -> SplitPairs:
    """Model-based deblending of unresolved pairs.

    A single fit with a significant residual peak (a companion), or broader
    than the PSF and elongated, is refitted on the same stamp as two stars
    (starting at the residual peak, or on either side along the major axis).  The pair is kept when it lowers the noise-normalised chi^2
    by more than ``min_delta_chi2``, the two are ``min_separation_px`` apart and
    both have SNR >= ``min_snr``.

    Returns
    -------
    SplitPairs
    """
    keys = ("index", "x", "y", "flux", "snr", "ex", "ey", "sigma")
    if candidates.size == 0:
        return SplitPairs(**{key: np.asarray([]) for key in keys})
    half = max(_MIN_HALF_PX, int(np.ceil(_HALF_SIGMAS * nanmedian(res.sigma[candidates])))) + _SPLIT_HALF_EXTRA_PX
    data, weight, origin, noise = _split_stamps(ctx, res, candidates, half)
    xy1 = np.stack([res.x[candidates], res.y[candidates]], axis=-1)[:, None, :]
    f1 = res.flux[candidates][:, None]
    fit1 = fit_gaussians(data, weight, origin, f1, xy1, res.sigma[candidates])
    s_psf = fit1.sigma_px[:, 0] if sigma_psf_px is None else np.full(candidates.size, sigma_psf_px)
    init_xy, init_f = _pair_start(res, candidates, xy1, fit1, s_psf)
    fit2 = fit_gaussians(data, weight, origin, init_f, init_xy, np.repeat(s_psf[:, None], 2, axis=1))
    m1 = fit1.model.sum(axis=1)
    var = noise[:, None, None] ** 2 + np.maximum(m1, 0.0) / ctx.gain_eff
    chi1 = (fit1.residual**2 / var).sum(axis=(1, 2))
    chi2 = (fit2.residual**2 / var).sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        snr2 = fit2.flux / (noise[:, None] / np.sqrt(fit2.sum_p2))
        if ctx.gain_e_per_adu is not None:
            snr2 = fit2.flux / np.sqrt(noise[:, None] ** 2 / fit2.sum_p2 + np.maximum(fit2.flux, 0) / ctx.gain_e_per_adu)
    sep = np.hypot(fit2.x_px[:, 0] - fit2.x_px[:, 1], fit2.y_px[:, 0] - fit2.y_px[:, 1])
    accept = fit1.ok[:, 0] & fit2.ok.all(axis=1) & (chi1 - chi2 > min_delta_chi2) & (sep >= min_separation_px)
    accept &= np.all(snr2 >= min_snr, axis=1) & np.all(fit2.flux > 0, axis=1)
    pairs: dict[str, list] = {key: [] for key in keys}
    for b in np.flatnonzero(accept):
        pairs["index"].append(candidates[b])
        for j in range(2):
            pairs["x"].append(fit2.x_px[b, j])
            pairs["y"].append(fit2.y_px[b, j])
            pairs["flux"].append(fit2.flux[b, j])
            pairs["snr"].append(snr2[b, j])
            pairs["ex"].append(noise[b] * np.sqrt(fit2.var_unit[b, NPAR_STAR * j + 1]))
            pairs["ey"].append(noise[b] * np.sqrt(fit2.var_unit[b, NPAR_STAR * j + 2]))
            pairs["sigma"].append(fit2.sigma_px[b, j])
    return SplitPairs(**{key: np.asarray(v) for key, v in pairs.items()})


def _split_stamps(ctx: FitContext, res, candidates: np.ndarray, half: int):
    """(data, weight, origin, noise) of square stamps of half-size ``half`` around the fitted centres."""
    h_img, w_img = ctx.image.shape
    size = 2 * half + 1
    nb = candidates.size
    data = np.zeros((nb, size, size))
    weight = np.zeros((nb, size, size))
    origin = np.zeros((nb, 2), dtype=np.int64)
    noise = np.zeros(nb)
    for b, i in enumerate(candidates):
        cx, cy = int(round(res.x[i])), int(round(res.y[i]))
        x0, x1 = max(cx - half, 0), min(cx + half + 1, w_img)
        y0, y1 = max(cy - half, 0), min(cy + half + 1, h_img)
        d, wgt, noise[b] = _stamp(ctx, x0, x1, y0, y1)
        data[b, : y1 - y0, : x1 - x0] = d
        weight[b, : y1 - y0, : x1 - x0] = wgt
        origin[b] = (x0, y0)
    return data, weight, origin, noise


def _pair_start(res, candidates: np.ndarray, xy1: np.ndarray, fit1, s_psf: np.ndarray):
    """Starting (init_xy (M, 2, 2), init_f (M, 2)) of the two-star fits: a companion at the residual
    peak, or a symmetric pair along the major axis."""
    sig1 = fit1.sigma_px[:, 0]
    a = np.sqrt(np.maximum(2.0 * (sig1**2 - s_psf**2), 1.0))
    th = res.theta[candidates]
    off = np.stack([a * np.cos(th), a * np.sin(th)], axis=-1)[:, None, :] * np.array([1.0, -1.0])[None, :, None]
    init_xy = xy1 + off
    init_f = np.repeat(0.5 * fit1.flux, 2, axis=1)
    use_rp = np.isfinite(res.rp_z[candidates]) & (res.rp_z[candidates] > _COMPANION_START_Z)
    rp = np.stack([res.rp_x[candidates], res.rp_y[candidates]], axis=-1)
    init_xy[use_rp, 0] = xy1[use_rp, 0]
    init_xy[use_rp, 1] = rp[use_rp]
    frac = np.clip(res.rp_frac[candidates], _COMPANION_FRAC_RANGE[0], _COMPANION_FRAC_RANGE[1])
    init_f[use_rp, 1] = fit1.flux[use_rp, 0] * frac[use_rp]
    init_f[use_rp, 0] = fit1.flux[use_rp, 0] * (1.0 - 0.5 * frac[use_rp])
    return init_xy, init_f
