""":func:`refine_solution` of many frames at once: the common-star frames of a cycle.

Each frame of a cycle found by its common stars is refined the same way (one eq. 7 match at its
own scatter, maybe a second, screening, verification; no coarse radius, no re-centring). Those
frames are a few dozen stars each, so per-call overhead, not arithmetic, sets the cost: here every
step runs once for all frames, on arrays padded to the largest frame (NaN padding is near nothing),
with masks for the matches. The decisions are those of :func:`refine_solution`, step by step;
frames it would match by a k-d tree (large ones) are refined by it.
"""

from __future__ import annotations

import numpy as np
from scipy.special import betainc

from .field import FieldStars
from .matching import _BRUTE_FORCE_PAIRS
from .solve import (EXTRA_PASS_GROWTH, OUTLIER_RADIUS_FACTOR, SCREEN_FLOOR_PX, SCREEN_MAG_FLOOR, SCREEN_SIGMAS,
                    FrameSolution, IdentificationFailure, IdentifyConfig, IdentifyStats, RefineOptions, refine_solution,
                    verdict)
from .transform import AFFINE_PARAMS, COLLINEAR_TOLERANCE, AffineTransform
from .verify import log10_false_alarm


def refine_many(starts: list[AffineTransform], dets: list[np.ndarray], fields: list[FieldStars],
                shape_px: tuple[int, int], config: IdentifyConfig, boxes: list, fluxes: list, errs: list) -> list:
    """``refine_solution(start, det, field, shape_px, config, RefineOptions(n_trials=1, recenter=False,
    box=box, det_err_px=err), stats=IdentifyStats(), det_flux=flux)`` of every frame, in one batch.

    Returns one :class:`FrameSolution` or falsy :class:`IdentificationFailure` per frame.
    """
    out: list = [None] * len(starts)
    batch = []
    for k, (det, fld) in enumerate(zip(dets, fields)):
        if len(det) == 0 or len(fld) == 0 or len(det) * len(fld) > _BRUTE_FORCE_PAIRS:
            out[k] = refine_solution(starts[k], det, fld, shape_px, config,
                                     RefineOptions(n_trials=1, recenter=False, box=boxes[k], det_err_px=errs[k]),
                                     stats=IdentifyStats(), det_flux=fluxes[k])
        else:
            batch.append(k)
    if batch:
        for k, res in zip(batch, _refine_batch(_Batch.of([starts[k] for k in batch], [dets[k] for k in batch],
                                                         [fields[k] for k in batch], [boxes[k] for k in batch],
                                                         [fluxes[k] for k in batch], [errs[k] for k in batch]),
                                               config)):
            out[k] = res
    return out


class _Batch:
    """The frames' arrays, padded: field ``XY`` (K, M, 2) and ``mag`` (K, M), detections (K, N, 2), their
    fluxes and errors (K, N[, 2]); NaN where a frame has fewer."""

    @classmethod
    def of(cls, starts, dets, fields, boxes, fluxes, errs) -> "_Batch":
        b = cls()
        K, M, N = len(dets), max(len(f) for f in fields), max(len(d) for d in dets)
        b.XY, b.mag = np.full((K, M, 2), np.nan), np.full((K, M), np.nan)
        b.det, b.flux, b.err = np.full((K, N, 2), np.nan), np.full((K, N), np.nan), np.full((K, N, 2), np.nan)
        for k, (d, f) in enumerate(zip(dets, fields)):
            b.XY[k, :len(f)], b.mag[k, :len(f)], b.det[k, :len(d)] = f.XY, f.mag, d
            if fluxes[k] is not None:
                b.flux[k, :len(d)] = fluxes[k]
            if errs[k] is not None:
                b.err[k, :len(d)] = np.asarray(errs[k], float).reshape(-1, 2)
        b.starts, b.dets, b.fields, b.boxes = starts, dets, fields, boxes
        b.n_det = np.array([len(d) for d in dets])
        return b


def _apply(matrix: np.ndarray, offset: np.ndarray, XY: np.ndarray) -> np.ndarray:
    """Each frame's affine of its points: (K, 2, 2), (K, 2), (K, M, 2) -> (K, M, 2)."""
    return XY @ np.swapaxes(matrix, 1, 2) + offset[:, None, :]


def _match(pred: np.ndarray, det: np.ndarray, radius: np.ndarray, use: np.ndarray | None = None):
    """:func:`dzc.identification.matching.match_unique` (its brute-force path) of every frame:
    ``(matched (K, M) bool, det_index (K, M))``; ``use`` leaves predictions out entirely."""
    dx = pred[:, :, None, 0] - det[:, None, :, 0]
    dy = pred[:, :, None, 1] - det[:, None, :, 1]
    within = dx * dx + dy * dy <= (radius * radius)[:, None, None]
    if use is not None:
        within &= use[:, :, None]
    per_pred = np.add.reduce(within, axis=2)
    per_det = np.add.reduce(within, axis=1)
    det_index = within.argmax(axis=2)
    matched = (per_pred == 1) & (np.take_along_axis(per_det, det_index, axis=1) == 1)
    return matched, det_index


def _masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per row, the median of ``values[mask]`` (the sorting :func:`dzc.identification.solve._median`; NaN
    for an empty row)."""
    s = np.sort(np.where(mask, values, np.inf), axis=1)
    n = mask.sum(axis=1)
    rows = np.arange(len(s))
    hi = s[rows, np.minimum(n // 2, s.shape[1] - 1)]
    lo = s[rows, np.maximum(n // 2 - 1, 0)]
    return np.where(n == 0, np.nan, np.where(n % 2 == 1, hi, 0.5 * (lo + hi)))


def _robust_sigma(resid: np.ndarray, m: np.ndarray) -> np.ndarray:
    """1.4826 times the median absolute deviation over both axes of the matched residuals, per frame."""
    med = np.stack([_masked_median(resid[..., 0], m), _masked_median(resid[..., 1], m)], axis=1)
    dev = np.abs(resid - med[:, None, :]).reshape(len(m), -1)
    return 1.4826 * _masked_median(dev, np.repeat(m, 2, axis=1))


def _fit(XY: np.ndarray, xy: np.ndarray, m: np.ndarray):
    """Unweighted affine fits of the matched points of every frame (the closed form of
    :func:`dzc.identification.transform.fit_affine`): ``(matrix, offset, rms, ok, resid)``."""
    n = m.sum(axis=1)
    w = m[..., None]
    nf = np.maximum(n, 1)[:, None]
    center = np.where(w, XY, 0.0).sum(axis=1) / nf
    P = np.where(w, XY - center[:, None, :], 0.0)
    q = np.where(w, xy, 0.0)
    S = np.swapaxes(P, 1, 2) @ P
    sxx, sxy, syy = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    spread = sxx * syy - sxy * sxy
    ok = (n >= 3) & (spread > COLLINEAR_TOLERANCE * (sxx + syy) ** 2)
    adj = np.stack([np.stack([syy, -sxy], -1), np.stack([-sxy, sxx], -1)], 1)
    matrix = np.swapaxes(adj @ (np.swapaxes(P, 1, 2) @ q), 1, 2) / np.where(ok, spread, 1.0)[:, None, None]
    offset = q.sum(axis=1) / nf - (matrix @ center[..., None])[..., 0]
    resid = xy - _apply(matrix, offset, XY)
    ss = np.where(m, resid[..., 0] ** 2 + resid[..., 1] ** 2, 0.0).sum(axis=1)
    rms = np.sqrt(ss / np.maximum(n - AFFINE_PARAMS / 2, 1.0))
    return matrix, offset, rms, ok, resid


def _passes(b: _Batch, config: IdentifyConfig):
    """:func:`dzc.identification.solve._match_and_refit` without coarse radius or re-centring, every frame:
    ``(matrix, offset, fit_rms, m, det_index, sigma, resid, failures)``."""
    K = len(b.starts)
    matrix = np.array([s.matrix for s in b.starts])
    offset = np.array([s.offset for s in b.starts])
    n_start = np.array([s.n_points for s in b.starts])
    rms0 = np.array([s.rms_px for s in b.starts], float) / np.sqrt(2.0)
    sigma = np.where((n_start >= 6) & np.isfinite(rms0), rms0, config.centroid_sigma_px)
    failures: list = [None] * K
    m = np.zeros(b.XY.shape[:2], bool)
    di = np.zeros(b.XY.shape[:2], np.intp)
    resid = np.zeros(b.XY.shape)
    fit_rms = np.full(K, np.nan)
    idx = np.arange(K)  # the frames this pass matches: all, then those whose first match grew
    for step in range(2):
        radius = np.maximum(1.0, 5.0 * np.clip(sigma[idx], config.centroid_sigma_px, config.max_centroid_sigma_px))
        XY, det = (b.XY, b.det) if step == 0 else (b.XY[idx], b.det[idx])
        mk, dk = _match(_apply(matrix[idx], offset[idx], XY), det, radius)
        nk = mk.sum(axis=1)
        mat, off, rms_k, ok, res = _fit(XY, np.take_along_axis(det, dk[..., None], axis=1), mk)
        for j in np.flatnonzero((nk < 4) | ~ok):
            failures[idx[j]] = IdentificationFailure(
                f"only {nk[j]} stars match the predicted field within {radius[j]:.1f} px", IdentifyStats(),
                {"n_matched": int(nk[j])}) if nk[j] < 4 else IdentificationFailure(
                "the stars of the affine fit are collinear", IdentifyStats())
        g = (nk >= 4) & ok
        up = idx[g]
        matrix[up], offset[up], m[up], di[up], resid[up], fit_rms[up] = mat[g], off[g], mk[g], dk[g], res[g], rms_k[g]
        n = nk[g]
        dof = np.sqrt(n / np.maximum(n - AFFINE_PARAMS / 2, 1.0))
        measured = np.where(n >= 6, _robust_sigma(res[g], mk[g]) * dof, rms_k[g] / np.sqrt(2.0))
        sigma[up] = np.where(np.isfinite(measured), measured, sigma[up])
        idx = up[n >= EXTRA_PASS_GROWTH * np.maximum(n_start[up], 3)]
        if len(idx) == 0:
            break
    return matrix, offset, fit_rms, m, di, sigma, resid, failures


def _rms(resid: np.ndarray, m: np.ndarray, n_params: int) -> np.ndarray:
    """:func:`dzc.identification.transform.rms_px` of each frame's matched residuals."""
    n = m.sum(axis=1)
    ss = np.where(m, resid[..., 0] ** 2 + resid[..., 1] ** 2, 0.0).sum(axis=1)
    return np.sqrt(ss / np.maximum(n - n_params / 2, 1.0))


def _screen(b: _Batch, resid, m, di, radius) -> np.ndarray:
    """:func:`dzc.identification.solve.screen_matches` of every frame: the matches kept (K, M)."""
    sigma = _robust_sigma(resid, m)
    own = SCREEN_SIGMAS * np.max(np.take_along_axis(b.err, di[..., None], axis=1), axis=2)
    limit = np.maximum(np.maximum(SCREEN_FLOOR_PX, SCREEN_SIGMAS * sigma)[:, None],
                       np.where(np.isfinite(own), own, 0.0))
    limit = np.minimum(limit, radius[:, None])
    keep = m & (resid[..., 0] ** 2 + resid[..., 1] ** 2 <= limit * limit)
    flux = np.take_along_axis(b.flux, di, axis=1)
    good = m & (flux > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = b.mag + 2.5 * np.log10(np.where(good, flux, 1.0))
    offset = delta - _masked_median(delta, good)[:, None]
    spread = 1.4826 * _masked_median(np.abs(offset), good)
    photometric = (good.sum(axis=1) >= 6)[:, None] & good
    keep &= ~photometric | (np.abs(offset) <= np.maximum(SCREEN_MAG_FLOOR, 6.0 * spread)[:, None])
    n = m.sum(axis=1)
    return np.where((n < 6)[:, None], m, keep)


def _refine_batch(b: _Batch, config: IdentifyConfig) -> list:
    """:func:`refine_solution`'s steps for the batch: passes, screening and its refit, verification."""
    matrix, offset, fit_rms, m, di, sigma, resid, failures = _passes(b, config)
    radius = np.maximum(1.0, 5.0 * np.clip(sigma, config.centroid_sigma_px, config.max_centroid_sigma_px))
    keep = _screen(b, resid, m, di, radius)
    n_keep = keep.sum(axis=1)
    refit = (n_keep < m.sum(axis=1)) & (n_keep >= 4)
    if refit.any():
        xy = np.take_along_axis(b.det, di[..., None], axis=1)
        mat, off, rms_k, ok, _res = _fit(b.XY, xy, keep)
        m = np.where(refit[:, None], keep, m)
        upd = refit & ok
        matrix[upd], offset[upd], fit_rms[upd] = mat[upd], off[upd], rms_k[upd]
    return _verify_batch(b, config, (matrix, offset, fit_rms, m, di, sigma, radius), failures)


def _verify_batch(b: _Batch, config: IdentifyConfig, state, failures: list) -> list:
    """:func:`dzc.identification.solve._verify` of every frame not failed yet."""
    matrix, offset, fit_rms, m, di, sigma, radius = state
    pred = _apply(matrix, offset, b.XY)
    lo = np.array([bx[0] for bx in b.boxes], float)[:, None, :]
    hi = np.array([bx[1] for bx in b.boxes], float)[:, None, :]
    inside = np.all((pred >= lo) & (pred <= hi), axis=2)
    n_pred = inside.sum(axis=1)
    xy = np.take_along_axis(b.det, di[..., None], axis=1)
    resid = xy - pred
    rms = _rms(resid, m, 0)
    n = m.sum(axis=1)
    sigma_used = np.clip(sigma, config.centroid_sigma_px, config.max_centroid_sigma_px)
    # far matches: every prediction on the sensor takes part, matched stars and detections excluded after
    fm, fd = _match(pred, b.det, OUTLIER_RADIUS_FACTOR * radius, inside)
    taken = np.zeros((len(m), b.det.shape[1] + 1), bool)  # the last column takes the unmatched
    np.put_along_axis(taken, np.where(m, di, b.det.shape[1]), True, axis=1)
    far = fm & ~m & ~np.take_along_axis(taken, fd, axis=1)
    area = np.prod(np.maximum(hi[:, 0] - lo[:, 0], 1.0), axis=1)
    lfa = _log10_false_alarm_many(n, n_pred, b.n_det, radius, area)
    numbers = np.column_stack([n, n_pred, rms, sigma_used, radius, fit_rms, lfa]).tolist()
    out = []
    for k in range(len(m)):
        if failures[k] is not None:
            out.append(failures[k])
            continue
        out.append(_verdict(b, config, k, (matrix[k], offset[k], m[k], di[k], resid[k], far[k], fd[k], pred[k]),
                            numbers[k]))
    return out


def _log10_false_alarm_many(n_matched, n_predicted, n_det, radius_px, area_px2) -> np.ndarray:
    """:func:`dzc.identification.verify.log10_false_alarm` of every frame (one trial, nothing given): one
    ``betainc`` call; a frame whose tail underflows takes the scalar function's log form."""
    p = np.minimum(1.0, n_det * np.pi * radius_px**2 / area_px2)
    n = np.maximum(n_predicted, n_matched)
    k = np.maximum(n_matched, 1)
    tail = np.where(p < 1, betainc(k, np.maximum(n - k + 1, 1), np.where(p < 1, p, 0.0)), 1.0)
    with np.errstate(divide="ignore"):
        out = np.minimum(0.0, np.log10(tail) + 0.0)
    for j in np.flatnonzero((tail <= 0.0) | (n_matched <= 0)):
        out[j] = log10_false_alarm(int(n_matched[j]), int(n_predicted[j]), int(n_det[j]), float(radius_px[j]),
                                   float(area_px2[j]), 1, 0)
    return out


def _verdict(b: _Batch, config: IdentifyConfig, k: int, arrays, numbers):
    """One frame's verdict and solution (the tests of :func:`dzc.identification.solve._verify`)."""
    matrix, offset, m, di, resid, far, fd, pred = arrays
    n, n_pred, rms, sigma_used, radius, fit_rms, lfa = numbers
    n, n_pred = int(n), int(n_pred)
    diag = {"n_matched": n, "n_predicted": n_pred, "rms_px": rms, "log10_false_alarm": lfa,
            "sigma_px": sigma_used, "match_radius_px": radius}
    stats = IdentifyStats()
    failure = verdict(n, rms, sigma_used, lfa, config, stats, diag)
    if failure is not None:
        return failure
    pi = np.flatnonzero(m)
    oi = np.flatnonzero(far)
    od = fd[oi]
    transform = AffineTransform(matrix.copy(), offset.copy(), fit_rms, len(pi))
    return FrameSolution(transform, b.fields[k], di[pi], pi, resid[pi], n_pred, lfa, stats, od, oi,
                         b.dets[k][od] - pred[oi], sigma_used, radius)

