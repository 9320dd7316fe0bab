"""Shape tests: reject hot pixels, cosmic rays and streaks; saturation and edge flags.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).

Before fitting, every candidate's brightest pixel is compared with its
neighbours (:func:`sharp_peaks`): with ``n`` the smaller of the mean of its
left/right and of its up/down neighbours, a significant peak (> 8 noise) with
``n`` below ``0.45`` of it, or the diagonal analogue below ``0.45**2``, cannot
be a star of sigma >~0.7 px (a centred pixel-integrated Gaussian of sigma
0.7 px has 0.42 / 0.18, 1.7 px has 0.84 / 0.71; a hot pixel, a 1-3 pixel hit
and a 1-px wide track in any direction ~0 in one of them).  Such candidates are
rejected and their bright pixels masked for the fits of their neighbours
(:func:`artefact_mask`).

Tests on one fitted star (its own model plus the fit residual, so that
neighbours fitted jointly do not disturb it):

* sharp (hot pixel, cosmic-ray hit): fitted PSF sigma below ``sharp_sigma_px``
  (default 0.7 px), or the minor axis of the windowed second moments below
  ``thin_sigma_px`` (default 0.5 px; a 1-px wide track has ~0.3 px, a star of
  sigma 1.7 px ~1.2 px).  A saturated candidate whose saturated core has at
  most 3 pixels and whose ring of neighbours is below ``0.3`` of the
  saturated height is a saturated hot pixel / hit (sharp) too.
* streak: windowed second moments with axis ratio ``sqrt(l1 / l2)`` above
  ``max_elongation`` (default 2.5), or a saturated core that is a thin line.

The windowed moments use a Gaussian window of the fitted sigma (at least
1 px) centred on the fitted position, on background-subtracted values; they
are only trusted for fits with SNR >= 10.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .segment import connected_component

__all__ = [
    "ArtefactLimits",
    "SaturatedCores",
    "ShapeLimits",
    "artefact_mask",
    "classify_shapes",
    "light_beside_artefacts",
    "pair_neighbour_level",
    "ring_sum",
    "saturated_core",
    "saturated_core_shape",
    "sharp_peaks",
    "windowed_moments",
]


def _clip_index(a, lo, hi):
    """``np.clip`` of integer pixel indices (the same values; ``np.clip``'s wrapper costs several
    times the two ufuncs on the small arrays here)."""
    return np.minimum(np.maximum(a, lo), hi)


#: The 3x3 box's (dy, dx), row by row (:func:`sharp_peaks` and the PSF's brightest-pixel search take
#: the first brightest of them).
BOX_OFFSETS = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)])


#: A peak is sharper than the PSF when a neighbour level is below this fraction of the PSF's.
PSF_SHORTFALL = 0.5
#: ... and below it by more than this many noise sigmas of a neighbour-pair mean.
SHORTFALL_NOISE = 3.0
#: The 8-neighbour sum (4x less noisy than a pair): a real star falls below the limit
#: only ~3 sigma below its expected ring, at the PSF's sharpest phase.
RING_SHORTFALL_NOISE = 1.0


def stamps_at(image: np.ndarray, x0_px: np.ndarray, y0_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(B, H, W) copies of ``image[y0 : y0 + H, x0 : x0 + W]``, rows and columns outside the frame
    repeating its nearest edge (padding the caller masks).

    Stamps inside the frame come from a sliding-window view (a block copy each, several times
    faster than a gather by index arrays); the others by clipped indices.
    """
    hh, ww = shape
    h, w = image.shape
    x0, y0 = np.asarray(x0_px, dtype=np.int64), np.asarray(y0_px, dtype=np.int64)
    within = (y0 >= 0) & (x0 >= 0) & (y0 + hh <= h) & (x0 + ww <= w)
    if within.all():
        return sliding_window_view(image, (hh, ww))[y0, x0]
    out = np.empty((x0.size, hh, ww), dtype=image.dtype)
    if within.any():
        out[within] = sliding_window_view(image, (hh, ww))[y0[within], x0[within]]
    rest = ~within
    rows = _clip_index(y0[rest, None] + np.arange(hh), 0, h - 1)
    cols = _clip_index(x0[rest, None] + np.arange(ww), 0, w - 1)
    out[rest] = image[rows[:, :, None], cols[:, None, :]]
    return out


def windowed_moments(
    stamp: np.ndarray, weight: np.ndarray, xs: np.ndarray, ys: np.ndarray, xc: np.ndarray, yc: np.ndarray, sigma_w: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussian-windowed second moments of (B, H, W) stamps.

    Parameters
    ----------
    stamp, weight : (B, H, W) arrays
    xs, ys : (B, W), (B, H) absolute pixel coordinates of the stamp columns/rows
    xc, yc, sigma_w : (B,) window centre and sigma

    Returns
    -------
    (major, minor, sum_w, theta) : (B,) arrays
        Square roots of the eigenvalues of the moment matrix (px), the
        windowed flux and the major-axis angle (rad, from +x toward +y).
    """
    dx = xs - xc[:, None]
    dy = ys - yc[:, None]
    gw = np.exp(-0.5 * (dx / sigma_w[:, None]) ** 2)[:, None, :] * np.exp(-0.5 * (dy / sigma_w[:, None]) ** 2)[:, :, None]
    f = gw * weight * stamp
    s0 = f.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        ixx = np.einsum("bhw,bw->b", f, dx * dx) / s0
        iyy = np.einsum("bhw,bh->b", f, dy * dy) / s0
        ixy = np.einsum("bhw,bh,bw->b", f, dy, dx) / s0
        tr = 0.5 * (ixx + iyy)
        disc = np.sqrt(np.maximum(0.25 * (ixx - iyy) ** 2 + ixy**2, 0.0))
        l1 = tr + disc
        l2 = tr - disc
        theta = 0.5 * np.arctan2(2.0 * ixy, ixx - iyy)
    return np.sqrt(np.maximum(l1, 0.0)), np.sqrt(np.maximum(l2, 0.0)), s0, theta


def saturated_core(image: np.ndarray, x_px: int, y_px: int, saturation_adu: float, radius_px: int = 25):
    """Saturated pixels connected to (x_px, y_px) within a box of ``radius_px``.

    Returns ``(xs, ys)`` absolute integer coordinates (empty if the pixel
    itself is not saturated).
    """
    h, w = image.shape
    y0, x0 = max(y_px - radius_px, 0), max(x_px - radius_px, 0)
    with np.errstate(invalid="ignore"):
        sat = image[y0 : y_px + radius_px + 1, x0 : x_px + radius_px + 1] >= saturation_adu
    if not sat[y_px - y0, x_px - x0]:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    yy, xx = np.nonzero(connected_component(sat, (y_px - y0, x_px - x0)))
    return xx + x0, yy + y0


def _dilate3x3(mask: np.ndarray) -> np.ndarray:
    """Binary dilation by the 3x3 square (pixels beyond the border unset), as two 3-pixel passes."""
    rows = mask.copy()
    rows[1:] |= mask[:-1]
    rows[:-1] |= mask[1:]
    out = rows.copy()
    out[:, 1:] |= rows[:, :-1]
    out[:, :-1] |= rows[:, 1:]
    return out


def saturated_core_shape(raw: np.ndarray, peak_yx: tuple[int, int], saturation_adu: float, background_adu: float) -> tuple[int, float, float]:
    """Saturated core connected to ``peak_yx`` in a raw stamp.

    Returns
    -------
    (n_pixels, ring_ratio, elongation)
        Number of saturated pixels, mean of the ring of pixels around the
        core relative to the saturated height ``saturation - background``, and
        the axis ratio of the core's pixel distribution.
    """
    sat = raw >= saturation_adu
    if not sat[peak_yx]:
        near = np.argwhere(sat)
        if near.size == 0:
            return 0, 1.0, 1.0
        d2 = ((near - np.asarray(peak_yx)) ** 2).sum(axis=1)
        peak_yx = tuple(near[np.argmin(d2)])
    core = connected_component(sat, tuple(int(v) for v in peak_yx))
    n = int(core.sum())
    ring = _dilate3x3(core) & ~core & np.isfinite(raw)
    height = max(saturation_adu - background_adu, 1e-9)
    ring_ratio = float((np.mean(raw[ring]) - background_adu) / height) if ring.any() else 1.0
    yy, xx = np.nonzero(core)
    if n >= 2:
        cov = np.cov(np.vstack([xx, yy]).astype(float), bias=True) + np.eye(2) / 12.0
        ev = np.linalg.eigvalsh(cov)
        elong = float(np.sqrt(ev[1] / ev[0]))
    else:
        elong = 1.0
    return n, ring_ratio, elong


@dataclass(frozen=True)
class ShapeLimits:
    """Limits of :func:`classify_shapes` (see the module docstring).

    Attributes
    ----------
    sharp_sigma_px : fitted sigma below this: sharp.
    thin_sigma_px : windowed minor axis below this: sharp.
    max_elongation : windowed axis ratio above this: streak.
    sat_ring_limit : a saturated core of <= 3 pixels whose ring is below this fraction of the
        saturated height is a saturated hot pixel (the detector sets it from the measured PSF: an
        undersampled star has a faint ring).
    """

    sharp_sigma_px: float = 0.7
    thin_sigma_px: float = 0.5
    max_elongation: float = 2.5
    sat_ring_limit: float = 0.3


@dataclass(frozen=True)
class SaturatedCores:
    """Shape of each candidate's saturated core (:func:`saturated_core_shape`), (N,) arrays."""

    npix: np.ndarray
    ring_ratio: np.ndarray
    elongation: np.ndarray


#: A saturated core of at most this many pixels may be a saturated hot pixel / hit ...
_SMALL_CORE_NPIX = 3
#: ... and a larger one more elongated than this is a saturated streak.
_LINE_CORE_ELONGATION = 3.0


def classify_shapes(
    sigma_fit_px: np.ndarray,
    major_px: np.ndarray,
    minor_px: np.ndarray,
    significant: np.ndarray,
    saturated: np.ndarray,
    cores: SaturatedCores,
    limits: ShapeLimits = ShapeLimits(),
) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (sharp, streak) arrays for fitted candidates (see module docstring).

    ``significant`` marks the fits whose windowed moments are trusted; ``cores`` is used for the
    ``saturated`` ones.
    """
    sharp = np.zeros(sigma_fit_px.shape, dtype=bool)
    streak = np.zeros_like(sharp)
    uns = ~saturated
    with np.errstate(invalid="ignore", divide="ignore"):
        elong = major_px / np.maximum(minor_px, 1e-3)
    mom = uns & significant & np.isfinite(elong)
    streak |= mom & (elong > limits.max_elongation)
    sharp |= uns & (sigma_fit_px < limits.sharp_sigma_px)
    sharp |= mom & (minor_px < limits.thin_sigma_px) & ~streak
    # saturated candidates: judge the saturated core itself
    small = saturated & (cores.npix <= _SMALL_CORE_NPIX) & (cores.ring_ratio < limits.sat_ring_limit)
    line = saturated & (cores.npix > _SMALL_CORE_NPIX) & (cores.elongation > _LINE_CORE_ELONGATION)
    sharp |= small
    streak |= line & ~small
    sharp &= ~streak
    return sharp, streak


def sharp_peaks(
    image: np.ndarray,
    level_adu: np.ndarray,
    sigma_adu: np.ndarray,
    x_px: np.ndarray,
    y_px: np.ndarray,
    *,
    min_significance: float = 8.0,
    max_neighbour_ratio: float = 0.45,
    psf_ratios: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pre-fit sharpness test at candidate peaks (vectorised).

    Parameters
    ----------
    image : (H, W) frame.
    level_adu, sigma_adu : (N,) background and noise at the candidates.
    x_px, y_px : (N,) integer candidate positions; the brightest pixel of the
        3x3 box around each is tested.
    psf_ratios : (orth, diag, ring), optional
        The measured PSF's neighbour ratios (its sharpest stars).  When given, a
        peak is sharp if an orthogonal or diagonal neighbour level, or the sum
        of all 8 neighbours, falls below ``PSF_SHORTFALL`` of what the PSF
        gives, by more than ``SHORTFALL_NOISE`` noise of that pair mean / sum
        (so a faint star of an undersampled PSF is not judged on noise); otherwise ``max_neighbour_ratio`` (orthogonal) and its
        square (diagonal) are the fixed limits.

    Returns
    -------
    (sharp, x_peak, y_peak)
        Boolean array and the (int) brightest-pixel positions.
    """
    h, w = image.shape
    offs = BOX_OFFSETS
    yy = _clip_index(y_px[:, None] + offs[None, :, 0], 0, h - 1)
    xx = _clip_index(x_px[:, None] + offs[None, :, 1], 0, w - 1)
    vals = image[yy, xx]
    best = np.argmax(np.where(np.isfinite(vals), vals, -np.inf), axis=1)
    yp = yy[np.arange(len(best)), best]
    xp = xx[np.arange(len(best)), best]
    peak = image[yp, xp] - level_adu
    orth, diag = pair_neighbour_level(image, xp, yp, level_adu)
    with np.errstate(invalid="ignore", divide="ignore"):
        if psf_ratios is None:
            sharp = (orth / peak < max_neighbour_ratio) | (diag / peak < max_neighbour_ratio**2)
        else:
            slack = SHORTFALL_NOISE * sigma_adu / np.sqrt(2.0)
            sharp = (orth < PSF_SHORTFALL * psf_ratios[0] * peak - slack) | (diag < PSF_SHORTFALL * psf_ratios[1] * peak - slack)
            # all 8 neighbours together: the power to tell a faint undersampled star from a hot pixel
            ring = ring_sum(image, xp, yp, level_adu)
            sharp |= ring < PSF_SHORTFALL * psf_ratios[2] * peak - RING_SHORTFALL_NOISE * np.sqrt(8.0) * sigma_adu
    sharp &= peak > min_significance * sigma_adu
    return sharp, xp, yp


#: The 8 neighbours (dy, dx) of a pixel, row by row: the order :func:`ring_sum` adds them in.
_RING_OFFSETS = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])
#: The neighbour pairs of :func:`pair_neighbour_level` as rows of ``_PAIR_OFFSETS``: (left, right),
#: (up, down), (up-left, down-right), (up-right, down-left).
_PAIR_OFFSETS = np.array([(0, -1), (0, 1), (-1, 0), (1, 0), (-1, -1), (1, 1), (-1, 1), (1, -1)])


def ring_sum(image: np.ndarray, x_px: np.ndarray, y_px: np.ndarray, level_adu) -> np.ndarray:
    """Sum of the 8 neighbours of each pixel minus 8 times ``level_adu`` (pixels 1 px inside the frame)."""
    h, w = image.shape
    xc, yc = _clip_index(x_px, 1, w - 2), _clip_index(y_px, 1, h - 2)
    # one gather of all 8 neighbours, then added one after the other from 0 in the ring's order
    vals = image[np.add.outer(_RING_OFFSETS[:, 0], yc), np.add.outer(_RING_OFFSETS[:, 1], xc)].astype(float)
    tot = vals[0] + 0.0
    for v in vals[1:]:
        tot += v
    return tot - 8.0 * np.asarray(level_adu, float)


def pair_neighbour_level(image: np.ndarray, x_px: np.ndarray, y_px: np.ndarray, level_adu) -> tuple[np.ndarray, np.ndarray]:
    """Lowest mean of opposite neighbour pairs, orthogonal and diagonal, minus level.

    Returns ``(orth, diag)``: min(mean(left, right), mean(up, down)) and
    min(mean(up-left, down-right), mean(up-right, down-left)).  Across a
    1-px wide track in any direction, at a hot pixel and at the corner of an
    L-shaped hit one of them is sky; for a star of sigma 1.7 px they are ~0.84
    and ~0.71 of the pixel's own height, for sigma 0.7 px ~0.42 and ~0.18.
    Off-image or NaN neighbours are left out of their pair's mean.
    """
    h, w = image.shape
    lvl = np.asarray(level_adu, dtype=float)
    # the 8 neighbours in one gather (leading axis: _PAIR_OFFSETS' rows); each pair's sum is
    # 0 + first + second, its count the usable ones of the two
    y2 = np.add.outer(_PAIR_OFFSETS[:, 0], y_px)
    x2 = np.add.outer(_PAIR_OFFSETS[:, 1], x_px)
    ok = (y2 >= 0) & (y2 < h) & (x2 >= 0) & (x2 < w)
    v = image[_clip_index(y2, 0, h - 1), _clip_index(x2, 0, w - 1)] - lvl
    ok &= np.isfinite(v)
    v = np.where(ok, v, 0.0)
    tot = (v[0::2] + 0.0) + v[1::2]
    cnt = ok[0::2].astype(float) + ok[1::2]
    with np.errstate(invalid="ignore", divide="ignore"):
        means = np.where(cnt > 0, tot / cnt, np.nan)
    return np.fmin(means[0], means[1]), np.fmin(means[2], means[3])


@dataclass(frozen=True)
class ArtefactLimits:
    """Limits of :func:`artefact_mask`.

    Attributes
    ----------
    radius_px : half-size of the box searched around each artefact peak.
    k_sigma : a marked pixel is more than this many noise sigmas above the background ...
    sharpness : ... and its neighbour level below ``1 - sharpness`` of it (diagonal: squared).
    """

    radius_px: int = 3
    k_sigma: float = 4.0
    sharpness: float = 0.5


def artefact_mask(
    shape: tuple[int, int],
    image: np.ndarray,
    level_adu: np.ndarray,
    sigma_adu: np.ndarray,
    x_px: np.ndarray,
    y_px: np.ndarray,
    limits: ArtefactLimits = ArtefactLimits(),
    psf_ratios: tuple[float, float] | None = None,
) -> np.ndarray:
    """Boolean image of the artefact pixels around each artefact peak (x_px, y_px).

    A pixel within ``limits.radius_px`` (box) is marked when it is more than
    ``limits.k_sigma`` noise above the background and sharp: the orthogonal
    neighbour level (:func:`pair_neighbour_level`) below ``1 - sharpness`` of
    its height, or the diagonal one below ``(1 - sharpness)**2`` (a hot pixel
    or a pixel of a 1-px wide track ~0; a star of sigma 1.7 px 0.84 / 0.71),
    so the light of a star under a cosmic ray stays usable.  With the measured
    PSF's neighbour ratios ``psf_ratios`` the limits are ``PSF_SHORTFALL`` of them.
    """
    radius_px, sharpness = limits.radius_px, limits.sharpness
    mask = np.zeros(shape, dtype=bool)
    if len(x_px) == 0:
        return mask
    h, w = shape
    r = np.arange(-radius_px, radius_px + 1)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    yy = y_px[:, None] + dy.ravel()[None, :]
    xx = x_px[:, None] + dx.ravel()[None, :]
    inside = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
    yy, xx = _clip_index(yy, 0, h - 1), _clip_index(xx, 0, w - 1)
    lvl = level_adu[:, None]
    v = image[yy, xx] - lvl
    orth, diag = pair_neighbour_level(image, xx, yy, np.broadcast_to(lvl, v.shape))
    lim_o, lim_d = (1.0 - sharpness, (1.0 - sharpness) ** 2) if psf_ratios is None else (
        PSF_SHORTFALL * psf_ratios[0], PSF_SHORTFALL * psf_ratios[1])
    with np.errstate(invalid="ignore"):
        sharp = (orth < lim_o * v) | (diag < lim_d * v)
        hot = inside & (v > limits.k_sigma * sigma_adu[:, None]) & sharp
    centre = radius_px * (2 * radius_px + 1) + radius_px
    hot[:, centre] = True  # the peak itself
    mask[yy[hot], xx[hot]] = True
    return mask


def light_beside_artefacts(
    image: np.ndarray,
    artefact: np.ndarray,
    level_adu: np.ndarray,
    sigma_adu: np.ndarray,
    x_px: np.ndarray,
    y_px: np.ndarray,
    radius_px: int = 2,
    k_sigma: float = 6.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A star under a rejected artefact: the brightest unmasked pixel near it.

    Returns ``(found, x, y)``: True where a pixel within ``radius_px`` (box)
    of the artefact peak, not in the ``artefact`` mask, is more than
    ``k_sigma`` noise above the background and a local maximum among the
    unmasked pixels: light the artefact does not explain.
    """
    h, w = image.shape
    r = np.arange(-radius_px, radius_px + 1)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    yy = _clip_index(y_px[:, None] + dy.ravel()[None, :], 0, h - 1)
    xx = _clip_index(x_px[:, None] + dx.ravel()[None, :], 0, w - 1)
    v = image[yy, xx] - level_adu[:, None]
    v = np.where(artefact[yy, xx] | ~np.isfinite(v), -np.inf, v)
    best = np.argmax(v, axis=1)
    rows = np.arange(len(best))
    xb, yb = xx[rows, best], yy[rows, best]
    found = v[rows, best] > k_sigma * sigma_adu
    # and a local maximum of the unmasked image (not the wing of a star further away)
    vb = image[yb, xb]
    # the 8 neighbours at once (leading axis), in one gather each of the mask and the image
    y2 = _clip_index(np.add.outer(_RING_OFFSETS[:, 0], yb), 0, h - 1)
    x2 = _clip_index(np.add.outer(_RING_OFFSETS[:, 1], xb), 0, w - 1)
    near = image[y2, x2]
    u = np.where(artefact[y2, x2] | ~np.isfinite(near), -np.inf, near)
    found &= (vb >= u).all(axis=0)
    return found, xb, yb
