""":func:`refine_solution` of many frames at once: the common-star frames of a cycle.

Each frame of a cycle found by its common stars is refined the same way (one eq. 7 match at its
own scatter, maybe a second, screening, verification; no coarse radius, no re-centring). Those
frames are a few dozen stars each, so per-call overhead, not arithmetic, sets the cost: here every
step runs once for all frames, on arrays padded to the largest frame (NaN padding is near nothing),
with masks for the matches. Points are held coordinate-major, ``(frames, 2, points)``: every
operation then runs along contiguous rows. The matches come from the detections sorted once per
batch (:class:`SortedDetections`; a cycle's batched common-star test and the refinement of the same
frames share them through :class:`FrameDetections`), not from a table of every prediction-detection
distance. The decisions are those of :func:`refine_solution`, step by step; frames it would match by
a k-d tree (large ones) are refined by it.
"""

from __future__ import annotations

import math

import numpy as np

from .binomial import binomial_tail_many
from .field import FieldStars
from .matching import _BRUTE_FORCE_PAIRS
from .solve import (EXTRA_PASS_GROWTH, OUTLIER_RADIUS_FACTOR, SCREEN_FLOOR_PX, SCREEN_MAG_FLOOR, SCREEN_SIGMAS,
                    FrameSolution, IdentificationFailure, IdentifyConfig, IdentifyStats, RefineOptions, refine_solution,
                    verdict)
from .transform import AFFINE_PARAMS, COLLINEAR_TOLERANCE, AffineTransform, residual_rms
from .verify import log10_false_alarm


def refine_many(starts: list[AffineTransform], dets: list[np.ndarray], fields: list[FieldStars],
                shape_px: tuple[int, int], config: IdentifyConfig, boxes: list, fluxes: list, errs: list) -> list:
    """``refine_solution(start, det, field, shape_px, config, RefineOptions(n_trials=1, recenter=False,
    box=box, det_err_px=err), stats=IdentifyStats(), det_flux=flux)`` of every frame, in one batch.

    ``dets`` may be :class:`FrameDetections` (a cycle's, from its batched common-star test): their
    layout and sorted detections then serve as they are when every frame is batched.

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
        # every frame batched: the caller's FrameDetections (and their sorted detections) serve as they are
        frames = dets if len(batch) == len(dets) else [dets[k] for k in batch]
        for k, res in zip(batch, _refine_batch(_Batch.of([starts[k] for k in batch], frames,
                                                         [fields[k] for k in batch], [boxes[k] for k in batch],
                                                         [fluxes[k] for k in batch], [errs[k] for k in batch]),
                                               config)):
            out[k] = res
    return out


def slots(lengths) -> tuple[np.ndarray, np.ndarray]:
    """``(row, column)`` of every element of lists of these lengths laid out as the rows of a padded array."""
    lengths = np.asarray(lengths, np.intp)
    row = np.arange(len(lengths)).repeat(lengths)
    return row, np.arange(len(row)) - (lengths.cumsum() - lengths).repeat(lengths)


def row_pick(a: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``a[np.arange(R)[:, None], index]``: in each row of ``a`` (R, N) the columns ``index`` (R, M), non-negative,
    by one ``take`` on the flat array (fancy indexing with two index arrays costs several times more)."""
    return a.reshape(-1).take(index + (np.arange(len(a)) * a.shape[1])[:, None])


class FrameDetections(tuple):
    """Frames' detections (a tuple of (n, 2) arrays, one per frame) with what the batched matches need of
    them made once: the concatenated rows, each row's frame and place in it (:func:`slots`), and the
    :class:`SortedDetections`, built on first use. :func:`dzc.reduction.common_stars_direct_many` and
    :func:`refine_many` of the same frames then share them."""

    def __new__(cls, dets):
        self = super().__new__(cls, dets)
        self.n_det = np.array([len(d) for d in self], int)
        self.rows, self.cols = slots(self.n_det)
        self.flat = np.concatenate(self).reshape(-1, 2) if len(self) else np.empty((0, 2))
        self.width = int(self.n_det.max()) if len(self) else 0
        self._sorted = None
        return self

    @classmethod
    def of(cls, dets) -> "FrameDetections":
        """``dets`` as they are when already :class:`FrameDetections`, else made so."""
        return dets if isinstance(dets, cls) else cls(dets)

    def sorted(self) -> "SortedDetections":
        """The frames' detections sorted for matching (built once)."""
        if self._sorted is None:
            self._sorted = SortedDetections(self.flat, self.rows, self.cols, self.width)
        return self._sorted


class SortedDetections:
    """Every frame's detections sorted by x, the frames one after another along one axis.

    The detections within a radius of many predictions of many frames are then found by two binary
    searches per prediction (candidates within the radius in x), and the distance is computed only for
    those: no (frames, predictions, detections) table, whose allocation alone costs more than the
    rest of a match here.
    """

    def __init__(self, xy: np.ndarray, frame: np.ndarray, index: np.ndarray, n_det: int):
        """``xy`` (T, 2): the detections of all frames, each ``index``-th of its ``frame``; at most
        ``n_det`` per frame."""
        self.n_det = n_det
        xs = xy[:, 0]
        finite = xs[np.isfinite(xs)]  # a detection at NaN or infinity is near nothing: its key sorts past every band
        self.x0 = float(finite.min()) if len(finite) else 0.0
        self.span = (float(finite.max()) - self.x0 if len(finite) else 0.0) + 1.0
        self.band = 3.0 * self.span  # a frame's keys: its band of this width
        key = frame * self.band + (xs - self.x0)
        order = key.argsort(kind="stable")
        self.key, self.frame, self.index = key.take(order), frame.take(order), index.take(order)
        self.x, self.y = xs.take(order), xy[:, 1].take(order)

    def _near(self, px: np.ndarray, py: np.ndarray, frames: np.ndarray, radius: np.ndarray, use):
        """:meth:`pairs` as ``(prediction (flat index into px), detection (its position in the sorted
        lists), row)``."""
        R, M = px.shape
        # clipped into the frame's band: the candidates stay a superset (no detection lies beyond the clip)
        # (np.maximum/np.minimum: np.clip's numbers, without its Python layers)
        key = frames[:, None] * self.band + np.minimum(np.maximum(px - self.x0, -self.span), 2.0 * self.span)
        key = key.reshape(-1)
        # dx * dx <= r * r implies |dx| <= r (1 + u); the keys' own rounding on top (math.ulp: np.spacing's number)
        reach = (radius * (1.0 + 1e-9) + 8.0 * math.ulp((len(radius) + 1) * self.band)).repeat(M)
        # the predictions searched: all, or only those ``use`` keeps (the others have no candidates)
        if use is None:
            sel = np.arange(R * M)
        else:
            sel = np.flatnonzero(use)
            key, reach = key.take(sel), reach.take(sel)
        # ndarray methods, not the np.* functions: the same calls without their dispatch (a few microseconds
        # each, on arrays of a few hundred elements)
        lo = self.key.searchsorted(key - reach, "left")
        count = self.key.searchsorted(key + reach, "right") - lo
        cand = sel.repeat(count)
        at = np.arange(len(cand)) + (lo - (count.cumsum() - count)).repeat(count)
        row = cand // M
        if len(reach) and reach.max() >= self.span:  # a window may reach a neighbouring frame's band
            keep = self.frame.take(at) == frames.take(row)
            cand, at, row = cand.compress(keep), at.compress(keep), row.compress(keep)
        dx, dy = px.reshape(-1).take(cand) - self.x.take(at), py.reshape(-1).take(cand) - self.y.take(at)
        ok = dx * dx + dy * dy <= (radius * radius).take(row)
        return cand.compress(ok), at.compress(ok), row.compress(ok)

    def pairs(self, px: np.ndarray, py: np.ndarray, frames: np.ndarray, radius: np.ndarray,
              use: np.ndarray | None = None):
        """The ``(row, prediction, detection)`` index triples with ``dx * dx + dy * dy <= radius * radius``
        (the test of the full table, operation for operation: the same pairs) for predictions ``px``,
        ``py`` (R, M) of the frames ``frames`` (R,), ``radius`` (R,); ``use`` (R, M) leaves predictions out.
        In no particular order within a prediction."""
        cand, at, row = self._near(px, py, frames, radius, use)
        return row, cand - row * px.shape[1], self.index[at]

    def unique(self, px: np.ndarray, py: np.ndarray, frames: np.ndarray, radius: np.ndarray,
               use: np.ndarray | None = None):
        """:func:`dzc.identification.matching.match_unique` (its brute-force path) of every frame:
        ``(matched (R, M) bool, det_index (R, M))``, a prediction with one detection within the radius
        that is near no other prediction; ``use`` leaves predictions out entirely. ``det_index`` is the
        matched detection where ``matched``, meaningless elsewhere (every use is masked)."""
        R, M = px.shape
        flat, at, row = self._near(px, py, frames, radius, use)
        j = self.index.take(at)
        det = row * self.n_det + j
        one = ((np.bincount(flat, minlength=R * M).take(flat) == 1)
               & (np.bincount(det, minlength=R * self.n_det).take(det) == 1))
        det_index = np.zeros(R * M, np.intp)
        det_index[flat] = j
        matched = np.zeros(R * M, bool)
        matched[flat.compress(one)] = True
        return matched.reshape(R, M), det_index.reshape(R, M)


class _Batch:
    """The frames' arrays, padded, coordinate-major: field ``XY`` (K, 2, M) and ``mag`` (K, M), detections
    ``det`` (K, 2, N), their fluxes and larger axis errors (K, N); NaN where a frame has fewer."""

    @classmethod
    def of(cls, starts, dets, fields, boxes, fluxes, errs) -> "_Batch":
        b = cls()
        dets = FrameDetections.of(dets)
        n_fld, n_det = [len(f) for f in fields], dets.n_det.tolist()
        K, M, N = len(dets), max(n_fld), dets.width
        fk, fj = slots(n_fld)
        dk, dj = dets.rows, dets.cols
        f_at, d_at = fk * (2 * M) + fj, dk * (2 * N) + dj  # x's flat positions; y's are a row further
        b.XY = _scattered(np.concatenate([f.XY for f in fields]).T, (K, 2, M), (f_at, f_at + M))
        b.mag = _scattered(np.concatenate([f.mag for f in fields])[None], (K, M), (fk * M + fj,))
        det = dets.flat
        b.det = _scattered(det.T, (K, 2, N), (d_at, d_at + N))
        d_flat = dk * N + dj
        if any(f is not None for f in fluxes):
            flux = np.concatenate([np.full(n, np.nan) if f is None else f for f, n in zip(fluxes, n_det)])
            b.flux = _scattered(flux[None], (K, N), (d_flat,))
        else:
            b.flux = _scattered((), (K, N), ())
        if any(e is not None for e in errs):  # a match's own error: the larger of its two axes'
            err = np.concatenate([np.full((n, 2), np.nan) if e is None else np.asarray(e, float).reshape(-1, 2)
                                  for e, n in zip(errs, n_det)])
            b.err = _scattered(err.max(axis=1)[None], (K, N), (d_flat,))
        else:
            b.err = _scattered((), (K, N), ())
        b.starts, b.fields, b.boxes = starts, fields, boxes
        b.n_det = dets.n_det
        b.index = dets.sorted()
        return b

    def matched_xy(self, frames: np.ndarray, det_index: np.ndarray) -> np.ndarray:
        """The detections ``det_index`` (R, M) of the frames ``frames``, (R, 2, M)."""
        N = self.det.shape[2]
        return self.det.reshape(-1).take((frames * (2 * N))[:, None, None] + _AXIS_STEP * N + det_index[:, None, :])


def _scattered(values: np.ndarray, shape: tuple, flat_positions: tuple) -> np.ndarray:
    """A NaN array of ``shape`` holding each row of ``values`` at its flat positions (padding: NaN)."""
    out = np.empty(shape)
    flat = out.reshape(-1)
    flat.fill(np.nan)  # (np.full's numbers, without its Python layer)
    for v, at in zip(values, flat_positions):
        flat[at] = v
    return out


_AXIS_STEP = np.array([0, 1])[None, :, None]
_ADJUGATE_SIGN = np.array([[1.0, -1.0], [-1.0, 1.0]])


def _apply(matrix: np.ndarray, offset: np.ndarray, XY: np.ndarray) -> np.ndarray:
    """Each frame's affine of its points: (K, 2, 2), (K, 2), (K, 2, M) -> (K, 2, M)."""
    return matrix @ XY + offset[:, :, None]


def _masked_median(values: np.ndarray, mask: np.ndarray, n: np.ndarray | None = None) -> np.ndarray:
    """Per row, the median of ``values[mask]`` (the sorting :func:`dzc.identification.solve._median`; NaN
    for an empty row); ``n``: ``mask.sum(axis=1)`` when the caller has it."""
    s = np.where(mask, values, np.inf)
    s.sort(axis=1)  # (in place: np.sort's numbers without its copy)
    n = mask.sum(axis=1) if n is None else n
    width = s.shape[1]
    half = n // 2
    # the middle elements read from the flat array (``take``: cheaper than two-array fancy indexing)
    row = np.arange(0, len(s) * width, width)
    flat = s.reshape(-1)
    hi = flat.take(row + np.minimum(half, width - 1))
    lo = flat.take(row + np.maximum(half - 1, 0))
    return np.where(n == 0, np.nan, np.where(n % 2 == 1, hi, 0.5 * (lo + hi)))


def _robust_sigma(resid: np.ndarray, m: np.ndarray) -> np.ndarray:
    """1.4826 times the median absolute deviation over both axes of the matched residuals (K, 2, M), per
    frame (the medians of both axes in one call)."""
    K, _, M = resid.shape
    n = m.sum(axis=1)
    med = _masked_median(resid.reshape(2 * K, M), m.repeat(2, axis=0), n.repeat(2)).reshape(K, 2, 1)
    return 1.4826 * _masked_median(np.abs(resid - med).reshape(K, 2 * M), np.concatenate([m, m], axis=1), 2 * n)


def _fit(XY: np.ndarray, xy: np.ndarray, m: np.ndarray):
    """Unweighted affine fits of the matched points (K, 2, M) of every frame (the closed form of
    :func:`dzc.identification.transform.fit_affine`): ``(matrix, offset, rms, ok, resid)``."""
    n = m.sum(axis=1)
    nf = np.maximum(n, 1)[:, None]
    w = m[:, None, :]
    center = np.where(w, XY, 0.0).sum(axis=2) / nf
    P = np.where(w, XY - center[:, :, None], 0.0)
    q = np.where(w, xy, 0.0)
    PT = P.swapaxes(1, 2)
    S = P @ PT  # [[sxx, sxy], [sxy, syy]]
    sxx, sxy, syy = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    spread = sxx * syy - sxy * sxy
    ok = (n >= 3) & (spread > COLLINEAR_TOLERANCE * (sxx + syy) ** 2)
    # the normal equations' solution by the adjugate: [[syy, -sxy], [-sxy, sxx]] (P^T q) / spread
    Pq = P @ q.swapaxes(1, 2)  # [[Px.x, Px.y], [Py.x, Py.y]]
    matrix = ((S[:, ::-1, ::-1] * _ADJUGATE_SIGN) @ Pq).swapaxes(1, 2)
    matrix /= np.where(ok, spread, 1.0)[:, None, None]
    offset = q.sum(axis=2) / nf - (matrix @ center[:, :, None])[:, :, 0]
    resid = xy - _apply(matrix, offset, XY)
    ss = np.where(m, (resid * resid).sum(axis=1), 0.0).sum(axis=1)
    rms = residual_rms(ss, n, AFFINE_PARAMS)
    return matrix, offset, rms, ok, resid


def fit_affine_many(XY: np.ndarray, xy: np.ndarray, mask: np.ndarray) -> list:
    """:func:`dzc.identification.transform.fit_affine` (unweighted) of many point sets at once.

    ``XY``, ``xy`` are ``(K, S, 2)``, ``mask`` ``(K, S)`` says which points each set has. Returns per set an
    :class:`AffineTransform`, or None where the fit is degenerate (fewer than 3 points, collinear):
    :func:`fit_affine` of that set says why.
    """
    matrix, offset, rms, ok, _resid = _fit(XY.swapaxes(1, 2), xy.swapaxes(1, 2), mask)
    n = mask.sum(axis=1).tolist()
    return [AffineTransform(matrix[k], offset[k], r, n[k]) if good else None
            for k, (good, r) in enumerate(zip(ok.tolist(), rms.tolist()))]


def _radius(sigma: np.ndarray, config: IdentifyConfig) -> np.ndarray:
    """:meth:`IdentifyConfig.radius_for_sigma` of every frame."""
    return np.maximum(1.0, 5.0 * _clipped_sigma(sigma, config))


def _clipped_sigma(sigma: np.ndarray, config: IdentifyConfig) -> np.ndarray:
    """``np.clip(sigma, config.centroid_sigma_px, config.max_centroid_sigma_px)`` (the same numbers, without
    np.clip's Python layers)."""
    return np.minimum(np.maximum(sigma, config.centroid_sigma_px), config.max_centroid_sigma_px)


def _passes(b: _Batch, config: IdentifyConfig):
    """:func:`dzc.identification.solve._match_and_refit` without coarse radius or re-centring, every frame:
    ``(matrix, offset, fit_rms, m, det_index, sigma, resid, failures, robust)``, ``robust`` the robust
    scatter of the last matches (:func:`_robust_sigma`, before the degrees of freedom)."""
    K = len(b.starts)
    matrix = np.array([s.matrix for s in b.starts])
    offset = np.array([s.offset for s in b.starts])
    n_start = np.array([s.n_points for s in b.starts])
    rms0 = np.array([s.rms_px for s in b.starts], float) / math.sqrt(2.0)
    sigma = np.where((n_start >= 6) & np.isfinite(rms0), rms0, config.centroid_sigma_px)
    failures: list = [None] * K
    m = np.zeros(b.mag.shape, bool)
    di = np.zeros(b.mag.shape, np.intp)
    resid = np.zeros(b.XY.shape)
    fit_rms, robust = np.full(K, np.nan), np.full(K, np.nan)
    idx = np.arange(K)  # the frames this pass matches: all, then those whose first match grew
    for step in range(2):
        # the second pass's frames taken out by ``take`` (several times cheaper than fancy indexing)
        radius = _radius(sigma if step == 0 else sigma.take(idx), config)
        XY = b.XY if step == 0 else b.XY.take(idx, axis=0)
        pred = _apply(matrix, offset, XY) if step == 0 else _apply(matrix.take(idx, axis=0),
                                                                   offset.take(idx, axis=0), XY)
        mk, dk = b.index.unique(pred[:, 0], pred[:, 1], idx, radius)
        if step == 1 and (mk == m.take(idx, axis=0)).all() and (dk == di.take(idx, axis=0))[mk].all():
            # the usual second pass: the same matches as the first, so the first's fit, scatter and
            # radius stand as they are (every step is per frame; only unmatched entries, used nowhere, differ)
            break
        nk = mk.sum(axis=1)
        mat, off, rms_k, ok, res = _fit(XY, b.matched_xy(idx, dk), mk)
        for j in np.flatnonzero((nk < 4) | ~ok):
            failures[idx[j]] = IdentificationFailure(
                f"only {nk[j]} stars match the predicted field within {radius[j]:.1f} px", IdentifyStats(),
                {"n_matched": int(nk[j])}) if nk[j] < 4 else IdentificationFailure(
                "the stars of the affine fit are collinear", IdentifyStats())
        g = (nk >= 4) & ok
        if step == 0 and g.all():  # the usual first pass: every frame fitted, its arrays taken as they are
            matrix, offset, m, di, resid, fit_rms, up, n = mat, off, mk, dk, res, rms_k, idx, nk
            robust = _robust_sigma(res, mk)
        else:
            if not g.all():
                mat, off, mk, dk, res = (a.compress(g, axis=0) for a in (mat, off, mk, dk, res))
                rms_k, nk = rms_k.compress(g), nk.compress(g)
            up = idx.compress(g)
            matrix[up], offset[up], m[up], di[up], resid[up] = mat, off, mk, dk, res
            fit_rms[up], n = rms_k, nk
            robust[up] = _robust_sigma(res, mk)
        dof = np.sqrt(n / np.maximum(n - AFFINE_PARAMS / 2, 1.0))
        measured = np.where(n >= 6, robust.take(up) * dof, rms_k / math.sqrt(2.0))
        sigma[up] = np.where(np.isfinite(measured), measured, sigma.take(up))
        idx = up.compress(n >= EXTRA_PASS_GROWTH * np.maximum(n_start.take(up), 3))
        if len(idx) == 0:
            break
    return matrix, offset, fit_rms, m, di, sigma, resid, failures, robust


def _screen(b: _Batch, resid, m, di, radius, sigma) -> np.ndarray:
    """:func:`dzc.identification.solve.screen_matches` of every frame: the matches kept (K, M); ``sigma`` is
    each frame's robust scatter of these matches (:func:`_robust_sigma`, kept from the last pass)."""
    own = SCREEN_SIGMAS * row_pick(b.err, di)
    limit = np.maximum(np.maximum(SCREEN_FLOOR_PX, SCREEN_SIGMAS * sigma)[:, None],
                       np.where(np.isfinite(own), own, 0.0))
    limit = np.minimum(limit, radius[:, None])
    keep = m & ((resid * resid).sum(axis=1) <= limit * limit)
    flux = row_pick(b.flux, di)
    good = m & (flux > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = b.mag + 2.5 * np.log10(np.where(good, flux, 1.0))
    offset = delta - _masked_median(delta, good)[:, None]
    spread = 1.4826 * _masked_median(np.abs(offset), good)
    photometric = (good.sum(axis=1) >= 6)[:, None] & good
    keep &= ~photometric | (np.abs(offset) <= np.maximum(SCREEN_MAG_FLOOR, 6.0 * spread)[:, None])
    return np.where((m.sum(axis=1) < 6)[:, None], m, keep)


def _refine_batch(b: _Batch, config: IdentifyConfig) -> list:
    """:func:`refine_solution`'s steps for the batch: passes, screening and its refit, verification."""
    matrix, offset, fit_rms, m, di, sigma, resid, failures, robust = _passes(b, config)
    radius = _radius(sigma, config)
    keep = _screen(b, resid, m, di, radius, robust)
    n_keep = keep.sum(axis=1)
    refit = (n_keep < m.sum(axis=1)) & (n_keep >= 4)
    if refit.any():  # only the frames the screening thinned (a frame or two): every fit is the frame's own
        r = np.flatnonzero(refit)
        mat, off, rms_k, ok, _res = _fit(b.XY.take(r, axis=0), b.matched_xy(r, di.take(r, axis=0)),
                                         keep.take(r, axis=0))
        m = np.where(refit[:, None], keep, m)
        upd = r[ok]
        matrix[upd], offset[upd], fit_rms[upd] = mat[ok], off[ok], rms_k[ok]
    return _verify_batch(b, config, (matrix, offset, fit_rms, m, di, sigma, radius), failures)


def _verify_batch(b: _Batch, config: IdentifyConfig, state, failures: list) -> list:
    """:func:`dzc.identification.solve._verify` of every frame not failed yet."""
    matrix, offset, fit_rms, m, di, sigma, radius = state
    K, N = len(m), b.det.shape[2]
    frames = np.arange(K)
    pred = _apply(matrix, offset, b.XY)
    lo = np.array([bx[0] for bx in b.boxes], float)
    hi = np.array([bx[1] for bx in b.boxes], float)
    inside = ((pred >= lo[:, :, None]) & (pred <= hi[:, :, None])).all(axis=1)
    n_pred = inside.sum(axis=1)
    resid = b.matched_xy(frames, di) - pred
    n = m.sum(axis=1)
    rms = residual_rms(np.where(m, (resid * resid).sum(axis=1), 0.0).sum(axis=1), n)
    sigma_used = _clipped_sigma(sigma, config)
    # far matches: every prediction on the sensor takes part, matched stars and detections excluded after
    fm, fd = b.index.unique(pred[:, 0], pred[:, 1], frames, OUTLIER_RADIUS_FACTOR * radius, inside)
    taken = np.zeros((K, N + 1), bool)  # the last column takes the unmatched
    taken.reshape(-1)[(np.where(m, di, N) + (frames * (N + 1))[:, None]).ravel()] = True
    far = fm & ~m & ~row_pick(taken, fd)
    lfa = _log10_false_alarm_many(n, n_pred, b.n_det, radius, np.maximum(hi - lo, 1.0).prod(axis=1))
    numbers = np.array([n, n_pred, rms, sigma_used, radius, fit_rms, lfa], float).T.tolist()  # (column_stack's rows)
    return _verdicts(b, config, (matrix.copy(), offset.copy(), m, di, resid, far, fd, pred), numbers, failures)


def _log10_false_alarm_many(n_matched, n_predicted, n_det, radius_px, area_px2) -> np.ndarray:
    """:func:`dzc.identification.verify.log10_false_alarm` of every frame (one trial, nothing given): the
    binomial tails at once; a frame whose tail underflows takes the scalar function's log form."""
    p = np.minimum(1.0, n_det * np.pi * radius_px**2 / area_px2)
    n = np.maximum(n_predicted, n_matched)
    k = np.maximum(n_matched, 1)
    tail = binomial_tail_many(k, np.maximum(n, k), p)  # (1.0 where p >= 1)
    with np.errstate(divide="ignore"):
        out = np.minimum(0.0, np.log10(tail) + 0.0)
    for j in np.flatnonzero((tail <= 0.0) | (n_matched <= 0)):
        out[j] = log10_false_alarm(int(n_matched[j]), int(n_predicted[j]), int(n_det[j]), float(radius_px[j]),
                                   float(area_px2[j]), 1, 0)
    return out


def _verdicts(b: _Batch, config: IdentifyConfig, arrays, numbers: list, failures: list) -> list:
    """Every frame's verdict and solution (the tests of :func:`dzc.identification.solve._verify`): the
    matched and the far stars of all frames taken out at once, each frame's its slice."""
    matrix, offset, m, di, resid, far, fd, pred = arrays
    M = m.shape[1]
    mk, pi = m.nonzero()
    at = mk * M + pi  # flat positions: ``take`` instead of fancy indexing with two index arrays
    det_index, residual = di.reshape(-1).take(at), resid.swapaxes(1, 2).reshape(-1, 2).take(at, axis=0)
    ok, oi = far.nonzero()
    od = fd.reshape(-1).take(ok * M + oi)
    outlier_residual = b.det[ok, :, od] - pred[ok, :, oi]
    m_end, o_end = m.sum(axis=1).cumsum().tolist(), far.sum(axis=1).cumsum().tolist()
    o_start = [0] + o_end[:-1]
    out = []
    for k, (n, n_pred, rms, sigma_used, radius, fit_rms, lfa) in enumerate(numbers):
        if failures[k] is not None:
            out.append(failures[k])
            continue
        n, n_pred = int(n), int(n_pred)
        diag = {"n_matched": n, "n_predicted": n_pred, "rms_px": rms, "log10_false_alarm": lfa,
                "sigma_px": sigma_used, "match_radius_px": radius}
        stats = IdentifyStats()
        failure = verdict(n, rms, sigma_used, lfa, config, stats, diag)
        if failure is not None:
            out.append(failure)
            continue
        a, z = slice(m_end[k] - n, m_end[k]), slice(o_start[k], o_end[k])
        out.append(FrameSolution(AffineTransform(matrix[k], offset[k], fit_rms, n), b.fields[k], det_index[a], pi[a],
                                 residual[a], n_pred, lfa, stats, od[z], oi[z], outlier_residual[z], sigma_used,
                                 radius))
    return out
