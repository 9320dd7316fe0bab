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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .background import BackgroundMesh

__all__ = ["SMOOTH_NOISE_FACTOR", "Candidates", "smooth121", "label_regions", "find_candidates"]

#: rms of the normalised 3x3 binomial kernel: noise(smoothed) / noise(input) for white noise.
SMOOTH_NOISE_FACTOR = 0.375
_EIGHT = np.ones((3, 3), dtype=bool)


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
        Smoothed, background-subtracted peak value.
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
    n = int(np.ceil(2.0 * np.hypot(p[0] - q[0], p[1] - q[1]))) + 1
    t = np.linspace(0.0, 1.0, n)
    yy = np.rint(p[0] + t * (q[0] - p[0])).astype(int)
    xx = np.rint(p[1] + t * (q[1] - p[1])).astype(int)
    return bool(ds[p] - ds[yy, xx].min() > need)


def _region_is_streak(sub_mask: np.ndarray, min_length_binned: float, min_elongation: float) -> bool:
    n = int(sub_mask.sum())
    if n < 12:
        return False
    yy, xx = np.nonzero(sub_mask)
    cov = np.cov(np.vstack([xx, yy]).astype(float)) + np.eye(2) / 12.0
    ev = np.linalg.eigvalsh(cov)
    return bool(np.sqrt(ev[1]) > min_length_binned and np.sqrt(ev[1] / ev[0]) > min_elongation)


def find_candidates(
    image: np.ndarray,
    labels: np.ndarray,
    slices: list,
    mesh: BackgroundMesh,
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
    mesh : BackgroundMesh
        Background and noise.
    threshold_sigma : float
        Peak significance needed on the smoothed full-resolution stamp is
        ``threshold_sigma / 2`` (the region is already significant).

    Returns
    -------
    Candidates
    """
    height, width = image.shape
    grid = mesh.full_resolution(height, width)
    xs_, ys_, hs_, rs_ = [], [], [], []
    n_streak = 0
    pad = 3
    for idx, sl in enumerate(slices):
        if sl is None:
            continue
        sub_mask = labels[sl] == idx + 1
        if sub_mask.sum() < min_area_binned:
            continue
        if _region_is_streak(sub_mask, streak_length_binned, streak_elongation):
            n_streak += 1
            continue
        v0, u0 = sl[0].start, sl[1].start
        y0, y1 = max(2 * v0 - pad, 0), min(2 * sl[0].stop + pad, height)
        x0, x1 = max(2 * u0 - pad, 0), min(2 * sl[1].stop + pad, width)
        raw = image[y0:y1, x0:x1]
        d = raw - grid.level(y0, y1, x0, x1)
        d = np.where(np.isfinite(d), d, 0.0)
        ds = smooth121(d)
        noise_s = SMOOTH_NOISE_FACTOR * grid.sigma_point(0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1))
        locmax = ds == ndimage.maximum_filter(ds, size=3, mode="nearest")
        locmax &= ds > 0.5 * threshold_sigma * noise_s
        py, px = np.nonzero(locmax)
        if py.size == 0:
            continue
        # keep peaks whose binned pixel (or a binned neighbour) belongs to this region
        vb = np.clip((py + y0) // 2, 0, labels.shape[0] - 1)
        ub = np.clip((px + x0) // 2, 0, labels.shape[1] - 1)
        own = np.zeros(py.size, dtype=bool)
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                vv = np.clip(vb + dv, 0, labels.shape[0] - 1)
                uu = np.clip(ub + du, 0, labels.shape[1] - 1)
                own |= labels[vv, uu] == idx + 1
        py, px = py[own], px[own]
        order = np.argsort(-ds[py, px], kind="stable")
        py, px = py[order], px[order]
        kept: list[tuple[int, int]] = []
        for y, x in zip(py, px):
            p = (int(y), int(x))
            if not kept:
                kept.append(p)
                continue
            if len(kept) >= max_peaks_per_region:
                break
            need = max(dip_sigma * noise_s, dip_fraction * ds[p])
            distinct = True
            for q in kept:
                if np.hypot(p[0] - q[0], p[1] - q[1]) < min_separation_px or not _dip_ok(ds, p, q, need):
                    distinct = False
                    break
            if distinct:
                kept.append(p)
        for y, x in kept:
            xs_.append(x + x0)
            ys_.append(y + y0)
            hs_.append(ds[y, x])
            rs_.append(idx)
    return Candidates(
        x_px=np.asarray(xs_, dtype=np.int64),
        y_px=np.asarray(ys_, dtype=np.int64),
        height_adu=np.asarray(hs_, dtype=float),
        region=np.asarray(rs_, dtype=np.int64),
        n_regions=sum(s is not None for s in slices),
        n_streak_regions=n_streak,
    )
