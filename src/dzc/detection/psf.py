"""The frame's PSF, measured from its brightest clean stars: width, ellipticity, trail.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).

Each bright candidate (unsaturated peak, well above the noise, away from the
border) gets *adaptive moments*: the background-subtracted stamp is weighted
by an elliptical Gaussian window of covariance ``M`` centred on the current
centroid; for a Gaussian of covariance ``C`` the windowed covariance is
``W = (C^-1 + M^-1)^-1``, so ``C = (W^-1 - M^-1)^-1`` and the window is set to
``M = C`` for the next iteration.  ``C`` is the pixel-level second-moment
matrix (pixel box included: about ``sigma^2 + 1/12`` for a Gaussian); for a
trail of length ``L`` it adds ``L^2 / 12`` along the trail.

Hot pixels and cosmic rays have a minor axis of (almost) zero: candidates
with ``minor < MIN_STAR_MINOR_PX`` are not stars.  Of the rest, the candidate
whose axes (and direction, when elongated) agree within ``CONSENSUS_TOL`` with
the most others defines the group of PSF stars (tracks and hits differ in
length and direction); the PSF is the element-wise median of their ``C``, or,
when that is elongated, the median of their axes and doubled angles (an
element-wise median of thin tilted ellipses is not one of them).  With fewer than
``MIN_PSF_STARS`` stars the PSF falls back to the hint (or a circular
Gaussian of :data:`DEFAULT_SIGMA_PX`).

The PSF stars' neighbour ratios (mean of opposite neighbours / peak, the
lower of the two orthogonal and of the two diagonal pairs, see
:func:`dzc.detection.shapes.pair_neighbour_level`) set the hot-pixel test: an
artefact is a peak much sharper than *this* PSF.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .shapes import BOX_OFFSETS, pair_neighbour_level, ring_sum, stamps_at
from .stats import median, nanpercentile, row_runs

__all__ = ["DEFAULT_SIGMA_PX", "PsfModel", "adaptive_moments", "measure_psf"]

DEFAULT_SIGMA_PX = 1.7
#: At most this many of the brightest candidates are measured.
MAX_PSF_CANDIDATES = 80
#: Peak significance (noise units) of a PSF star.
MIN_PSF_PEAK_SIGMA = 15.0
MIN_PSF_STARS = 3
#: The 8 neighbours of a PSF star's peak hold this many noise sigmas of light at least.
MIN_RING_SIGMA = 8.0
#: Stars have a minor-axis moment sigma above this (px); a hot pixel ~0, a 1-px track ~0.1.
MIN_STAR_MINOR_PX = 0.3
CONSENSUS_TOL = 0.35
#: Elongated PSFs: a star's major axis is within this of the median direction.
MAX_ANGLE_OFF_RAD = np.deg2rad(20.0)
#: Half-size of the measurement stamps (px): holds a 20 px trail of a sigma 4 px star.
PSF_STAMP_HALF_PX = 20
ADAPTIVE_ITERATIONS = 6
#: Axis ratio above which the PSF is treated as elongated (trail / strong ellipticity).
ELONGATED_RATIO = 1.4
#: Low percentile of the PSF stars' neighbour ratios (the sharpest phase of a real star).
RATIO_PERCENTILE = 10.0
_MIN_EIG_PX2 = 0.02
#: Smallest window variance (px^2) of the adaptive moments.
MIN_WINDOW_PX2 = 1.0


@dataclass(frozen=True)
class PsfModel:
    """Second moments and sharpness of the frame's PSF.

    Attributes
    ----------
    cov_px2 : (2, 2) pixel-level second-moment matrix (x, y).
    major_px, minor_px : square roots of its eigenvalues.
    theta_rad : major-axis angle from +x toward +y.
    n_stars : stars it was measured from (0: the hint or default).
    orth_ratio, diag_ratio : low percentile of the stars' neighbour ratios.
    ring_ratio : low percentile of the sum of the 8 neighbours over the peak.
    """

    cov_px2: np.ndarray
    major_px: float
    minor_px: float
    theta_rad: float
    n_stars: int
    orth_ratio: float
    diag_ratio: float
    ring_ratio: float

    @classmethod
    def circular(cls, sigma_px: float) -> "PsfModel":
        """A circular Gaussian of ``sigma_px`` (neighbour ratios of a centred pixel-integrated one)."""
        from .special import erf

        var = sigma_px**2 + 1.0 / 12.0
        c = lambda a, b: 0.5 * (erf(b / (np.sqrt(2) * sigma_px)) - erf(a / (np.sqrt(2) * sigma_px)))  # noqa: E731
        r = c(0.5, 1.5) / c(-0.5, 0.5)
        return cls(np.eye(2) * var, float(np.sqrt(var)), float(np.sqrt(var)), 0.0, 0, float(r), float(r * r),
                   float(4 * r + 4 * r * r))

    @property
    def ratios(self) -> tuple[float, float, float]:
        """(orth, diag, ring) neighbour ratios for :func:`dzc.detection.shapes.sharp_peaks`."""
        return self.orth_ratio, self.diag_ratio, self.ring_ratio

    @property
    def sigma_px(self) -> float:
        """Circular-equivalent Gaussian sigma, pixel box removed."""
        return float(np.sqrt(max(self.major_px * self.minor_px - 1.0 / 12.0, 0.09)))

    @property
    def elongation(self) -> float:
        return self.major_px / max(self.minor_px, 1e-6)

    @property
    def elongated(self) -> bool:
        return self.elongation > ELONGATED_RATIO

    @property
    def trail_px(self) -> float:
        """Trail length implied by the excess of the major over the minor axis (0 when round)."""
        return float(np.sqrt(max(12.0 * (self.major_px**2 - self.minor_px**2), 0.0))) if self.elongated else 0.0

    @property
    def inv_cov(self) -> np.ndarray:
        return np.linalg.inv(self.cov_px2)


def _sym(c: np.ndarray) -> np.ndarray:
    """(3, ...) rows a, b, d of symmetric (..., 2, 2) matrices [[a, b], [b, d]] (b: the lower element)."""
    return np.stack([c[..., 0, 0], c[..., 1, 0], c[..., 1, 1]])


def _mat(s: np.ndarray) -> np.ndarray:
    """The (..., 2, 2) matrices of :func:`_sym` rows."""
    out = np.empty(s.shape[1:] + (2, 2), dtype=s.dtype)
    out[..., 0, 0], out[..., 1, 1] = s[0], s[2]
    out[..., 0, 1] = out[..., 1, 0] = s[1]
    return out


_PLUS_MINUS = np.array([1.0, -1.0])


def _eig_clip_sym(s: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Symmetric 2x2 matrices given as :func:`_sym` rows (the form the moment loop keeps: each step
    is one numpy call for all three elements) with eigenvalues clipped to [lo, hi] (a NaN eigenvalue
    as ``lo``).

    In closed form (``np.linalg.eigh`` per batch of 2x2 matrices costs mostly its call): with the
    eigenvalues ``w1 >= w2`` and their clipped ``v1, v2``, the result is ``k C + (v2 - k w2) I`` with
    ``k = (v1 - v2) / (w1 - w2)``, the same projectors; ``k`` lies in [0, 1] (the clip is monotone and
    shrinks differences), so near-equal eigenvalues are stable, and ``C = w I`` when they are equal.
    The lower off-diagonal element is used, as ``eigh`` does.
    """
    a, b, d = s
    half_tr = 0.5 * (a + d)
    disc = np.hypot(0.5 * (a - d), b)
    # both eigenvalues in one array (half_tr + (-disc) is half_tr - disc), clipped at once
    w = half_tr + np.multiply.outer(_PLUS_MINUS, disc)
    v = np.fmin(np.fmax(w, lo), hi)  # fmax: a NaN eigenvalue becomes lo
    # k = (v1 - v2) / (2 disc) where disc > 0, else 1 (dividing only there: no warning to silence)
    k = np.divide(v[0] - v[1], 2.0 * disc, out=np.ones(np.shape(disc)), where=disc > 0)
    shift = v[1] - k * w[1]
    out = k * s
    out[0] += shift
    out[2] += shift
    return out


def _inv_sym(s: np.ndarray) -> np.ndarray:
    """Inverse in closed form of symmetric 2x2 matrices given as :func:`_sym` rows (those of
    :func:`adaptive_moments` are clipped positive definite; ``-b / det`` is ``-(b / det)`` exactly)."""
    out = s[::-1] / (s[0] * s[2] - s[1] * s[1])
    np.negative(out[1], out=out[1])
    return out


def adaptive_moments(
    d: np.ndarray, good: np.ndarray, origin: np.ndarray, xy0: np.ndarray, cov0: np.ndarray, n_iter: int = ADAPTIVE_ITERATIONS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Adaptive moments of (B, S, S) background-subtracted stamps.

    Parameters
    ----------
    d, good : stamps and their usable-pixel mask.
    origin : (B, 2) absolute (x, y) of stamp pixel [0, 0].
    xy0 : (B, 2) start centres; cov0 : (B, 2, 2) or (2, 2) start windows.

    Returns
    -------
    (xy, cov, flux) : (B, 2) centroids, (B, 2, 2) deconvolved covariances,
    (B,) windowed sums.
    """
    b, h, w = d.shape
    xs = origin[:, 0:1] + np.arange(w)[None, :]
    ys = origin[:, 1:2] + np.arange(h)[None, :]
    xy = np.asarray(xy0, float).copy()
    lim = (0.25 * min(h, w)) ** 2
    # the symmetric matrices as (3, B) rows a, b, d throughout (see _sym)
    m = _eig_clip_sym(_sym(np.broadcast_to(np.asarray(cov0, float), (b, 2, 2))), MIN_WINDOW_PX2, lim)
    c = m
    dg = np.where(good, d, 0.0)
    order = None  # the stars' order in the loop, when changed
    for it in range(n_iter):
        inv_m = _inv_sym(m)  # the window's inverse, shared by the windowed step and the deconvolution
        wc, s0, xy, small = _windowed_cropped(dg, xs, ys, xy, m, inv_m)
        with np.errstate(invalid="ignore", divide="ignore"):
            prec = _inv_sym(_eig_clip_sym(wc, _MIN_EIG_PX2 * 0.5, lim)) - inv_m
            c = _inv_sym(_eig_clip_sym(prec, 1.0 / lim, 1.0 / (_MIN_EIG_PX2 * 0.5)))
        c = _eig_clip_sym(c, _MIN_EIG_PX2, lim)
        # a window narrower than ~1 px sees only the peak pixel: keep it at least that wide
        m = _eig_clip_sym(c, MIN_WINDOW_PX2, lim)
        if it == 0 and it + 1 < n_iter and not small[: int(small.sum())].all():
            # the stars of the smaller windows first, as the groups usually stay: every star's values
            # are its own, and the groups' crops are then slices of the stamps, not gathered copies
            order = np.argsort(~small, kind="stable")
            dg, xs, ys, xy, m, c, s0 = dg[order], xs[order], ys[order], xy[order], m[:, order], c[:, order], s0[order]
    if order is not None:
        back = np.argsort(order)
        xy, c, s0 = xy[back], c[:, back], s0[back]
    return xy, _mat(c), s0


#: Window exponents are clipped at this (:func:`_windowed_sym`): beyond it a pixel's weight is a constant 1e-11.
_MAX_WINDOW_Q = 50.0


def _window_boxes(xs, ys, xy, m) -> np.ndarray:
    """(B, 4) rows y0, y1 and columns x0, x1 of each stamp (pixel coordinates ``xs`` (B, W), ``ys``
    (B, H)) that hold its star's window (:func:`_sym` rows ``m``) out to the clip of the exponent
    (``sqrt(_MAX_WINDOW_Q)`` window sigmas along the major axis); the whole stamp where the window
    is not finite."""
    h, w = ys.shape[1], xs.shape[1]
    a, b, d = m
    with np.errstate(invalid="ignore"):
        r = np.sqrt(_MAX_WINDOW_Q * (0.5 * (a + d) + np.hypot(0.5 * (a - d), b)))  # the major axis
    fx, fy = xy[:, 0] - xs[:, 0], xy[:, 1] - ys[:, 0]  # the centres in stamp pixels
    ok = np.isfinite(r) & np.isfinite(fx) & np.isfinite(fy)
    if not ok.all():
        r, fx, fy = np.where(ok, r, 0.0), np.where(ok, fx, 0.0), np.where(ok, fy, 0.0)
    box = np.empty((r.size, 4))
    np.floor(fy - r, out=box[:, 0])
    np.ceil(fy + r, out=box[:, 1])
    box[:, 1] += 1
    np.floor(fx - r, out=box[:, 2])
    np.ceil(fx + r, out=box[:, 3])
    box[:, 3] += 1
    # np.clip's values (all finite here), without its wrapper's cost
    box = np.minimum(np.maximum(box, 0.0), np.array([h - 1.0, h, w - 1.0, w])).astype(np.int64)
    if not ok.all():
        box[~ok] = (0, h, 0, w)
    return box


def _windowed_cropped(dg, xs, ys, xy, m, inv_m):
    """:func:`_windowed_sym`'s ``(wc, s0, new xy)`` on the part of the stamps that the windows reach
    (:func:`_window_boxes`), and the group of each star (True: the smaller windows).

    The pixels beyond the crop, weighted by exp(-25) ~ 1e-11, change the moments by less than that
    fraction, and a stamp sized for a trail is ~3 times a round star's window.  The stars go in two
    groups (the three quarters with the smallest windows, the rest) so that one broad window does
    not widen the crop of all; a group of consecutive stars is a slice (no gathered copy).  Windows
    ``m``, their inverses ``inv_m`` and the moments ``wc`` as :func:`_sym` rows."""
    if len(xy) == 0:
        return np.empty_like(m), np.empty(0), np.empty_like(xy), np.zeros(0, dtype=bool)
    box = _window_boxes(xs, ys, xy, m)
    area = (box[:, 1] - box[:, 0]) * (box[:, 3] - box[:, 2])
    small = area <= np.sort(area)[(3 * (len(area) - 1)) // 4]
    n_small = int(small.sum())
    if n_small == small.size:  # one group
        lo, hi = box.min(axis=0), box.max(axis=0)
        sy, sx = slice(lo[0], hi[1]), slice(lo[2], hi[3])
        return (*_windowed_sym(dg[:, sy, sx], xs[:, sx], ys[:, sy], xy, m, inv_m)[1:], small)
    wc, s0, new = np.empty_like(m), np.empty(len(xy)), np.empty_like(xy)
    groups = (slice(0, n_small), slice(n_small, None)) if small[:n_small].all() else (
        np.flatnonzero(small), np.flatnonzero(~small))
    for group in groups:
        lo, hi = box[group].min(axis=0), box[group].max(axis=0)
        sy, sx = slice(lo[0], hi[1]), slice(lo[2], hi[3])
        _, wc[:, group], s0[group], new[group] = _windowed_sym(dg[group, sy, sx], xs[group, sx], ys[group, sy],
                                                               xy[group], m[:, group], inv_m[:, group])
    return wc, s0, new, small


def _windowed_sym(dg, xs, ys, xy, m, inv):
    """One windowed-moment step: window ``m`` (:func:`_sym` rows, inverse ``inv``) at xy; returns the
    weighted stamps, the moments (:func:`_sym` rows), the windowed sums and the new centroids."""
    dx = xs - xy[:, 0:1]
    dy = ys - xy[:, 1:2]
    # the exponent -q/2 from its (B, 1, W) and (B, H, 1) parts (the factor 1/2 is exact in binary), so
    # only three operations run over the (B, H, W) stamps before the clip
    qx = (-0.5 * inv[0, :, None] * dx**2)[:, None, :]
    qxy = (-inv[1, :, None] * dx)[:, None, :]
    qy = (-0.5 * inv[2, :, None] * dy**2)[:, :, None]
    e = qxy * dy[:, :, None]
    e += qx
    e += qy
    wgt = np.exp(np.maximum(e, -0.5 * _MAX_WINDOW_Q, out=e), out=e)
    wgt *= dg
    # the moments from the window's row and column sums (two passes over the stamps, not five)
    col, row = wgt.sum(axis=1), wgt.sum(axis=2)
    wc = np.empty((3, len(xy)))
    new = np.empty_like(xy)
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = col.sum(axis=1)
        mx = (col * dx).sum(axis=1) / s0
        my = (row * dy).sum(axis=1) / s0
        ex, ey = dx - mx[:, None], dy - my[:, None]
        wc[0] = (col * ex * ex).sum(axis=1) / s0
        wc[1] = ((wgt @ ex[:, :, None])[:, :, 0] * ey).sum(axis=1) / s0
        wc[2] = (row * ey * ey).sum(axis=1) / s0
    new[:, 0] = xy[:, 0] + mx
    new[:, 1] = xy[:, 1] + my
    ok = np.isfinite(new).all(axis=1) & (s0 > 0)
    if not ok.all():
        new[~ok] = xy[~ok]
        wc[:, ~ok] = m[:, ~ok]
    return wgt, wc, s0, new


def _stamps(img, grid, xs, ys, half, saturation_adu):
    """(B, S, S) background-subtracted stamps around integer (xs, ys), usable-pixel masks and origins.

    All stamps in one gather; the background of all of them as one stacked product of the grid's
    row and column weights, the same products :meth:`FullResolutionGrid.level` makes per stamp."""
    size = 2 * half + 1
    origin = np.column_stack([xs - half, ys - half])
    rows = (ys - half)[:, None] + np.arange(size)
    cols = (xs - half)[:, None] + np.arange(size)
    raw = stamps_at(img, xs - half, ys - half, (size, size)).astype(float)
    d = raw - grid.levels(rows, cols)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(raw) & (raw < saturation_adu)
    return d, good, origin


def _select(img, grid, cands, saturation_adu, half):
    """Indices of candidates bright enough, unsaturated and far enough from the border."""
    h, w = img.shape
    x, y = cands.x_px, cands.y_px
    inside = (x >= half) & (x < w - half) & (y >= half) & (y < h - half)
    sig = grid.sigma_points(np.clip(x, 0, w - 1), np.clip(y, 0, h - 1))
    with np.errstate(invalid="ignore"):
        bright = (cands.height_adu > MIN_PSF_PEAK_SIGMA * sig) & (img[np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)] < saturation_adu)
    # light around the peak: a hot pixel has none (a real star, however sharp, has some)
    xc, yc = np.clip(x, 1, w - 2), np.clip(y, 1, h - 2)
    with np.errstate(invalid="ignore"):
        lit = ring_sum(img, xc, yc, grid.level_points(xc, yc)) > MIN_RING_SIGMA * np.sqrt(8.0) * sig
    idx = np.flatnonzero(inside & bright & lit)
    return idx[np.argsort(-cands.height_adu[idx], kind="stable")[:MAX_PSF_CANDIDATES]]


def _brightest_near(img, xs, ys):
    """Brightest pixel of the 3x3 box around each (xs, ys) (all inside the frame)."""
    off = BOX_OFFSETS  # row by row: argmax takes the first brightest
    vals = img[ys[:, None] + off[:, 0], xs[:, None] + off[:, 1]]  # (N, 9) in one gather
    best = np.argmax(np.nan_to_num(vals, nan=-np.inf), axis=1)
    return xs + off[best, 1], ys + off[best, 0]


def _axes(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Major / minor sigma and major-axis angle of (N, 2, 2) covariances."""
    w, v = np.linalg.eigh(cov)
    ev = np.sqrt(np.clip(w, 0.0, None))
    return ev[:, 1], ev[:, 0], np.arctan2(v[:, 1, 1], v[:, 0, 1])


def _from_axes(major: float, minor: float, theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return rot @ np.diag([major**2, minor**2]) @ rot.T


def _agree_matrix(major, minor, theta) -> np.ndarray:
    """Row i: which moments agree with candidate ``i``'s (axes within CONSENSUS_TOL, direction when
    elongated), as one (N, N) array."""
    dtheta = np.abs(np.angle(np.exp(2j * (theta[None, :] - theta[:, None])))) / 2.0
    round_i = (major / np.maximum(minor, 1e-6) < ELONGATED_RATIO)[:, None]
    return ((np.abs(major[None, :] / major[:, None] - 1.0) < CONSENSUS_TOL)
            & (np.abs(minor[None, :] / minor[:, None] - 1.0) < CONSENSUS_TOL) & (round_i | (dtheta < MAX_ANGLE_OFF_RAD)))


def _consensus(cov: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """Median PSF covariance of the largest group of agreeing star-like moments, and that group.

    Stars share one PSF; cosmic-ray tracks and L-shaped hits differ in length and direction, so the
    candidate agreeing with most others is a star.  The median is taken of the axes and of the
    doubled angle (an element-wise median of thin tilted ellipses is not one of them).
    """
    major, minor, theta = _axes(cov)
    star = np.flatnonzero(minor >= MIN_STAR_MINOR_PX)
    keep = np.zeros(len(cov), dtype=bool)
    if star.size < MIN_PSF_STARS:
        return None, keep
    agree = _agree_matrix(major[star], minor[star], theta[star])
    best = int(np.argmax(agree.sum(axis=1)))  # first of the most agreed: the brightest (candidates come brightest first)
    keep[star[agree[best]]] = True
    med = median(cov[keep], axis=0)
    ma, mb, _ = _axes(med[None])
    if ma[0] < ELONGATED_RATIO * mb[0]:  # round: the pixel-phase scatter of the axes averages out
        return med, keep
    a, b = float(median(major[keep])), float(median(minor[keep]))
    t = 0.5 * float(np.arctan2(median(np.sin(2 * theta[keep])), median(np.cos(2 * theta[keep]))))
    return _from_axes(a, b, t), keep


def _first_of_each(keys: np.ndarray) -> np.ndarray:
    """Sorted indices of the first of each distinct row of (N, 2) integer ``keys``: the indices
    ``np.unique(keys, axis=0, return_index=True)`` gives, sorted (a stable sort by both columns, the
    first of each run of equal rows)."""
    order, first = row_runs(keys)
    return np.sort(order[first])


def measure_psf(img, grid, cands, saturation_adu: float, hint_sigma_px: float | None) -> PsfModel:
    """The frame's PSF from its brightest clean candidates (see the module docstring).

    Falls back to a circular Gaussian of ``hint_sigma_px`` (or
    :data:`DEFAULT_SIGMA_PX`) when fewer than ``MIN_PSF_STARS`` stars qualify.
    """
    sigma0 = DEFAULT_SIGMA_PX if hint_sigma_px is None else float(hint_sigma_px)
    half = max(PSF_STAMP_HALF_PX, int(np.ceil(5 * sigma0)))
    idx = _select(img, grid, cands, saturation_adu, half)
    if idx.size < MIN_PSF_STARS:
        return PsfModel.circular(sigma0)
    xs, ys = cands.x_px[idx], cands.y_px[idx]
    d, good, origin = _stamps(img, grid, xs, ys, half, saturation_adu)
    xy, cov, _ = adaptive_moments(d, good, origin, np.column_stack([xs, ys]).astype(float), np.eye(2) * (sigma0**2 + 1 / 12))
    # the peaks of one trail converge to one centroid: keep one of each
    first = _first_of_each(np.round(xy / 2.0).astype(np.int64))
    med, keep = _consensus(cov[first])
    if med is None or keep.sum() < MIN_PSF_STARS:
        return PsfModel.circular(sigma0)
    sel = first[keep]
    xp, yp = _brightest_near(img, xs[sel], ys[sel])
    lvl = grid.level_points(xp, yp)
    orth, diag = pair_neighbour_level(img, xp, yp, lvl)
    peak = img[yp, xp] - lvl
    ring = ring_sum(img, xp, yp, lvl)
    ev, vec = np.linalg.eigh(med)
    return PsfModel(
        cov_px2=med,
        major_px=float(np.sqrt(ev[1])),
        minor_px=float(np.sqrt(max(ev[0], _MIN_EIG_PX2))),
        theta_rad=float(np.arctan2(vec[1, 1], vec[0, 1])),
        n_stars=int(keep.sum()),
        orth_ratio=float(nanpercentile(orth / peak, RATIO_PERCENTILE)),
        diag_ratio=float(nanpercentile(diag / peak, RATIO_PERCENTILE)),
        ring_ratio=float(nanpercentile(ring / peak, RATIO_PERCENTILE)),
    )
