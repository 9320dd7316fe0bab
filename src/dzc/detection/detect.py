"""Star detection pipeline: background, segmentation, PSF fit, shape tests, flags.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).  A FITS pixel (i, j) (1-based) is (i - 1, j - 1) here.

Passes over the full frame: one 2x2 binning (plus one more when the image
has NaNs, which are replaced by the median for detection and masked in the
fits); everything else runs on the 4x smaller binned image (mesh statistics on
a subsample, smoothing, one threshold comparison, labelling) or on small
stamps around the candidates.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.special import erf

from .background import BackgroundMesh, bin2x2, estimate_background
from .centroid import fit_gaussians
from .result import BLENDED, EDGE, SATURATED, DetectionError, Detections
from .segment import Candidates, find_candidates, label_regions, smooth121
from .shapes import classify_shapes, saturated_core_shape, windowed_moments

__all__ = ["detect_stars"]

_DEFAULT_SIGMA_PX = 1.7
_MAX_REGIONS = 20000


def _check_params(threshold_sigma, saturation_adu, max_stars, box_px, psf_sigma_px, gain_e_per_adu, min_snr):
    if not (np.isfinite(threshold_sigma) and threshold_sigma > 0):
        raise DetectionError(f"threshold_sigma must be > 0, got {threshold_sigma!r}")
    if not saturation_adu > 0:
        raise DetectionError(f"saturation_adu must be > 0, got {saturation_adu!r}")
    if max_stars is not None and (int(max_stars) != max_stars or max_stars < 0):
        raise DetectionError(f"max_stars must be a non-negative integer or None, got {max_stars!r}")
    if int(box_px) != box_px or box_px < 16:
        raise DetectionError(f"box_px must be an integer >= 16, got {box_px!r}")
    if psf_sigma_px is not None and not (0.3 <= psf_sigma_px <= 12):
        raise DetectionError(f"psf_sigma_px must be in [0.3, 12] px, got {psf_sigma_px!r}")
    if gain_e_per_adu is not None and not gain_e_per_adu > 0:
        raise DetectionError(f"gain_e_per_adu must be > 0, got {gain_e_per_adu!r}")
    if min_snr is not None and not min_snr >= 0:
        raise DetectionError(f"min_snr must be >= 0, got {min_snr!r}")


def detect_stars(
    image: np.ndarray,
    *,
    saturation_adu: float = 65535.0,
    threshold_sigma: float = 5.0,
    max_stars: int | None = None,
    min_snr: float | None = None,
    box_px: int = 128,
    psf_sigma_px: float | None = None,
    gain_e_per_adu: float | None = None,
    sharp_sigma_px: float = 0.7,
    max_elongation: float = 2.5,
    deblend: bool = True,
) -> Detections:
    """Find stars in a frame and measure sub-pixel centroids.

    Pixel convention: 0-based, (0, 0) is the centre of the first pixel,
    x = column, y = row; ``xy_px[i] = (x, y)`` refers to ``image[y, x]``.

    Parameters
    ----------
    image : array_like, shape (height, width)
        Frame in ADU (BZERO/BSCALE applied); NaN marks bad pixels (masked).
    saturation_adu : float
        Pixels at or above this are saturated: excluded from the fits (the
        centroid comes from the unsaturated wings) and the star is flagged
        SATURATED.
    threshold_sigma : float
        Detection threshold in noise units of the smoothed 2x2-binned image.
    max_stars : int, optional
        Keep only the brightest ``max_stars`` detections.
    min_snr : float, optional
        Drop fitted stars with SNR below this (default ``threshold_sigma``).
    box_px : int
        Background mesh box size in pixels.
    psf_sigma_px : float, optional
        Initial PSF sigma; by default estimated from the brightest isolated stars.
    gain_e_per_adu : float, optional
        Adds the stars' Poisson noise to the flux errors (SNR) when given.
    sharp_sigma_px : float
        Candidates with a fitted sigma below this are hot pixels / cosmic rays.
    max_elongation : float
        Candidates with windowed moment axis ratio above this are streaks.
    deblend : bool
        Split regions with several significant peaks into separate stars.

    Returns
    -------
    Detections
        Sorted by flux, brightest first; flagged stars (SATURATED, EDGE,
        BLENDED) are included in that order, use ``reliable()`` to drop them.

    Raises
    ------
    DetectionError
        Not a 2-D array, smaller than 8x8, all NaN or constant; bad parameters.
    """
    _check_params(threshold_sigma, saturation_adu, max_stars, box_px, psf_sigma_px, gain_e_per_adu, min_snr)
    img = np.asarray(image)
    if img.ndim != 2:
        raise DetectionError(f"image must be 2-D, got shape {img.shape}")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise DetectionError(f"image must be at least 8x8 pixels, got shape {img.shape}")
    if img.dtype != np.float32:
        img = img.astype(np.float32)
    min_snr = threshold_sigma if min_snr is None else float(min_snr)

    binned = bin2x2(img)
    has_bad = not np.isfinite(binned).all()
    if has_bad:
        finite = np.isfinite(img)
        if not finite.any():
            raise DetectionError("image is all NaN (or infinite)")
        fill = np.float32(np.median(img[finite][:: max(1, int(finite.sum()) // 100000)]))
        binned = bin2x2(np.where(finite, img, fill))
        del finite
    bmin, bmax = float(binned.min()), float(binned.max())
    if bmin == bmax:
        raise DetectionError(f"image is constant (value {bmin / 4.0:g}); no noise to detect against")
    try:
        mesh = estimate_background(binned, box_px=int(box_px))
    except ValueError as exc:
        raise DetectionError(f"background estimate failed: {exc}") from exc
    mesh = _floor_noise(mesh, bmax - bmin)
    diag = dict(background_adu=mesh.level_adu, noise_adu=mesh.noise_adu, image_shape=img.shape)

    labels, slices = label_regions(smooth121(binned, normalise=False), mesh, threshold_sigma)
    del binned
    slices = _limit_regions(slices, labels)
    cands = find_candidates(
        img, labels, slices, mesh, threshold_sigma, max_peaks_per_region=8 if deblend else 1
    )
    del labels
    n_streak = cands.n_streak_regions
    if cands.x_px.size == 0:
        return Detections.empty(n_rejected_streak=n_streak, **diag)

    grid = mesh.full_resolution(*img.shape)
    art, cands = _presharp(img, grid, cands, saturation_adu)
    n_sharp_pre = int(art.count)
    if cands.x_px.size == 0:
        return Detections.empty(n_rejected_sharp=n_sharp_pre, n_rejected_streak=n_streak, **diag)
    sat_peak = img[cands.y_px, cands.x_px] >= saturation_adu
    gain_eff = gain_e_per_adu if gain_e_per_adu is not None else _effective_gain(mesh)
    ctx = _FitContext(img, grid, art.mask, saturation_adu, gain_e_per_adu, gain_eff)
    sigma0 = psf_sigma_px if psf_sigma_px is not None else _estimate_sigma(ctx, cands, sat_peak)
    out = _fit_all(ctx, cands, sat_peak, sigma0)
    n_sharp, n_str, keep = _shape_filter(out, sharp_sigma_px, max_elongation)
    n_sharp += n_sharp_pre
    n_streak += n_str
    valid = keep & out["ok"] & (out["flux"] > 0) & (out["snr"] >= min_snr)
    h, w = img.shape
    valid &= (out["x"] > -0.5) & (out["x"] < w - 0.5) & (out["y"] > -0.5) & (out["y"] < h - 0.5)
    valid &= out["shift"] <= out["max_shift"]
    idx = np.flatnonzero(valid)
    idx = idx[np.argsort(-out["flux"][idx], kind="stable")]
    idx = _dedupe(out["x"][idx], out["y"][idx], idx, min_dist_px=1.0)
    if idx.size == 0:
        return Detections.empty(n_rejected_sharp=n_sharp, n_rejected_streak=n_streak, **diag)
    xy = np.column_stack([out["x"][idx], out["y"][idx]])
    sig = out["sigma"][idx]
    flags = np.where(out["saturated"][idx], SATURATED, 0)
    margin = 2.0 * sig
    at_edge = (xy[:, 0] - margin < -0.5) | (xy[:, 0] + margin > w - 0.5) | (xy[:, 1] - margin < -0.5) | (xy[:, 1] + margin > h - 0.5)
    flags |= np.where(at_edge | out["masked_core"][idx], EDGE, 0)
    if len(idx) > 1:
        tree = cKDTree(xy)
        r = 4.0 * float(np.median(sig))
        pairs = tree.query_pairs(r, output_type="ndarray")
        blended = np.zeros(len(idx), dtype=bool)
        blended[pairs.ravel()] = True
        flags |= np.where(blended, BLENDED, 0)
    det = Detections(
        xy_px=xy,
        flux=out["flux"][idx],
        snr=out["snr"][idx],
        flags=flags.astype(np.int64),
        xy_err_px=np.column_stack([out["ex"][idx], out["ey"][idx]]),
        sigma_px=sig,
        n_rejected_sharp=n_sharp,
        n_rejected_streak=n_streak,
        **diag,
    )
    if max_stars is not None and len(det) > max_stars:
        det = det.select(np.arange(int(max_stars)))
    return det


def _floor_noise(mesh: BackgroundMesh, spread: float) -> BackgroundMesh:
    """Replace zero noise (noise-free synthetic data) by a tiny positive floor."""
    sig = mesh.sigma_binned
    if np.all(sig > 0):
        return mesh
    floor = max(float(np.max(sig)), 1e-4 * spread, 1e-6)
    return BackgroundMesh(mesh.level_binned, np.where(sig > 0, sig, floor), mesh.centres_u, mesh.centres_v, mesh.shape_binned)


def _limit_regions(slices: list, labels: np.ndarray) -> list:
    """Keep at most _MAX_REGIONS regions (the largest) in pathological frames."""
    n = sum(s is not None for s in slices)
    if n <= _MAX_REGIONS:
        return slices
    areas = np.bincount(labels.ravel())[1:]
    keep = set(np.argsort(-areas)[:_MAX_REGIONS].tolist())
    return [s if i in keep else None for i, s in enumerate(slices)]


def _dedupe(x: np.ndarray, y: np.ndarray, idx: np.ndarray, min_dist_px: float) -> np.ndarray:
    """Drop fainter duplicates (``idx`` sorted brightest first) closer than ``min_dist_px``."""
    if idx.size < 2:
        return idx
    pairs = cKDTree(np.column_stack([x, y])).query_pairs(min_dist_px, output_type="ndarray")
    if pairs.size == 0:
        return idx
    drop = np.zeros(idx.size, dtype=bool)
    for i, j in sorted(map(tuple, np.sort(pairs, axis=1))):
        if not drop[i]:
            drop[j] = True
    return idx[~drop]


def _peak_fraction(sigma_px: float) -> float:
    """Fraction of a pixel-integrated Gaussian in its central pixel (centred)."""
    return float(erf(0.5 / (np.sqrt(2.0) * sigma_px)) ** 2)


def _estimate_sigma(img, mesh, cands: Candidates, sat_peak, saturation_adu) -> float:
    """PSF sigma from a quick fit of the brightest isolated unsaturated candidates."""
    counts = np.bincount(cands.region)
    alone = (counts[cands.region] == 1) & ~sat_peak
    order = np.flatnonzero(alone)[np.argsort(-cands.height_adu[alone], kind="stable")][:15]
    if order.size == 0:
        return _DEFAULT_SIGMA_PX
    sub = Candidates(cands.x_px[order], cands.y_px[order], cands.height_adu[order], np.arange(order.size), order.size, 0)
    out = _fit_all(img, mesh, sub, np.zeros(order.size, dtype=bool), _DEFAULT_SIGMA_PX, saturation_adu, None, half_px=8)
    good = out["ok"] & (out["snr"] > 20) & (out["sigma"] > 0.8) & (out["sigma"] < 11.0)
    if good.sum() < 1:
        return _DEFAULT_SIGMA_PX
    return float(np.median(out["sigma"][good]))


def _groups(cands: Candidates, radius_px: float) -> np.ndarray:
    """Group label per candidate: same region, or within ``radius_px`` of each other."""
    n = cands.x_px.size
    rows, cols = [np.arange(n)], [np.arange(n)]
    # same region
    order = np.argsort(cands.region, kind="stable")
    same = cands.region[order][1:] == cands.region[order][:-1]
    rows.append(order[1:][same])
    cols.append(order[:-1][same])
    if n > 1:
        pairs = cKDTree(np.column_stack([cands.x_px, cands.y_px])).query_pairs(radius_px, output_type="ndarray")
        if pairs.size:
            rows.append(pairs[:, 0])
            cols.append(pairs[:, 1])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(r.size), (r, c)), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _fit_all(img, mesh: BackgroundMesh, cands: Candidates, sat_peak, sigma0, saturation_adu, gain, half_px=None):
    """Fit every candidate (grouped, batched); returns per-candidate arrays."""
    h_img, w_img = img.shape
    n = cands.x_px.size
    half = int(half_px if half_px is not None else max(6, int(np.ceil(4.0 * sigma0))))
    # saturated cores: radius from the saturated pixel count near the peak
    core_r = np.zeros(n)
    for i in np.flatnonzero(sat_peak):
        y, x = cands.y_px[i], cands.x_px[i]
        win = img[max(y - 25, 0) : y + 26, max(x - 25, 0) : x + 26]
        core_r[i] = np.sqrt(np.count_nonzero(win >= saturation_adu) / np.pi)
    half_i = half + np.ceil(core_r).astype(int)
    group = _groups(cands, radius_px=2.0 * half) if n > 1 else np.zeros(n, dtype=int)

    res = {k: np.full(n, np.nan) for k in ("x", "y", "flux", "sigma", "snr", "ex", "ey", "major", "minor", "shift")}
    res["ok"] = np.zeros(n, dtype=bool)
    res["saturated"] = sat_peak.copy()
    res["masked_core"] = np.zeros(n, dtype=bool)
    res["max_shift"] = 3.0 + core_r
    res["sat_npix"] = np.zeros(n, dtype=int)
    res["sat_ring"] = np.ones(n)
    res["sat_elong"] = np.ones(n)

    # build stamps per group
    order = np.argsort(group, kind="stable")
    bounds = np.flatnonzero(np.diff(group[order])) + 1
    members_list = np.split(order, bounds)
    stamps = []
    for members in members_list:
        hm = half_i[members]
        x0 = max(int(np.min(cands.x_px[members] - hm)), 0)
        x1 = min(int(np.max(cands.x_px[members] + hm)) + 1, w_img)
        y0 = max(int(np.min(cands.y_px[members] - hm)), 0)
        y1 = min(int(np.max(cands.y_px[members] + hm)) + 1, h_img)
        stamps.append((members, x0, x1, y0, y1))
    batches: dict[tuple[int, int, int], list] = {}
    for st in stamps:
        members, x0, x1, y0, y1 = st
        key = (len(members), -(-(y1 - y0) // 4) * 4, -(-(x1 - x0) // 4) * 4)
        batches.setdefault(key, []).append(st)

    p0 = _peak_fraction(sigma0)
    for (k, hh, ww), group_stamps in batches.items():
        nb = len(group_stamps)
        data = np.zeros((nb, hh, ww))
        weight = np.zeros((nb, hh, ww))
        raw_b = np.full((nb, hh, ww), np.nan)
        badpix = np.zeros((nb, hh, ww), dtype=bool)
        origin = np.zeros((nb, 2), dtype=np.int64)
        init_f = np.zeros((nb, k))
        init_xy = np.zeros((nb, k, 2))
        noise = np.zeros(nb)
        bkg_b = np.zeros(nb)
        mem = np.zeros((nb, k), dtype=np.int64)
        for b, (members, x0, x1, y0, y1) in enumerate(group_stamps):
            raw = img[y0:y1, x0:x1].astype(float)
            xg, yg = np.arange(x0, x1), np.arange(y0, y1)
            bk = mesh.level_grid(xg, yg)
            sig_pix = float(mesh.sigma_at(np.array([xg.mean()]), np.array([yg.mean()]))[0])
            d = raw - bk
            good = np.isfinite(raw) & (raw < saturation_adu) & (d > -6.0 * sig_pix)
            sh = (y1 - y0, x1 - x0)
            data[b, : sh[0], : sh[1]] = np.where(good, d, 0.0)
            weight[b, : sh[0], : sh[1]] = good
            raw_b[b, : sh[0], : sh[1]] = raw
            badpix[b, : sh[0], : sh[1]] = ~good & ~(raw >= saturation_adu)
            origin[b] = (x0, y0)
            noise[b] = sig_pix
            bkg_b[b] = float(np.median(bk))
            mem[b] = members
            for j, i in enumerate(members):
                cx, cy = cands.x_px[i] - x0, cands.y_px[i] - y0
                if sat_peak[i]:
                    win = raw[max(cy - 25, 0) : cy + 26, max(cx - 25, 0) : cx + 26] >= saturation_adu
                    yy, xx = np.nonzero(win)
                    init_xy[b, j] = (xx.mean() + max(cx - 25, 0) + x0, yy.mean() + max(cy - 25, 0) + y0)
                    peak = (saturation_adu - bk[cy, cx]) * np.exp(core_r[i] ** 2 / (2.0 * sigma0**2))
                    init_f[b, j] = peak / p0
                else:
                    ys0, xs0 = max(cy - 1, 0), max(cx - 1, 0)
                    box = np.clip(d[ys0 : cy + 2, xs0 : cx + 2], 0.0, None)
                    box = np.where(np.isfinite(box), box, 0.0)
                    tot = box.sum()
                    if tot > 0:
                        yy, xx = np.mgrid[ys0 : ys0 + box.shape[0], xs0 : xs0 + box.shape[1]]
                        init_xy[b, j] = ((box * xx).sum() / tot + x0, (box * yy).sum() / tot + y0)
                    else:
                        init_xy[b, j] = (cands.x_px[i], cands.y_px[i])
                    init_f[b, j] = max(float(cands.height_adu[i]), sig_pix) / p0
        fit = fit_gaussians(data, weight, origin, init_f, init_xy, np.full(nb, sigma0))
        # per-star quantities
        xs = origin[:, 0:1].astype(float) + np.arange(ww)[None, :]
        ys = origin[:, 1:2].astype(float) + np.arange(hh)[None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            for j in range(k):
                ids = mem[:, j]
                f = fit.flux[:, j]
                var_f = noise**2 / fit.sum_p2[:, j]
                if gain is not None:
                    var_f = var_f + np.maximum(f, 0.0) / gain
                res["flux"][ids] = f
                res["snr"][ids] = f / np.sqrt(var_f)
                res["x"][ids] = fit.x_px[:, j]
                res["y"][ids] = fit.y_px[:, j]
                res["sigma"][ids] = fit.sigma_px
                res["ex"][ids] = noise * np.sqrt(fit.var_unit[:, 3 * j + 1])
                res["ey"][ids] = noise * np.sqrt(fit.var_unit[:, 3 * j + 2])
                res["ok"][ids] = fit.ok
                res["shift"][ids] = np.hypot(fit.x_px[:, j] - init_xy[:, j, 0], fit.y_px[:, j] - init_xy[:, j, 1])
                own = fit.model[:, j] + fit.residual
                major, minor, _ = windowed_moments(own, weight, xs, ys, fit.x_px[:, j], fit.y_px[:, j], np.maximum(fit.sigma_px, 1.0))
                res["major"][ids] = major
                res["minor"][ids] = minor
                # masked (NaN / dead) pixels inside the core -> EDGE-type flag
                r2 = (xs[:, None, :] - fit.x_px[:, j, None, None]) ** 2 + (ys[:, :, None] - fit.y_px[:, j, None, None]) ** 2
                core = r2 <= (2.0 * fit.sigma_px[:, None, None]) ** 2
                res["masked_core"][ids] = (core & badpix).any(axis=(1, 2))
        for b in range(nb):
            for j in range(k):
                i = mem[b, j]
                if sat_peak[i]:
                    cy, cx = cands.y_px[i] - origin[b, 1], cands.x_px[i] - origin[b, 0]
                    n_sat, ring, elong = saturated_core_shape(raw_b[b], (int(cy), int(cx)), saturation_adu, bkg_b[b])
                    res["sat_npix"][i], res["sat_ring"][i], res["sat_elong"][i] = n_sat, ring, elong
    return res


def _shape_filter(res, sharp_sigma_px, max_elongation):
    """Apply the shape tests; returns (n_sharp, n_streak, keep mask)."""
    significant = res["snr"] >= 10.0
    sharp, streak = classify_shapes(
        res["sigma"],
        res["major"],
        res["minor"],
        significant,
        res["saturated"],
        res["sat_npix"],
        res["sat_ring"],
        res["sat_elong"],
        sharp_sigma_px=sharp_sigma_px,
        max_elongation=max_elongation,
    )
    ok = res["ok"] & (res["flux"] > 0)
    return int((sharp & ok).sum()), int((streak & ok).sum()), ~(sharp | streak)
