"""Shape tests: reject hot pixels, cosmic rays and streaks; saturation and edge flags.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).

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
are only trusted when the windowed flux is significant (> 5 noise).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["windowed_moments", "classify_shapes", "saturated_core_shape"]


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
    (major, minor, sum_w) : (B,) arrays
        Square roots of the eigenvalues of the moment matrix (px) and the
        windowed flux.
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
    return np.sqrt(np.maximum(l1, 0.0)), np.sqrt(np.maximum(l2, 0.0)), s0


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
    lab, _ = ndimage.label(sat, structure=np.ones((3, 3), dtype=bool))
    core = lab == lab[peak_yx]
    n = int(core.sum())
    ring = ndimage.binary_dilation(core, structure=np.ones((3, 3), dtype=bool)) & ~core & np.isfinite(raw)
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


def classify_shapes(
    sigma_fit_px: np.ndarray,
    major_px: np.ndarray,
    minor_px: np.ndarray,
    significant: np.ndarray,
    saturated: np.ndarray,
    sat_npix: np.ndarray,
    sat_ring_ratio: np.ndarray,
    sat_elongation: np.ndarray,
    *,
    sharp_sigma_px: float = 0.7,
    thin_sigma_px: float = 0.5,
    max_elongation: float = 2.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (sharp, streak) arrays for fitted candidates (see module docstring)."""
    sharp = np.zeros(sigma_fit_px.shape, dtype=bool)
    streak = np.zeros_like(sharp)
    uns = ~saturated
    with np.errstate(invalid="ignore", divide="ignore"):
        elong = major_px / np.maximum(minor_px, 1e-3)
    mom = uns & significant & np.isfinite(elong)
    streak |= mom & (elong > max_elongation)
    sharp |= uns & (sigma_fit_px < sharp_sigma_px)
    sharp |= mom & (minor_px < thin_sigma_px) & ~streak
    # saturated candidates: judge the saturated core itself
    small = saturated & (sat_npix <= 3) & (sat_ring_ratio < 0.3)
    line = saturated & (sat_npix >= 4) & (sat_elongation > 3.0)
    sharp |= small
    streak |= line & ~small
    sharp &= ~streak
    return sharp, streak
