"""Segmentation: threshold the smoothed binned image, label regions, find peaks.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).  Binned pixel (u, v) holds full-resolution pixels
x = 2u, 2u+1 and y = 2v, 2v+1.

Detection runs on the 2x2-binned image smoothed with the 3x3 binomial kernel
``[1, 2, 1] x [1, 2, 1] / 16`` (together close to a matched filter for a PSF of
sigma ~1.5-2 px), against a threshold of ``threshold_sigma`` times the noise of
that smoothed image, which is ``0.375 * sigma_binned`` for white noise.  Each
connected region (8-connectivity, scipy.ndimage.label) is then examined at
full resolution on a small stamp: local maxima of the lightly smoothed
(same binomial kernel) background-subtracted stamp are peaks; a fainter peak
is kept as a separate star (deblending) only if the smoothed profile dips
between it and every brighter peak by more than ``dip_sigma`` noise and
``dip_fraction`` of its height, and it is ``min_separation_px`` away.
Regions of at most 9 binned pixels (faint stars, hot pixels) cannot hold two
resolved stars: their single peak is the brightest raw pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .background import BackgroundMesh, FullResolutionGrid

__all__ = ["SMOOTH_NOISE_FACTOR", "Candidates", "smooth121", "label_regions", "find_candidates"]

#: rms of the normalised 3x3 binomial kernel: noise(smoothed) / noise(input) for white noise.
SMOOTH_NOISE_FACTOR = 0.375
_EIGHT = np.ones((3, 3), dtype=bool)
#: Regions of at most this many binned pixels hold one peak (no deblending search).
_SMALL_AREA = 9


def smooth121(a: np.ndarray, normalise: bool = True) -> np.ndarray:
    """3x3 binomial smoothing ([1,2,1] along each axis), edges replicated.

    With ``normalise=False`` the result is 16 times the normalised one (saves a pass).
    """
    a = np.asarray(a, dtype=np.float32)
    if a.shape[0] < 2 or a.shape[1] < 2:
        return a.copy()
    s = np.empty_like(a)
    s[1:-1] = a[:-2] + a[2:]
    s[1:-1] += 2.0 * a[1:-1]
    s[0] = 3.0 * a[0] + a[1]
    s[-1] = 3.0 * a[-1] + a[-2]
    o = np.empty_like(a)
    o[:, 1:-1] = s[:, :-2] + s[:, 2:]
    o[:, 1:-1] += 2.0 * s[:, 1:-1]
    o[:, 0] = 3.0 * s[:, 0] + s[:, 1]
    o[:, -1] = 3.0 * s[:, -1] + s[:, -2]
    if normalise:
        o *= np.float32(1.0 / 16.0)
    return o


def label_regions(smoothed16_binned: np.ndarray, mesh: BackgroundMesh, threshold_sigma: float) -> tuple[np.ndarray, list]:
    """Label pixels of the (un-normalised, x16) smoothed binned image above threshold.

    Returns the label image and the ``find_objects`` slices.
    """
    thr_mesh = 16.0 * (mesh.level_binned + threshold_sigma * SMOOTH_NOISE_FACTOR * mesh.sigma_binned)
    thr = mesh.map_binned(thr_mesh)
    mask = np.greater(smoothed16_binned, thr)
    labels, _ = ndimage.label(mask, structure=_EIGHT)
    return labels, ndimage.find_objects(labels)


@dataclass(frozen=True)
class Candidates:
    """Peaks to fit: integer full-resolution positions and grouping.

    Attributes
    ----------
    x_px, y_px : numpy.ndarray
        Peak pixel (int) at full resolution.
    height_adu : numpy.ndarray
        Background-subtracted value of the peak pixel.
    region : numpy.ndarray
        Region index the peak came from (peaks of one region are fitted together).
    n_regions : int
        Number of regions examined.
    n_streak_regions : int
        Regions dropped as long streaks (satellite / aircraft trails).
    """

    x_px: np.ndarray
    y_px: np.ndarray
    height_adu: np.ndarray
    region: np.ndarray
    n_regions: int
    n_streak_regions: int


def _dip_ok(ds: np.ndarray, p: tuple[int, int], q: tuple[int, int], need: float) -> bool:
    """True if the profile between pixels p and q (y, x) dips by more than ``need`` below ds[p]."""
    if p == q:
        return False
    n = int(2.0 * max(abs(p[0] - q[0]), abs(p[1] - q[1]))) + 1
    t = np.arange(n + 1) / n
    yy = (p[0] + t * (q[0] - p[0]) + 0.5).astype(int)
    xx = (p[1] + t * (q[1] - p[1]) + 0.5).astype(int)
    return bool(ds[p] - ds[yy, xx].min() > need)


def _region_is_streak(sub_mask: np.ndarray, min_length_binned: float, min_elongation: float) -> bool:
    """Long thin region: major axis rms > ``min_length_binned`` and axis ratio > ``min_elongation``."""
    if max(sub_mask.shape) < 2.0 * min_length_binned:
        return False  # too short to be a streak of that length (rms <= extent / 2)
    yy, xx = np.nonzero(sub_mask)
    dx, dy = xx - xx.mean(), yy - yy.mean()
    cxx, cyy, cxy = (dx * dx).mean() + 1 / 12, (dy * dy).mean() + 1 / 12, (dx * dy).mean()
    tr, disc = 0.5 * (cxx + cyy), np.sqrt(0.25 * (cxx - cyy) ** 2 + cxy**2)
    l1, l2 = tr + disc, tr - disc
    return bool(np.sqrt(l1) > min_length_binned and l1 > min_elongation**2 * l2)


def find_candidates(
    image: np.ndarray,
    labels: np.ndarray,
    slices: list,
    grid: FullResolutionGrid,
    threshold_sigma: float,
    *,
    min_area_binned: int = 2,
    max_peaks_per_region: int = 8,
    dip_sigma: float = 3.0,
    dip_fraction: float = 0.1,
    min_separation_px: float = 2.5,
    streak_length_binned: float = 10.0,
    streak_elongation: float = 4.0,
) -> Candidates:
    """Peaks of each labelled region, found on full-resolution stamps.

    Parameters
    ----------
    image : numpy.ndarray
        Full-resolution image (NaN marks bad pixels).
    labels, slices : numpy.ndarray, list
        Output of :func:`label_regions`.
    grid : FullResolutionGrid
        Per-pixel background and noise.
    threshold_sigma : float
        Peak significance needed on the smoothed full-resolution stamp is
        ``threshold_sigma / 2`` (the region is already significant).

    Returns
    -------
    Candidates
    """
    height, width = image.shape
    xs_, ys_, rs_ = [], [], []
    n_streak = 0
    pad = 2
    for idx, sl in enumerate(slices):
        if sl is None:
            continue
        sub_mask = labels[sl] == idx + 1
        area = int(np.count_nonzero(sub_mask))
        if area < min_area_binned:
            continue
        if area >= 12 and _region_is_streak(sub_mask, streak_length_binned, streak_elongation):
            n_streak += 1
            continue
        v0, u0 = sl[0].start, sl[1].start
        if area <= _SMALL_AREA or max_peaks_per_region == 1:
            # one star (or artefact) at most: brightest raw pixel of the region
            y0, x0 = 2 * v0, 2 * u0
            raw = image[y0 : min(2 * sl[0].stop, height), x0 : min(2 * sl[1].stop, width)]
            up = np.repeat(np.repeat(sub_mask, 2, axis=0), 2, axis=1)[: raw.shape[0], : raw.shape[1]]
            with np.errstate(invalid="ignore"):
                vals = np.where(up & np.isfinite(raw), raw, -np.inf)
            y, x = np.unravel_index(int(np.argmax(vals)), vals.shape)
            if np.isfinite(vals[y, x]):
                xs_.append(x + x0)
                ys_.append(y + y0)
                rs_.append(idx)
            continue
        y0, y1 = max(2 * v0 - pad, 0), min(2 * sl[0].stop + pad, height)
        x0, x1 = max(2 * u0 - pad, 0), min(2 * sl[1].stop + pad, width)
        d = image[y0:y1, x0:x1] - grid.level(y0, y1, x0, x1)
        d = np.where(np.isfinite(d), d, 0.0)
        ds = smooth121(d)
        noise_s = SMOOTH_NOISE_FACTOR * grid.sigma_point(0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1))
        # pixels of the stamp that belong to the region (binned mask upsampled)
        own = np.zeros(ds.shape, dtype=bool)
        up = np.repeat(np.repeat(sub_mask, 2, axis=0), 2, axis=1)
        oy, ox = 2 * v0 - y0, 2 * u0 - x0
        hh, ww = min(up.shape[0], own.shape[0] - oy), min(up.shape[1], own.shape[1] - ox)
        own[oy : oy + hh, ox : ox + ww] = up[:hh, :ww]
        masked = np.where(own, ds, -np.inf)
        p0 = np.unravel_index(int(np.argmax(masked)), ds.shape)
        kept: list[tuple[int, int]] = [(int(p0[0]), int(p0[1]))]
        if max_peaks_per_region > 1:
            thr = threshold_sigma * noise_s
            inner = masked[1:-1, 1:-1]
            c = inner > thr
            if c.sum() > 1:
                for dy in (0, 1, 2):
                    for dx in (0, 1, 2):
                        if dy != 1 or dx != 1:
                            c &= inner >= masked[dy : dy + inner.shape[0], dx : dx + inner.shape[1]]
                py, px = np.nonzero(c)
                order = np.argsort(-inner[py, px], kind="stable")[:16]
                for y, x in zip(py[order] + 1, px[order] + 1):
                    p = (int(y), int(x))
                    if len(kept) >= max_peaks_per_region:
                        break
                    need = max(dip_sigma * noise_s, dip_fraction * ds[p])
                    if all(
                        (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 >= min_separation_px**2 and _dip_ok(ds, p, q, need)
                        for q in kept
                    ):
                        kept.append(p)
        for y, x in kept:
            xs_.append(x + x0)
            ys_.append(y + y0)
            rs_.append(idx)
    x_px = np.asarray(xs_, dtype=np.int64)
    y_px = np.asarray(ys_, dtype=np.int64)
    return Candidates(
        x_px=x_px,
        y_px=y_px,
        height_adu=image[y_px, x_px] - grid.level_points(x_px, y_px),
        region=np.asarray(rs_, dtype=np.int64),
        n_regions=sum(s is not None for s in slices),
        n_streak_regions=n_streak,
    )
